"""The `stereobj-ba` command: a thin click group; each command parses, calls the library, prints.

A user's mistake (a broken file, an unknown recipe, an unsolvable scene) is one
line on stderr naming the file, line and key, and exit status 2; never a
traceback.
"""
from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

import click
import numpy as np

from .errors import StereoObjBAError

EXIT_USER_ERROR = 2
MAX_SIM_FRAMES = 100_000    # a 2,100-frame scan is the paper's; this bounds memory, not use


_NO_ARGS_IS_HELP = getattr(click.exceptions, "NoArgsIsHelpError", ())    # click >= 8.2


class _Group(click.Group):
    """One line on stderr and exit status 2 for every user mistake, command-line ones included."""

    def main(self, *args, **kwargs):
        from .procs import Terminated, restore_sigterm, sigterm_as_interrupt
        kwargs["standalone_mode"] = False
        previous = sigterm_as_interrupt()      # kill PID cleans up as Ctrl-C does (stereobj_ba/procs.py)
        try:
            rv = super().main(*args, **kwargs)
        except _NO_ARGS_IS_HELP as e:          # a bare `stereobj-ba`: its help, not an error
            click.echo(e.ctx.get_help())
            sys.exit(0)
        except click.UsageError as e:          # bad option values, unknown options, missing arguments
            where = e.ctx.command_path if e.ctx is not None else "stereobj-ba"
            _fail(f"{where}: {' '.join(e.format_message().split())} (see {where} --help)")
        except click.ClickException as e:
            _fail(" ".join(e.format_message().split()))
        except click.Abort as e:
            if isinstance(e.__cause__, Terminated):
                click.echo("terminated", err=True)
                sys.exit(143)
            click.echo("aborted", err=True)
            sys.exit(130)
        finally:
            restore_sigterm(previous)
        sys.exit(rv if isinstance(rv, int) else 0)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except StereoObjBAError as e:
            _fail(str(e))
        except BrokenPipeError:                # the reader of the output left (`| head`): click stops quietly
            raise
        except OSError as e:                   # an output path that cannot be written, a full disk
            where = e.filename if e.filename is not None else ""
            _fail(f"{where}: {e.strerror or e}" if where else f"{e.strerror or e}")


class _Command(click.Command):
    def invoke(self, ctx):
        from .procs import interrupts_held
        with interrupts_held():     # a Ctrl-C in the first second stops the command (procs.interrupts_held)
            import cv2, gtsam, trimesh  # noqa: F401,E401
        return super().invoke(ctx)


_Group.command_class = _Command


def _fail(message: str):
    # one line whatever a name or value in the message holds (a newline, U+2028, ...)
    message = "".join(ch if ch.isprintable() or ch == " " else ch.encode("unicode_escape").decode() for ch in message)
    click.echo(f"stereobj-ba: error: {message}", err=True)
    sys.exit(EXIT_USER_ERROR)


def _finite(ctx, param, value):
    """click callback: refuse NaN and infinities (click's FloatRange lets NaN through)."""
    if value is not None and not np.isfinite(value):
        raise click.BadParameter(f"{value} is not a finite number")
    return value


def _check_fresh(scene: Path, sc, sol, sol_path: Path, given=None):
    """A solution made from other inputs than the scene has now is refused, not silently used.

    The hash is taken with the solve's own recipe (its summary's recipe_settings); ``given`` (--graph)
    stands in only for an older solution whose recipe cannot be found."""
    from .errors import RecipeError
    from .recipe import solved_recipe
    from .solve import files_input_hash, input_hash, legacy_input_hash
    stored = (sol.extra.get("summary") or {}).get("input_hash")
    if not stored:
        return
    try:
        recipe = solved_recipe(sol, joint=False)
    except RecipeError as e:
        if given is None:       # named as the file it is in (the reader knows it only as solution.json)
            m = str(e)
            raise RecipeError(f"{sol_path}: {m[len('solution.json: '):]}" if m.startswith("solution.json: ") else m) \
                from None
        recipe = given
    if input_hash(sc, recipe) != stored:
        out = "" if Path(sol_path).parent == Path(scene) / "solution" else f" --out {Path(sol_path).parent}"
        if stored in (legacy_input_hash(sc, recipe), files_input_hash(sc, recipe)):
            raise _StaleSolution(f"{sol_path}: made by an earlier stereobj-ba, whose input hash was taken "
                                   f"from the files' bytes (the inputs are unchanged): run 'stereobj-ba solve "
                                   f"{scene}{out}' again")
        raise _StaleSolution(f"{sol_path}: made from other inputs than {scene} has now (scene.json, detections/, "
                               f"annotations.jsonl or the recipe changed since): run 'stereobj-ba solve {scene}{out}' "
                               f"again")


class _StaleSolution(StereoObjBAError):
    """A solution made from other inputs than the scene has now, or not fitting it (``solution`` keeps it)."""

    solution = None


def _missing_solution(scene: Path, path: Path, solution_dir: Path | None) -> str:
    return (f"{path}: file not found (run 'stereobj-ba solve {scene}" + (f" --out {solution_dir}" if solution_dir else "")
            + "' first)")


def _fresh_solution(scene: Path, sc, solution_dir: Path | None, graph: str | None, missing_ok: bool = False):
    """SCENE's solution (from solution_dir, default SCENE/solution), read with the scene's spec and
    refused if it is another scene's (_fits) or stale (_StaleSolution); with the --graph recipe, if given.
    Returns (solution, its path, that recipe or None); the solution is None if the file is missing and
    ``missing_ok``."""
    from .io.scene_io import load_solution
    from .recipe import load_recipe
    path = (solution_dir or scene / "solution") / "solution.json"
    given = load_recipe(graph) if graph else None
    if not path.exists():
        if missing_ok:
            return None, path, given
        _fail(_missing_solution(scene, path, solution_dir))
    sol = load_solution(path, sc.spec)
    try:
        _fits(sc, sol, path)      # another scene's solution: not "solve again into its directory"
        _check_fresh(scene, sc, sol, path, given)
    except StereoObjBAError as e:
        stale = e if isinstance(e, _StaleSolution) else _StaleSolution(str(e))
        stale.solution = sol
        raise stale from None
    if (sol.extra.get("summary") or {}).get("status") == "max_iterations":
        click.echo(f"note: {path} is from a solve that stopped at the recipe's optimizer.max_iterations, short of "
                   f"convergence: what is read from it may be off the optimum", err=True)
    return sol, path, given


def _unplaceable_objects(sc) -> list[str]:
    """Objects of scene.json whose clicks cannot place them, whatever the solve (initialize.can_place's rule
    over all their clicks). An object that passes may still be unplaced (clicks only in frames the solve
    leaves out)."""
    from .initialize import can_place
    ann = sc.annotations
    return [name for name, obj in sc.spec.objects.items()
            if not can_place(obj, *(getattr(ann, f)[ann.object == name] for f in ("frame", "view", "keypoint")))]


def _solution_or_solve_in_memory(scene: Path, sc, solution_dir: Path | None, graph: str | None):
    """As _fresh_solution; but when the file is missing or stale and no solution can be written because an
    object of scene.json has no pose yet (solve refuses to write one without it), the scene is solved in
    memory instead, with a note: suggestions for such an object's first frames are what an annotator needs
    then. Returns (solution, its path or None, the --graph recipe or None, the note to print once the
    suggestions are made, or None)."""
    from .recipe import load_recipe
    from .solve import solve as run
    path = (solution_dir or scene / "solution") / "solution.json"
    try:
        sol, path, given = _fresh_solution(scene, sc, solution_dir, graph, missing_ok=True)
        if sol is not None:
            return sol, path, given, None
        error, state, recipe = _missing_solution(scene, path, solution_dir), "file not found", given
    except _StaleSolution as e:
        error, state = str(e), "made from other inputs than the scene has now, or not for it"
        given = recipe = load_recipe(graph) if graph else None
        if recipe is None and e.solution is not None:       # the stale solution's own recipe, if it is known
            from .errors import RecipeError
            from .recipe import solved_recipe
            try:
                recipe = solved_recipe(e.solution, joint=False)
            except RecipeError:
                pass
    if not _unplaceable_objects(sc):       # a solve would (most likely) write a solution: ask for it, at once
        raise StereoObjBAError(error)
    res = run(sc, recipe or "default")
    waiting = res.summary.get("objects_not_solved") or {}
    if not waiting:                        # a solve would write a solution: ask for it, as before
        raise StereoObjBAError(error)
    n, reason = next(iter(waiting.items()))
    more = f" (and {len(waiting) - 1} more)" if len(waiting) > 1 else ""
    note = (f"note: {path}: {state}, and no solution can be written while object {n!r}{more} has no pose "
            f"({reason}): these suggestions are from a solve in memory")
    return res.estimate, None, given, note


def _file_id(path: Path):
    """What tells a file from the one that replaced it (every writer renames a new file into place)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def _fits(sc, sol, path: Path) -> None:
    """The solution belongs to the scene: else one line naming the solution's file (_fresh_solution checks it)."""
    from .covariance import check_solution_fits
    try:
        check_solution_fits(sc, sol)
    except StereoObjBAError as e:
        raise StereoObjBAError(f"{path}: {e}") from None


def _require_joint(sol, path, use: str, instead: str) -> None:
    """covariance.require_joint(sol, use, instead), its one line naming the solution's file."""
    from .covariance import require_joint
    try:
        require_joint(sol, use, instead)
    except StereoObjBAError as e:
        raise StereoObjBAError(f"{path}: {e}") from None


def _graph_recipe(sol, given):
    """The recipe of the graph covariance and suggestions are built on: --graph if given, else the solve's
    (a sequential solve's graph is the default recipe's)."""
    from .recipe import describe, load_recipe, solved_recipe
    settings = (sol.extra.get("summary") or {}).get("recipe_settings")
    if given is None or isinstance(settings, dict):
        # the solve's recipe, or the graph built for it (a sequential solve's is the default recipe's)
        if given is not None and given.settings_only() not in (solved_recipe(sol, joint=False).settings_only(),
                                                              solved_recipe(sol).settings_only()):
            raise StereoObjBAError(f"--graph {describe(given.name, given.source)}: not the recipe the solution was "
                                   f"solved with (its summary keeps that one); solve again with it to use it")
        return solved_recipe(sol)
    return load_recipe("default") if given.mode == "sequential" else given


def _only_with(option: str, needs: str, ok: bool, param: str | None = None) -> None:
    """Refuse an option given on the command line where it would do nothing (say so, not ignore it)."""
    src = click.get_current_context().get_parameter_source(param or option.lstrip("-").replace("-", "_"))
    if src == click.core.ParameterSource.COMMANDLINE and not ok:
        raise click.UsageError(f"{option} does nothing without {needs}")


def _note_missing_models(sc, what: str) -> None:
    """One line naming the objects whose scene.json model file is missing (a typo would go unseen)."""
    gone = [(n, o.model) for n, o in sc.spec.objects.items() if not (Path(sc.root) / o.model).exists()]
    if gone:
        click.echo("note: model file not found for " + ", ".join(f"{n!r} ({m})" for n, m in gone) + f": {what}")


def _writable_dir(path: Path):
    """Check an output directory now, so that a bad path fails before the work, not after it; it is
    created only when there is something to write into it (a failed first solve leaves nothing)."""
    if path.is_symlink() and not path.exists():
        _fail(f"{path}: cannot create the output directory: it is a symbolic link to nothing")
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    if p.exists() and not p.is_dir():
        _fail(f"{path}: cannot create the output directory: {p} is not a directory")
    if not os.access(p, os.W_OK | os.X_OK) or not _can_create_in(p):
        _fail(f"{path}: cannot write into the output directory" if p == path else
              f"{path}: cannot create the output directory: {p} is not writable")


def _can_create_in(d: Path) -> bool:
    """Whether a file can be made in directory ``d`` (os.access says yes to root, and to /proc)."""
    import tempfile

    from .io.atomic import temp_prefix
    try:
        fd, name = tempfile.mkstemp(prefix=temp_prefix("probe"), suffix=".tmp", dir=d)
    except OSError:
        return False
    os.close(fd)
    try:
        os.unlink(name)
    except OSError:
        pass
    return True


@click.group(cls=_Group)
@click.version_option(package_name="stereobj-ba")
def main():
    """stereobj-ba: one joint GTSAM graph per scene for 6D object-pose labels.

    Example: stereobj-ba solve data_samples/small && stereobj-ba evaluate data_samples/small
    """


def _format_summary(s: dict, wall: float, out: Path, io: dict) -> str:
    from .recipe import describe
    lines = [f"solved {out / 'solution.json'} with recipe {describe(s['recipe'], s.get('recipe_source'))}: "
             f"{s['status']} ({s['reason']})"]
    lines.append(f"{'family':<16}{'points':>8}{'RMS px':>9}{'max px':>9}")
    for fam, r in s["residuals"].items():
        lines.append(f"{fam:<16}{r['count']:>8}{r['rms_px']:>9.3f}{r['max_px']:>9.3f}")
    if s.get("noise"):
        def used(f, n):
            sc = s.get("sigma_scales", {}).get(f, 1.0)
            if abs(sc - 1) <= 1e-12:
                return "solved with the recipe's"
            return f"solved with {n['recipe_sigma_px'] * sc:.3g}"
        applies = s.get("status") != "sequential" and (s.get("recipe_settings") or {}).get("noise", {}).get(
            "estimate", True) is not False
        why = ("an estimate within 2 % of the sigma solved with is not applied" if applies else
               "the sequential recipe applies no estimate" if s.get("status") == "sequential" else
               "the recipe applies no estimate: noise.estimate = false")
        lines.append("noise (px): " + "; ".join(
            f"{f} recipe {n['recipe_sigma_px']:.3g} -> estimated {n['estimated_sigma_px']:.3g}, {used(f, n)}"
            for f, n in s["noise"].items() if n["measurements"] and n["estimated_sigma_px"] is not None)
            + f"  ({why})")
    t = s["timings_s"]
    stages = sorted((k for k in t if "." not in k), key=lambda k: (k != "load", k == "write"))   # in run order
    lines.append("time: " + ", ".join(f"{k} {t[k]:.2f} s" for k in stages) + f"; wall {wall:.2f} s (start-up, the imports, not counted)")
    lo = s["frames_left_out"]
    rp = s.get("frames_reposed", [])
    lines.append(f"rig frames: {s['frames_solved']} solved, {len(lo)} left out" +
                 (": " + ", ".join(f"{d['frame']} ({d['reason']})" for d in lo[:5]) + (" ..." if len(lo) > 5 else "")
                  if lo else "")
                 + (f"; {len(rp)} of the solved were posed only with the optimised markers, and the scene solved "
                    f"again with them" if rp else ""))
    fc = s.get("flagged_clicks", [])
    if fc:
        lines.append(f"clicks flagged by the outlier test ({len(fc)}, {fc[0]['action']}): " + ", ".join(
            f"line {c['line']} ({c['object']} kp {c['keypoint']} frame {c['frame']} {c['view']}: {c['residual_px']:.1f} px)"
            for c in fc[:8]) + (" ..." if len(fc) > 8 else ""))
    rl = s.get("relabels", [])
    if rl:
        lines.append(f"symmetric click sets read with a permutation ({len(rl)}): " + ", ".join(
            f"{r['object']} frame {r['frame']}" for r in rl[:8]) + (" ..." if len(rl) > 8 else ""))
    if s.get("unused_markers"):
        lines.append("markers not used: " + ", ".join(f"{k} ({v})" for k, v in s["unused_markers"].items()))
    if s.get("ignored"):
        lines.append("ignored: " + ", ".join(f"{v} {k}" for k, v in s["ignored"].items()))
    if s.get("left_to_kernel"):
        lines.append("left to the robust kernel (over 8 sigmas at the solution): " + ", ".join(
            f"{v['count']} of {v['of']} {k.replace('_', ' ')}" for k, v in s["left_to_kernel"].items()))
        det = s["left_to_kernel"].get("rig_corners", {}).get("detections", [])
        if det:
            lines.append("  most of them in: " + ", ".join(
                f"frame {d['frame']} {d['view']} tag {d['tag']} ({d['corners']})" for d in det[:5])
                + (" ..." if len(det) > 5 else "") + " (a misread id, a corner detected far off, a marker that moved)")
    w = s.get("warm_start")
    if w:
        lines.append(f"warm start from the earlier solution: {w['rig_frames']} rig frames and "
                     f"{len(w['objects'])} object{'s' if len(w['objects']) != 1 else ''} kept, the rest seeded anew")
    if io.get("previous_kept"):
        lines.append(f"the earlier solution (other inputs) was kept in {out / 'previous'}"
                     + (" (in place of the one kept there before: previous/ holds one; copy it elsewhere to keep "
                        "more)" if io.get("previous_replaced") else ""))
    if io.get("covariance_kept"):
        lines.append(f"the same solution as before: its {out / 'covariance.json'} still holds")
    return "\n".join(lines)


@main.command()
@click.argument("scene", type=click.Path(file_okay=False, path_type=Path))
@click.option("--graph", "graph", default="default", show_default=True,
              help="Recipe: a shipped name (default, sequential) or a .toml path.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output directory (default: SCENE/solution).")
@click.option("--warm", is_flag=True,
              help="Start from the earlier solution in the output directory, if there is one (a re-solve after "
                   "new clicks: only new rig frames and objects, and ones the earlier solution no longer fits, are seeded; "
                   "LM starts near the optimum).")
def solve(scene, graph, out, warm):
    """Solve SCENE: write solution/solution.json, poses.jsonl and flags.json.

    Example: stereobj-ba solve data_samples/small --graph sequential
    """
    from .io.mesh import load_mesh
    from .io.outputs import check_previous, write_solution
    from .io.scene_io import load_scene, load_solution
    from .recipe import load_recipe
    from .solve import holds_a_family, solve as run

    t0 = time.perf_counter()               # the stage times leave out the imports (~1 s: gtsam, scipy, trimesh)
    recipe = load_recipe(graph)
    if warm and recipe.mode == "sequential":
        raise click.UsageError("--warm does nothing with a sequential recipe (it runs no joint optimisation)")
    if warm and holds_a_family(recipe):
        raise click.UsageError("--warm does nothing with a recipe that holds a family (free.* = false): a held "
                               "family keeps its sequential-pipeline value, which a warm start would replace")
    sc = load_scene(scene)
    for o in sc.spec.objects.values():     # a broken model file fails here, not in every later command
        load_mesh(sc.root, o.model, keypoints=o.keypoints)
    out = out or scene / "solution"
    _writable_dir(out)
    check_previous(out)                    # found now, not after the solve
    start, warm_note = None, None
    if warm and (out / "solution.json").is_file():
        try:
            start = load_solution(out / "solution.json", sc.spec)
        except StereoObjBAError as e:     # an unreadable earlier solution: solve cold (it is kept in previous/)
            warm_note = f"--warm: the earlier solution could not be read ({e}); solved without it"
    elif warm:
        warm_note = f"--warm: no earlier solution in {out}: solved cold"
    t_load = time.perf_counter() - t0
    result = run(sc, recipe, start=start)
    t1 = time.perf_counter()
    result.summary["timings_s"]["load"] = round(t_load, 4)
    ann = Path(scene) / "annotations.jsonl"
    if result.summary["objects_not_solved"] and not os.path.lexists(ann):
        _fail(f"{ann}: file not found: no object has a click yet (a solution poses every object of scene.json)")
    io = write_solution(result, out)
    result.summary["timings_s"]["write"] = round(time.perf_counter() - t1, 4)
    click.echo(_format_summary(result.summary, time.perf_counter() - t0, out, io))
    if warm_note:
        click.echo(warm_note)
    _note_missing_models(sc, "occlusion in suggest-frames, ADD in evaluate and covariance")
    absent = getattr(sc.rig, "views_absent", (0, 0))
    for v, n in zip(("left", "right"), absent):
        if n:
            click.echo(f"note: {Path(sc.root) / 'detections' / 'rig.jsonl'}: {n} of {len(sc.rig.frame_numbers)} "
                       f"frames have no {v!r} view (a detect that did not finish, or images missing: "
                       f"'stereobj-ba detect {sc.root}' completes them)")


@main.command()
@click.argument("scene", type=click.Path(file_okay=False, path_type=Path))
@click.option("--solution", "solution_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Directory holding solution.json (default: SCENE/solution).")
@click.option("--json", "as_json", is_flag=True, help="Print the evaluation as JSON.")
@click.option("--graph", "graph", default=None,
              help="The recipe the solution was made with, for an older solution whose summary keeps no recipe "
                   "settings and whose recipe file moved (default: the summary's).")
def evaluate(scene, solution_dir, as_json, graph):
    """Compare SCENE's solution with its ground_truth.json.

    Example: stereobj-ba evaluate data_samples/small
    """
    import json

    from .evaluate import evaluate as run, format_evaluation
    from .io.scene_io import load_ground_truth, load_scene

    sc = load_scene(scene)
    sol, sol_path, given = _fresh_solution(scene, sc, solution_dir, graph)
    if given is not None:
        _graph_recipe(sol, given)          # another recipe than the solve's is refused, as covariance does
    gt = load_ground_truth(scene / "ground_truth.json")
    lost = [n for n in sol.world_T_object if n not in gt.world_T_object]
    if lost:
        from .errors import SceneFormatError
        raise SceneFormatError(str(scene / "ground_truth.json"), f"no pose for object {lost[0]!r}, which the "
                               f"solution has", key="objects")
    ev = run(sc, sol, gt)
    click.echo(json.dumps(ev, indent=1) if as_json else format_evaluation(ev))
    if not as_json:
        _note_missing_models(sc, "no ADD: '-'")


def _parse_frames(value):
    if value is None:
        return None
    if value == "all":
        return "all"
    parts = [x.strip() for x in value.split(",") if x.strip()]
    if not parts or not all(x.isascii() and x.isdigit() for x in parts):    # not "1_0", not full-width digits
        raise click.BadParameter("give 'all' or comma-separated frame numbers, e.g. 120,300", param_hint="'--frames'")
    return list(dict.fromkeys(int(x) for x in parts))                          # each once, in the order given


@main.command()
@click.argument("scene", type=click.Path(file_okay=False, path_type=Path))
@click.option("--solution", "solution_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Directory holding solution.json (default: SCENE/solution); covariance.json is written there.")
@click.option("--fixed-sigmas", is_flag=True, help="Use the recipe's sigmas, not the ones estimated from the residuals.")
@click.option("--frames", "frames", default=None, metavar="all|F1,F2,...",
              help="Also report each listed frame's camera-relative label uncertainty.")
@click.option("--html", "html_path", type=click.Path(dir_okay=False, path_type=Path), default=None, metavar="PATH",
              help="Write a self-contained HTML report with plots.")
@click.option("--monte-carlo", "mc", type=click.IntRange(min=1), default=None, metavar="N",
              help="Re-solve N re-sampled scenes and print the Monte Carlo keypoint RMSE beside the analytic one.")
@click.option("--workers", type=click.IntRange(min=1), default=2, show_default=True, help="Processes for --monte-carlo.")
@click.option("--graph", "graph", default=None,
              help="The recipe the solution was made with, for an older solution whose summary keeps no recipe "
                   "settings and whose recipe file moved (default: the summary's).")
def covariance(scene, solution_dir, fixed_sigmas, frames, html_path, mc, workers, graph):
    """Labeling error of SCENE's solution from the joint graph's marginal covariances.

    Writes covariance.json beside solution.json and prints, per object, the expected keypoint RMSE
    and ADD (ADD-S if symmetric), the 1-sigma rotation and translation, the worst direction and the camera/markers : clicks shares.

    Example: stereobj-ba covariance data_samples/small --html /tmp/report.html --monte-carlo 50
    """
    _only_with("--workers", "--monte-carlo", mc is not None)
    from .covariance import covariance as run, report_to_json
    from .io.atomic import dir_lock, json_safe, write_json_atomic, write_text_atomic
    from .io.scene_io import load_scene
    from .report import format_report

    frames = _parse_frames(frames)
    sc = load_scene(scene)
    read = _file_id((solution_dir or scene / "solution") / "solution.json")    # before it is read
    sol, sol_path, given = _fresh_solution(scene, sc, solution_dir, graph)
    _require_joint(sol, sol_path, "its labeling error", "solve with the default recipe for an error you can trust")
    sol_dir = sol_path.parent
    if isinstance(frames, list):
        missing = sorted(set(frames) - set(int(f) for f in sol.rig_frames))
        if missing:
            raise click.BadParameter(f"frame {missing[0]} is not a solved rig frame of {sol_dir / 'solution.json'}",
                                     param_hint="'--frames'")
    if html_path:
        if html_path.suffix.lower() not in (".html", ".htm"):
            raise click.BadParameter(f"{html_path}: give a .html path (a report never replaces another file)",
                                     param_hint="'--html'")
        _writable_dir(html_path.parent)
    _writable_dir(sol_dir)                 # covariance.json goes there: fail now, not after the work
    recipe = _graph_recipe(sol, given)
    rep = run(sc, sol, recipe, fixed_sigmas=fixed_sigmas, frames=frames, rig_sigmas=html_path is not None)
    if mc:
        from dataclasses import replace

        from .montecarlo import monte_carlo
        t0 = time.perf_counter()
        rep = replace(rep, monte_carlo=monte_carlo(sc, sol, rep, mc, workers=workers))
        rep.timings["monte_carlo"] = time.perf_counter() - t0
    with dir_lock(sol_dir, doing="writing a solution there"):
        # a solve that replaced the solution meanwhile removed its covariance: this one is of the old one
        if _file_id(sol_path) != read:
            raise StereoObjBAError(f"{sol_path}: another solve replaced it while its covariance was computed; "
                                   f"run covariance again")
        write_json_atomic(sol_dir / "covariance.json", json_safe(report_to_json(rep)), indent=None, sweep=True)
    click.echo(format_report(rep, sc))
    _note_missing_models(sc, "its expected ADD is over its keypoints, not its mesh")
    if html_path:
        from .measurements import build_measurements
        from .report import html_report
        from .residuals import residuals
        from .robust import solved_clicks
        recipe = rep.recipe
        meas, rows, _ = solved_clicks(sc, build_measurements(sc, recipe), sol, recipe.outliers.downweight)
        write_text_atomic(html_path, html_report(rep, sc, sol, residuals(sc, meas, sol, rows)), sweep=True)
        click.echo(f"wrote {html_path}")
    click.echo(f"wrote {sol_dir / 'covariance.json'}")


@main.command("suggest-frames")
@click.argument("scene", type=click.Path(file_okay=False, path_type=Path))
@click.option("--object", "name", required=True, help="The object to annotate next.")
@click.option("-n", "k", type=click.IntRange(min=1), default=5, show_default=True, help="How many frames.")
@click.option("--method", type=click.Choice(["fps", "information"]), default=None,
              help="fps: the paper's farthest point sampling of camera positions; information: the frames whose "
                   "clicks would shrink the object's keypoint covariance most (default once it has clicks in 2 frames "
                   "and is solved).")
@click.option("--solution", "solution_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Directory holding solution.json (default: SCENE/solution).")
@click.option("--right-view-p", type=click.FloatRange(0, 1), default=None, callback=_finite,
              help="Expected share of suggested frames whose right view you will click too (default: the share of "
                   "the scene's annotated frames clicked in both views so far, shrunk toward 0.6 over the first four).")
@click.option("--min-angle", "min_angle", type=click.FloatRange(0, 180), default=5.0, show_default=True,
              callback=_finite,
              help="information: no two frames (suggested or annotated) seeing the object from directions closer "
                   "than this, in degrees (their click errors are not independent; 0 allows them).")
@click.option("--graph", "graph", default=None,
              help="The recipe the solution was made with, for an older solution whose summary keeps no recipe "
                   "settings and whose recipe file moved (default: the summary's).")
def suggest_frames_cmd(scene, name, k, method, solution_dir, right_view_p, min_angle, graph):
    """The frames of SCENE to annotate next for one object, with the predicted keypoint RMSE after each.

    Example: stereobj-ba suggest-frames data_samples/small --object hammer -n 5
    """
    from .covariance import covariance as run_covariance, is_sequential
    from .io.scene_io import load_scene
    from .initialize import placement_rule
    from .suggest import INFORMATION_NEEDS_JOINT, default_method, right_view_share, suggest_frames
    from .solve import holds_a_family

    sc = load_scene(scene)
    if name not in sc.spec.objects:        # before any solve in memory
        raise StereoObjBAError(f"unknown object {name!r} (scene.json lists {sorted(sc.spec.objects)})")
    sol, sol_path, given, note = _solution_or_solve_in_memory(scene, sc, solution_dir, graph)
    used = method or default_method(sc, sol, name)
    _only_with("--min-angle", "--method information", used == "information", "min_angle")
    if used == "information":
        _require_joint(sol, sol_path or "the solve in memory", *INFORMATION_NEEDS_JOINT)
    predicts = name in sol.world_T_object and not is_sequential(sol)
    recipe = _graph_recipe(sol, given) if given is not None or predicts else None    # --graph checked either way
    predicts = predicts and not (used == "fps" and holds_a_family(recipe))   # (information: covariance refuses)
    _only_with("--right-view-p", "a predicted RMSE (a joint solution in which the object is placed, every "
               "family free)", predicts)
    report = None
    if predicts:
        report = run_covariance(sc, sol, recipe)
    right_p = right_view_share(sc.annotations) if right_view_p is None else right_view_p
    out = suggest_frames(sc, sol, name, k, used, report=report, right_p=right_p, min_angle_deg=min_angle)
    if note:                                # (not before: the suggestions may still be refused)
        click.echo(note, err=True)
    spaced = (f", at least {min_angle:g} degrees from the annotated frames and each other (--min-angle)"
              if used == "information" and min_angle > 0 else "")
    if not out:
        if name not in sol.world_T_object:
            click.echo(f"every solved frame is annotated for {name!r} already")
        elif spaced and suggest_frames(sc, sol, name, 1, used, report=report, right_p=right_p, min_angle_deg=0):
            click.echo(f"every unannotated solved frame that shows {name!r} well sees it from within {min_angle:g} "
                       f"degrees of an annotated frame (--min-angle; 0 allows them)")
        else:
            click.echo(f"no unannotated solved frame shows {name!r} well (60% of its keypoints visible)")
        return
    pred = out[0].predicted_keypoint_rmse_m is not None
    how = (f"; predicted keypoint RMSE after clicking each and those above, the right view too in "
           f"{100 * right_p:.0f}% of them{' (the share so far)' if right_view_p is None else ''}" if pred else "")
    click.echo(f"next frames for {name!r} (method {used}{how}):")
    click.echo(f"{'frame':>7}{'visible kps (left)':>20}{'kp RMSE mm':>12}")
    for s_ in out:
        vis = "?" if s_.visible_keypoints is None else s_.visible_keypoints
        rmse = "-" if s_.predicted_keypoint_rmse_m is None else f"{s_.predicted_keypoint_rmse_m * 1e3:.3f}"
        click.echo(f"{s_.frame:>7}{vis:>20}{rmse:>12}")
    if out[0].visible_keypoints is None:
        click.echo(f"({name!r} has no pose yet: farthest point sampling of the solved frames not annotated for it; "
                   f"whether it is in view "
                   f"and the RMSE are known once it can be placed: {placement_rule(sc.spec.objects[name])})")
    elif out[0].predicted_keypoint_rmse_m is None:
        click.echo("(a sequential solution, or one whose recipe holds a family: no covariance to predict the RMSE "
                   "with; solve with the default recipe)")
    if len(out) < k:
        click.echo(f"(only {len(out)} frame{'s' if len(out) != 1 else ''} left to suggest: " +
                   ("solved frames)" if out[0].visible_keypoints is None else
                    f"unannotated solved frames with 60% of the keypoints in view{spaced})"))
    _note_missing_models(sc, "the visible-keypoint counts take it as hiding nothing, itself included")


@main.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--preset", type=click.Choice(["small", "paperlike"]), default="small", show_default=True)
@click.option("--seed", type=click.IntRange(0, 2**63 - 1), default=0, show_default=True)
@click.option("--noise-scale", type=click.FloatRange(0, 1000), default=1.0, show_default=True, callback=_finite,
              help="Multiply every pixel noise level of the preset.")
@click.option("--noiseless", is_flag=True, help="Exact measurements (checks the solver recovers the truth).")
@click.option("--frames", "n_frames", type=click.IntRange(1, MAX_SIM_FRAMES), default=None,
              help="Override the number of rig frames.")
@click.option("--continuous-object", is_flag=True, help="Add a body of revolution (continuous symmetry).")
@click.option("--outliers", type=click.FloatRange(0, 1), default=0.0, show_default=True, callback=_finite,
              help="Fraction of clicks replaced by gross errors (15-60 px).")
@click.option("--swaps", type=click.FloatRange(0, 1), default=0.0, show_default=True, callback=_finite,
              help="Fraction of the symmetric object's click sets labelled with its symmetric permutation.")
@click.option("--images", is_flag=True, help="Also render images/ (real-looking photographs of the tags).")
@click.option("--static-images", type=click.IntRange(min=1), default=None, metavar="N",
              help="With --images: render only the first N board and N marker frames of each static camera.")
@click.option("--jpeg", "jpeg_quality", type=click.IntRange(50, 100), default=None, metavar="Q",
              help="With --images: write JPEG files of quality Q instead of PNG.")
@click.option("--no-detections", is_flag=True, help="With --images: leave detections/ out (make them with detect).")
@click.option("--workers", type=click.IntRange(min=1), default=2, show_default=True, help="Rendering processes.")
@click.option("--overwrite", is_flag=True,
              help="Replace the scene OUT already holds: its images/, detections/ and models/ go first; solution/ "
                   "is kept (a solve of the new inputs moves it to solution/previous/).")
def simulate(out, preset, seed, noise_scale, noiseless, n_frames, continuous_object, outliers, swaps, images,
             static_images, jpeg_quality, no_detections, workers, overwrite):
    """Write a synthetic scene with ground_truth.json to OUT.

    Example: stereobj-ba simulate /tmp/scene --preset paperlike --seed 1
    """
    for opt, param in (("--static-images", None), ("--jpeg", "jpeg_quality"), ("--no-detections", None),
                       ("--workers", None)):
        _only_with(opt, "--images", images, param)
    if noiseless and click.get_current_context().get_parameter_source("noise_scale") == \
            click.core.ParameterSource.COMMANDLINE:
        raise click.UsageError("--noise-scale does nothing with --noiseless")

    from .io.atomic import dir_lock

    if os.path.lexists(out) and not Path(out).is_dir():
        raise StereoObjBAError(f"{out}: not a directory (a scene is written into a directory)")
    created = not os.path.lexists(out)
    # one writer at a time: another run into OUT is refused at once, not after its work
    with dir_lock(out, wait_s=0, doing="writing a scene there"):
        try:
            _simulate_into(Path(out), preset, seed, noise_scale, noiseless, n_frames, continuous_object, outliers,
                           swaps, images, static_images, jpeg_quality, no_detections, workers, overwrite)
        except BaseException:
            if created:          # under the lock (a refused run leaves the holder's OUT alone), and only if
                try:             # nothing else is in it now (another run's scene stays)
                    Path(out).rmdir()
                except OSError:
                    pass
            raise


def _simulate_into(out: Path, preset, seed, noise_scale, noiseless, n_frames, continuous_object, outliers, swaps,
                   images, static_images, jpeg_quality, no_detections, workers, overwrite):
    from dataclasses import replace

    from .simulate import SimNoise, simulate as run, write_scene
    held = [n for n in ("scene.json", "images", "detections", "models", "annotations.jsonl", "ground_truth.json")
            if os.path.lexists(Path(out) / n)]
    if held and "scene.json" not in held:      # not a scene: --overwrite would delete someone's images/ or models/
        raise StereoObjBAError(f"{out}: holds {', '.join(held)} but no scene.json: not a scene to replace (write the "
                               f"scene into a new or empty directory)")
    if held and not overwrite:
        raise StereoObjBAError(f"{out}: already holds a scene's files ({', '.join(held)}); pass --overwrite to "
                               f"replace them")
    stale = [Path(out) / d for d in ("images", "detections", "models")] if overwrite else []
    noise = SimNoise.noiseless() if noiseless else SimNoise().scaled(noise_scale)
    noise = replace(noise, outlier_click_fraction=outliers, swapped_symmetric_fraction=swaps)
    t0 = time.perf_counter()
    sim = run(preset, seed, noise, n_frames=n_frames, continuous_object=continuous_object)

    def fill(stage: Path) -> list[str]:
        write_scene(sim, stage)
        sc = sim.scene
        msgs = [f"wrote {out}: {len(sc.rig.frame_numbers)} rig frames, {len(sc.spec.objects)} objects, "
                f"{len(sc.annotations)} clicks, {len(sc.spec.markers)} markers ({time.perf_counter() - t0:.1f} s)"]
        if images:
            from .render import render_scene_images
            t1 = time.perf_counter()
            frames = None
            if static_images:
                frames = {"rig": [int(f) for f in sc.rig.frame_numbers]}
                for cam, det in sc.static.items():
                    sel = []
                    for t in (0, 1):
                        sel += [int(f) for f in det.frame_numbers[det.frame_targets == t][:static_images]]
                    frames[cam] = sel
            r = render_scene_images(sim, stage, frames=frames, workers=workers, seed=seed,
                                    ext="jpg" if jpeg_quality else "png", jpeg_quality=jpeg_quality)
            msgs.append(f"rendered {r['images']} images into {Path(out) / 'images'} ({time.perf_counter() - t1:.1f} s)")
            if no_detections:
                shutil.rmtree(stage / "detections")
        return msgs

    for m in _staged_scene(Path(out), [d.name for d in stale], fill):
        click.echo(m)


def _staged_scene(out: Path, stale: list[str], fill) -> list:
    """Write a scene into the directory OUT all or nothing: ``fill(stage)`` writes it into a staging
    directory inside OUT (so the moves are renames on one file system, wherever OUT or a link to it
    points); then the old scene's files (``stale`` and those the new one replaces) are moved aside, the new
    ones in (scene.json last), and the old ones deleted. If anything fails the old scene is put back.
    Returns what fill returned."""
    import tempfile

    from .io.atomic import remove_path, renamed_error, sweep_stale, temp_prefix
    try:
        for kind in ("stage", "old"):
            sweep_stale(out, kind)                     # what a killed run left
        stage = Path(tempfile.mkdtemp(prefix=temp_prefix("stage"), suffix=".tmp", dir=out))
        old = Path(tempfile.mkdtemp(prefix=temp_prefix("old"), suffix=".tmp", dir=out))
    except OSError as e:
        raise OSError(e.errno, e.strerror, str(out)) from None
    moved_old, moved_new = [], []
    try:
        result = fill(stage)
        new = sorted((p.name for p in stage.iterdir()), key=lambda n: n == "scene.json")
        for name in dict.fromkeys([*stale, *new]):
            if os.path.lexists(out / name):
                os.replace(out / name, old / name)
                moved_old.append(name)
        for name in new:
            os.replace(stage / name, out / name)
            moved_new.append(name)
    except BaseException as e:
        for name in moved_new:
            remove_path(out / name)
        for name in moved_old:
            os.replace(old / name, out / name)
        shutil.rmtree(stage, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
        if isinstance(e, OSError) and not isinstance(e, BrokenPipeError):
            raise renamed_error(renamed_error(e, stage, out), old, out) from None
        raise
    shutil.rmtree(stage, ignore_errors=True)
    shutil.rmtree(old, ignore_errors=True)
    return result


@main.command()
@click.argument("scene", type=click.Path(file_okay=False, path_type=Path))
@click.option("--detector", type=click.Choice(["hybrid", "apriltag3", "opencv"]), default="hybrid", show_default=True,
              help="hybrid: AprilTag 3 plus OpenCV candidates it confirms, corners re-fitted in linear light.")
@click.option("--video", "videos", multiple=True, metavar="CAMERA=PATH",
              help="Read CAMERA's frames from a video file (CAMERA: left, right, or a static camera name).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=15.0, show_default=True,
              help="Sampling rate of --video files.")
@click.option("--workers", type=click.IntRange(min=1), default=None, help="Processes (default: all cores).")
@click.option("--no-resume", is_flag=True, help="Detect every frame again, even those already in detections/.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--linear-images", is_flag=True,
              help="The images are linear light (raw machine-vision output), not sRGB: no linear-light re-fit.")
@click.option("--thorough", is_flag=True,
              help="hybrid: run AprilTag 3 on the whole image at full resolution too (a superset of "
                   "--detector apriltag3 by construction), ~2.3x slower on cluttered frames.")
@click.option("--graph", "graph", default="default", show_default=True,
              help="The recipe whose valid-frame rule the rig frames are counted by (as solve's --graph).")
def detect(scene, detector, videos, fps, workers, no_resume, no_progress, linear_images, thorough, graph):
    """Detect the AprilTags in SCENE's images/ (or videos) and write detections/*.jsonl.

    Example: stereobj-ba detect data_samples/rendered && stereobj-ba solve data_samples/rendered
    """
    for opt in ("--thorough", "--linear-images"):
        _only_with(opt, "--detector hybrid", detector == "hybrid")
    _only_with("--fps", "--video", bool(videos))
    import math
    if not math.isfinite(fps):
        raise click.BadParameter(f"must be a finite number, got {fps}", param_hint="'--fps'")
    from .detect import detect_scene

    vids = []          # (camera, (path, fps)) pairs: the library names a camera given twice, aliases included
    for v in videos:
        if "=" not in v:
            raise click.BadParameter(f"takes CAMERA=PATH, got {v!r}", param_hint="'--video'")
        cam, path = v.split("=", 1)
        if not path:
            raise click.BadParameter(f"the path is empty in {v!r} (takes CAMERA=PATH)", param_hint="'--video'")
        vids.append((cam, (path, fps)))
    params = {}
    if detector == "hybrid":
        if linear_images:
            params["linear_refine"] = False
        if thorough:
            params["full_image_quad_decimate"] = 1.0
    summary = detect_scene(scene, detector=detector, workers=workers, videos=vids or None,
                           progress=not no_progress, resume=not no_resume, params=params or None, recipe=graph)
    click.echo(_format_detect(summary))


def _format_detect(s: dict) -> str:
    lines = []
    for cam, c in s.get("cameras", {}).items():
        sk = c.get("skipped", [])
        lines.append(f"{cam}: {c.get('images_read', 0)} images read, {c.get('already_done', 0)} already done, "
                     f"{c.get('tags_found', 0)} tags in the images read"
                     + (f", {c.get('images_per_s', 0):.1f} images/s" if c.get("images_read") else "")
                     + (f"; skipped {len(sk)}: " + ", ".join(f"{x['name']} ({x['reason']})" for x in sk[:3])
                        + (" ..." if len(sk) > 3 else "") if sk else "")
                     + ("; no image could be read, so its earlier detections file was kept" if c.get("kept_earlier")
                        else "")
                     + (f"; {len(c['earlier_frames_dropped'])} frames of the earlier file are no longer listed in "
                        f"full (no image of theirs read now: missing, unreadable or outside targets.json; first: "
                        f"{', '.join(map(str, c['earlier_frames_dropped'][:5]))})"
                        if c.get("earlier_frames_dropped") else ""))
        for key, what in (("retargeted", "relabelled as targets.json now says"),
                          ("dropped_outside_ranges", "dropped: outside every range of targets.json now"),
                          ("replaced", "detected again: another image file took its place")):
            if c.get(key):
                fr = c[key]
                lines.append(f"{cam}: {len(fr)} earlier frame{'s' if len(fr) != 1 else ''} {what} (first: "
                             f"{', '.join(map(str, fr[:5]))})")
        dup = c.get("duplicate_ids", [])
        if dup:
            lines.append(f"{cam}: {len(dup)} image{'s' if len(dup) != 1 else ''} showed a tag id twice (ambiguous: "
                         f"left out of that image): " + ", ".join(f"{d['name']} (id {', '.join(map(str, d['ids']))})"
                                                                  for d in dup[:3]) + (" ..." if len(dup) > 3 else ""))
        unknown = c.get("unknown_ids", {})
        if unknown:
            lines.append(f"{cam}: ids scene.json does not list (written, not used): "
                         + ", ".join(f"{t} ({n}x)" for t, n in sorted(unknown.items())[:5])
                         + (" ..." if len(unknown) > 5 else ""))
    if "rig_valid_frames" in s:
        lines.append(f"rig frames: {s.get('rig_frames', 0)} listed, {s['rig_valid_frames']} pass the valid-frame rule "
                     f"({s.get('valid_rule', '>= 2 markers or >= 8 marker corners')})")
    lines += [f"note: {n}" for n in s.get("notes", [])]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
