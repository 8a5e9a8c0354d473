"""The CLI through click's CliRunner: the main job, errors as one line with exit 2, nothing lost."""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from stereobj_ba.cli import main


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli") / "scene"
    r = CliRunner().invoke(main, ["simulate", str(d), "--preset", "small", "--seed", "4", "--frames", "60"])
    assert r.exit_code == 0, r.output
    return d


def fresh(scene_dir, tmp_path):
    d = tmp_path / "scene"
    shutil.copytree(scene_dir, d)
    return d


def test_solve_then_evaluate(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0, r.output
    for fam in ("static_corners", "rig_corners", "clicks"):
        assert fam in r.output
    assert "iterations" in r.output and "time:" in r.output and "rig frames:" in r.output
    sol = json.loads((d / "solution" / "solution.json").read_text())
    assert sol["format"] == "stereobj-ba.solution/1" and sol["summary"]["status"] == "converged"
    lines = (d / "solution" / "poses.jsonl").read_text().splitlines()
    assert len(lines) == len(sol["rig"]["world_T_left"])
    assert json.loads((d / "solution" / "flags.json").read_text())["format"] == "stereobj-ba.flags/1"
    r = CliRunner().invoke(main, ["evaluate", str(d)])
    assert r.exit_code == 0 and "mean keypoint RMSE" in r.output
    r = CliRunner().invoke(main, ["evaluate", str(d), "--json"])
    assert json.loads(r.output)["mean_keypoint_rmse_mm"] < 2.0


def test_sequential_recipe_and_out_dir(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    out = tmp_path / "elsewhere"
    r = CliRunner().invoke(main, ["solve", str(d), "--graph", "sequential", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert json.loads((out / "solution.json").read_text())["summary"]["recipe"] == "sequential"
    assert not (d / "solution").exists()


def test_bad_file_is_one_line_exit_2_and_keeps_the_solution(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    before = (d / "solution" / "solution.json").read_bytes()
    ann = (d / "annotations.jsonl").read_text().splitlines()
    ann[4] = ann[4].replace('"keypoint":', '"keypoint": "x", "k":')
    (d / "annotations.jsonl").write_text("\n".join(ann) + "\n")
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2
    msg = r.output.strip()
    assert len(msg.splitlines()) == 1 and "annotations.jsonl:5" in msg and "'keypoint'" in msg
    assert "Traceback" not in r.output
    assert (d / "solution" / "solution.json").read_bytes() == before


def test_changed_inputs_keep_the_previous_solution(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    first = json.loads((d / "solution" / "solution.json").read_text())
    # same inputs: overwritten in place, nothing moved
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0 and not (d / "solution" / "previous").exists()
    # changed inputs: the earlier one is kept under previous/
    ann = (d / "annotations.jsonl").read_text().splitlines()
    (d / "annotations.jsonl").write_text("\n".join(ann[:-3]) + "\n")
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0 and "previous" in r.output
    prev = json.loads((d / "solution" / "previous" / "solution.json").read_text())
    assert prev["summary"]["input_hash"] == first["summary"]["input_hash"]
    now = json.loads((d / "solution" / "solution.json").read_text())
    assert now["summary"]["input_hash"] != first["summary"]["input_hash"]
    assert "in place of the one kept there before" not in r.output        # there was none
    # changed once more: previous/ holds one solution, and the output says the first one went
    (d / "annotations.jsonl").write_text("\n".join(ann[:-4]) + "\n")
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0 and "in place of the one kept there before" in r.output, r.output
    prev = json.loads((d / "solution" / "previous" / "solution.json").read_text())
    assert prev["summary"]["input_hash"] == now["summary"]["input_hash"]


def _two_solutions(scene_dir, tmp_path):
    """A scene solved twice from other clicks (so out/ has previous/) and covered, its clicks changed once
    more; the bytes of every output file and of previous/."""
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    ann = (d / "annotations.jsonl").read_text().splitlines()
    (d / "annotations.jsonl").write_text("\n".join(ann[:-2]) + "\n")
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    assert CliRunner().invoke(main, ["covariance", str(d)]).exit_code == 0
    (d / "annotations.jsonl").write_text("\n".join(ann[:-4]) + "\n")
    out = d / "solution"
    snap = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert Path("previous/solution.json") in snap and Path("covariance.json") in snap
    return d, out, snap


def test_a_write_failing_between_its_renames_leaves_the_earlier_set_whole(scene_dir, tmp_path, monkeypatch):
    # a failed rename (or a Ctrl-C) between the renames had left the new poses.jsonl beside the old
    # solution.json, covariance.json deleted
    import stereobj_ba.io.outputs as outputs
    d, out, snap = _two_solutions(scene_dir, tmp_path)
    real, calls = os.replace, []

    def flaky(src, dst):
        calls.append(dst)
        if Path(dst) == out / "flags.json":          # the second rename into place, not a staging write
            raise OSError(5, "Input/output error")
        return real(src, dst)
    monkeypatch.setattr(outputs.os, "replace", flaky)
    r = CliRunner().invoke(main, ["solve", str(d)])
    monkeypatch.undo()
    assert r.exit_code == 2 and out / "poses.jsonl" in [Path(c) for c in calls]
    now = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert now == snap


def test_a_backup_that_fails_half_way_is_never_put_back(scene_dir, tmp_path, monkeypatch):
    # a copy cut short by a full disk (where hard links fail) had been "restored" over the good solution.json
    import errno

    import stereobj_ba.io.outputs as outputs
    d, out, snap = _two_solutions(scene_dir, tmp_path)

    def no_link(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    def half_copy(src, dst):
        Path(dst).write_bytes(Path(src).read_bytes()[:100])
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(outputs.os, "link", no_link)
    monkeypatch.setattr(outputs.shutil, "copy2", half_copy)
    r = CliRunner().invoke(main, ["solve", str(d)])
    monkeypatch.undo()
    assert r.exit_code == 2 and "No space left" in r.output
    assert {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} == snap


def test_a_ctrl_c_between_the_renames_waits_for_them(scene_dir, tmp_path, monkeypatch):
    import signal

    import stereobj_ba.io.outputs as outputs
    d, out, snap = _two_solutions(scene_dir, tmp_path)
    real = os.replace

    def interrupted(src, dst):
        if Path(dst) == out / "poses.jsonl":         # the first rename into place
            signal.raise_signal(signal.SIGINT)
        return real(src, dst)
    monkeypatch.setattr(outputs.os, "replace", interrupted)
    r = CliRunner().invoke(main, ["solve", str(d)])
    monkeypatch.undo()
    assert r.exit_code != 0            # the Ctrl-C, after the last rename
    new = json.loads((out / "solution.json").read_text())["summary"]["input_hash"]
    assert new != json.loads(snap[Path("solution.json")])["summary"]["input_hash"]
    assert (out / "previous" / "solution.json").read_bytes() == snap[Path("solution.json")]
    assert not (out / "covariance.json").exists() and not list(out.glob(".previous*"))


def _edit_json(path, fn):
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


@pytest.mark.parametrize("damage, needle", [
    # a dangling link had read as "no clicks yet"
    (lambda d: ((d / "annotations.jsonl").unlink(), (d / "annotations.jsonl").symlink_to("/nonexistent/a.jsonl")),
     "annotations.jsonl: a symbolic link to /nonexistent/a.jsonl, which does not exist"),
    # a face past the last vertex passed every check, and suggest-frames and the report raised IndexError
    (lambda d: (d / "models" / "hammer.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n0.1 0 0\n0 0.1 0\n3 0 1 7\n"),
     "a face refers to vertex 7, and the mesh has vertices 0..2"),
    # a width with extra zeros cost 931 GiB in suggest-frames
    (lambda d: _edit_json(d / "scene.json", lambda s: s["cameras"]["left"].update(width=10 ** 12)),
     "cameras.left.width"),
    # a lone surrogate in an object name raised UnicodeEncodeError in the input hash
    (lambda d: _edit_json(d / "scene.json", lambda s: s["objects"].update({"\ud800x": s["objects"]["hammer"]})),
     "is empty or not printable text"),
])
def test_damaged_scenes_are_one_line_errors(scene_dir, tmp_path, damage, needle):
    d = fresh(scene_dir, tmp_path)
    damage(d)
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and needle in r.output and "Traceback" not in r.output, r.output


def test_a_leftover_previous_staging_file_is_no_error(scene_dir, tmp_path):
    # it said only "Not a directory"
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    (d / "solution" / ".previous.tmp").write_text("x")
    ann = (d / "annotations.jsonl").read_text().splitlines()
    (d / "annotations.jsonl").write_text("\n".join(ann[:-2]) + "\n")
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0 and (d / "solution" / "previous" / "solution.json").is_file(), r.output


@pytest.mark.parametrize("args,needle", [
    (["simulate", "{tmp}/sim", "--noise-scale", "1e308"], "'--noise-scale'"),      # had raised in the JSON writer
    (["solve", "/nonexistent/scene"], "not a scene directory"),
    (["detect", "/nonexistent/scene"], "/nonexistent/scene: not a scene directory"),      # as the others say it
    (["solve", "{scene}", "--graph", "nosuch"], "no recipe named 'nosuch'"),
    (["evaluate", "{scene}", "--solution", "/nonexistent"], "solution.json"),
    # command-line mistakes are one line too (click's usage block is not)
    (["suggest-frames", "{scene}", "--object", "hammer", "-n", "0"], "'-n'"),
    (["suggest-frames", "{scene}", "--object", "hammer", "--right-view-p", "nan"], "not a finite number"),
    (["detect", "{scene}", "--detector", "zz"], "'--detector'"),
    (["simulate", "{tmp}/sim", "--noise-scale", "nan"], "not a finite number"),
    (["simulate", "{tmp}/sim", "--frames", "0"], "'--frames'"),
    (["simulate", "{tmp}/sim", "--seed", "-1"], "'--seed'"),
    (["detect", "{scene}", "--video", "left={scene}/scene.json", "--video", "left={scene}/scene.json"], "has two videos"),
    (["nosuchcommand"], "No such command"),
])
def test_user_errors_exit_2(scene_dir, tmp_path, args, needle):
    args = [a.replace("{scene}", str(scene_dir)).replace("{tmp}", str(tmp_path)) for a in args]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and needle in r.output and "Traceback" not in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and r.output.startswith("stereobj-ba: error: "), r.output
    assert not (tmp_path / "sim").exists()


def test_help_and_version_exit_0():
    for args in (["--help"], ["solve", "--help"], ["--version"]):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 0 and r.output.strip(), (args, r.output)


def test_unwritable_output_fails_before_the_solve(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    r = CliRunner().invoke(main, ["solve", str(d), "--out", str(d / "scene.json" / "sub")])
    assert r.exit_code == 2 and "scene.json/sub" in r.output and "cannot create the output directory" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (d / "solution").exists()


def test_a_result_that_cannot_be_written_leaves_the_earlier_solution_whole(scene_dir, tmp_path, monkeypatch):
    import stereobj_ba.io.outputs as outputs
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    assert CliRunner().invoke(main, ["covariance", str(d)]).exit_code == 0
    sol = d / "solution"
    before = {p.name: p.read_bytes() for p in sol.iterdir() if p.is_file()}
    assert set(before) == {"solution.json", "poses.jsonl", "flags.json", "covariance.json"}
    ann = (d / "annotations.jsonl").read_text().splitlines()
    (d / "annotations.jsonl").write_text("\n".join(ann[:-3]) + "\n")       # other inputs: previous/ would be made

    def broken(est, fmt):                       # a result with a NaN where the contract allows none
        out = outputs_estimate_to_json(est, fmt)
        out["rig"]["world_T_left"][next(iter(out["rig"]["world_T_left"]))][0][0] = float("nan")
        return out
    outputs_estimate_to_json = outputs.estimate_to_json
    monkeypatch.setattr(outputs, "estimate_to_json", broken)
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code != 0
    assert {p.name: p.read_bytes() for p in sol.iterdir() if p.is_file()} == before
    assert not (sol / "previous").exists() and not [p for p in sol.iterdir() if p.name.startswith(".")]


def test_a_failed_solve_leaves_no_output_directory_and_no_staging(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    (d / "annotations.jsonl").write_text("")           # nothing to place: the solve fails, nothing is written
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and not (d / "solution").exists(), r.output
    d = fresh(scene_dir, tmp_path / "b")
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    sol = d / "solution"
    before = {p.name: p.read_bytes() for p in sol.iterdir()}
    (sol / "previous").write_text("a file of the user's, where the earlier solution would go")
    ann = (d / "annotations.jsonl").read_text().splitlines()
    (d / "annotations.jsonl").write_text("\n".join(ann[:-1]) + "\n")       # other inputs: previous/ is needed
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and "previous: not a directory" in r.output and len(r.output.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in sol.iterdir() if p.name != "previous"} == before
    assert (sol / "previous").read_text().startswith("a file of the user's")


def test_a_scene_without_objects_solves_and_writes_valid_json(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    spec = json.loads((d / "scene.json").read_text())
    spec["objects"] = {}
    (d / "scene.json").write_text(json.dumps(spec))
    (d / "annotations.jsonl").unlink()
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0, r.output
    s = json.loads((d / "solution" / "solution.json").read_text())["summary"]
    assert s["noise"]["clicks"]["measurements"] == 0 and s["noise"]["clicks"]["recipe_sigma_px"] is None


def test_a_stale_solution_is_refused(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    ann = (d / "annotations.jsonl").read_text().splitlines()
    (d / "annotations.jsonl").write_text("\n".join(ann[:-3]) + "\n")
    for cmd in (["covariance", str(d)], ["evaluate", str(d)], ["suggest-frames", str(d), "--object", "hammer"]):
        r = CliRunner().invoke(main, cmd)
        assert r.exit_code == 2 and "made from other inputs" in r.output and "stereobj-ba solve" in r.output, r.output
    assert not (d / "solution" / "covariance.json").exists()


def test_covariance_and_suggest_use_the_custom_recipe_the_solve_used(scene_dir, tmp_path):
    """The summary keeps the recipe's settings: later commands rebuild the solve's graph even after its
    file moved, under a project's own graphs/ folder, or with a name that a shipped recipe has."""
    from stereobj_ba.recipe import _recipes_dir
    d = fresh(scene_dir, tmp_path)
    text = (_recipes_dir() / "default.toml").read_text()
    custom = text.replace("click_px = 1.0", "click_px = 2.5").replace("estimate = true", "estimate = false")
    assert custom.count("2.5") == 1 and "estimate = false" in custom
    (tmp_path / "graphs").mkdir()
    rec = tmp_path / "graphs" / "default.toml"          # same name as the shipped one, other settings
    rec.write_text(custom)
    assert CliRunner().invoke(main, ["solve", str(d), "--graph", str(rec)]).exit_code == 0
    rec.rename(tmp_path / "moved.toml")
    r = CliRunner().invoke(main, ["covariance", str(d)])
    assert r.exit_code == 0, r.output
    cov = json.loads((d / "solution" / "covariance.json").read_text())
    assert cov["noise"]["clicks"]["recipe_sigma_px"] == pytest.approx(2.5)
    assert CliRunner().invoke(main, ["evaluate", str(d)]).exit_code == 0
    r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "hammer", "-n", "2"])
    assert r.exit_code == 0 and "next frames" in r.output, r.output


def test_a_renamed_recipe_or_a_backup_detections_file_is_not_a_change(scene_dir, tmp_path):
    from stereobj_ba.recipe import _recipes_dir
    d = fresh(scene_dir, tmp_path)
    a = tmp_path / "a.toml"
    a.write_text((_recipes_dir() / "default.toml").read_text().replace('name = "default"\n', ""))
    assert CliRunner().invoke(main, ["solve", str(d), "--graph", str(a)]).exit_code == 0
    shutil.copy(d / "detections" / "rig.jsonl", d / "detections" / "rig.backup.jsonl")
    a.rename(tmp_path / "b.toml")
    r = CliRunner().invoke(main, ["solve", str(d), "--graph", str(tmp_path / "b.toml")])
    assert r.exit_code == 0 and not (d / "solution" / "previous").exists(), r.output
    assert CliRunner().invoke(main, ["covariance", str(d)]).exit_code == 0


def test_covariance_frames_must_be_solved_frames(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    r = CliRunner().invoke(main, ["covariance", str(d), "--frames", "99999"])
    assert r.exit_code == 2 and "99999" in r.output and len(r.output.strip().splitlines()) == 1, r.output


@pytest.mark.parametrize("content", [b"", b"ply\nformat ascii 1.0\nelement vertex 3\n", b"not a mesh at all"])
def test_a_broken_mesh_is_one_line(scene_dir, tmp_path, content):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    model = json.loads((d / "scene.json").read_text())["objects"]["hammer"]["model"]
    (d / model).write_bytes(content)
    for cmd in (["evaluate", str(d)], ["suggest-frames", str(d), "--object", "hammer"]):
        r = CliRunner().invoke(main, cmd)
        assert r.exit_code == 2 and model in r.output and "mesh" in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1


@pytest.mark.parametrize("scale, words", [(1000.0, "millimetres"), (40.0, "same units")])
def test_a_mesh_in_other_units_than_metres_is_refused(scene_dir, tmp_path, scale, words):
    """A CAD export in millimetres (or centimetres) had given ADD 97 mm for a 0.14 mm pose error."""
    import trimesh
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    model = json.loads((d / "scene.json").read_text())["objects"]["hammer"]["model"]
    mesh = trimesh.load(d / model, force="mesh", process=False)
    mesh.apply_scale(scale)
    mesh.export(d / model)
    for cmd in (["evaluate", str(d)], ["suggest-frames", str(d), "--object", "hammer"], ["solve", str(d)]):
        r = CliRunner().invoke(main, cmd)
        assert r.exit_code == 2 and model in r.output and words in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1


def test_from_pixels_detect_solve_covariance(tmp_path):
    """data_samples/rendered has images but no detections: detect -> solve -> covariance from pixels."""
    from pathlib import Path
    src = Path(__file__).resolve().parents[1] / "data_samples" / "rendered"
    d = tmp_path / "rendered"
    shutil.copytree(src, d, ignore=shutil.ignore_patterns("detections", "solution"))
    r = CliRunner().invoke(main, ["detect", str(d), "--no-progress", "--workers", "2"])
    assert r.exit_code == 0, r.output
    assert "20 pass the valid-frame rule" in r.output
    assert (d / "detections" / "rig.jsonl").exists()
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    ev = json.loads(CliRunner().invoke(main, ["evaluate", str(d), "--json"]).output)
    assert ev["mean_keypoint_rmse_mm"] < 0.6
    r = CliRunner().invoke(main, ["covariance", str(d)])
    assert r.exit_code == 0 and (d / "solution" / "covariance.json").exists()
    n_default = sum(len(v) for line in (d / "detections" / "rig.jsonl").read_text().splitlines()
                    for k, v in json.loads(line).items() if k in ("left", "right"))
    r = CliRunner().invoke(main, ["detect", str(d), "--no-progress", "--no-resume", "--thorough"])
    assert r.exit_code == 0 and "20 pass the valid-frame rule" in r.output
    n_thorough = sum(len(v) for line in (d / "detections" / "rig.jsonl").read_text().splitlines()
                     for k, v in json.loads(line).items() if k in ("left", "right"))
    # the full-resolution whole-image pass changes a few tags at most (250 vs 251 when written)
    assert abs(n_thorough - n_default) <= 0.02 * n_default


def test_report_paths_and_frames_are_checked_before_anything_is_written(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    before = (d / "solution" / "solution.json").read_bytes()
    r = CliRunner().invoke(main, ["covariance", str(d), "--html", str(d / "solution" / "solution.json")])
    assert r.exit_code == 2 and "'--html'" in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert (d / "solution" / "solution.json").read_bytes() == before
    r = CliRunner().invoke(main, ["covariance", str(d), "--frames", ","])
    assert r.exit_code == 2 and "comma-separated frame numbers" in r.output, r.output
    for odd in ("1_0", "\uff11", "-1", "1e2"):            # int() would read the first two as 10 and 1
        r = CliRunner().invoke(main, ["covariance", str(d), "--frames", odd])
        assert r.exit_code == 2 and "comma-separated frame numbers" in r.output, (odd, r.output)
    assert not (d / "solution" / "covariance.json").exists()


def test_simulate_does_not_replace_a_scene_unless_asked(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    before = (d / "scene.json").read_bytes()
    r = CliRunner().invoke(main, ["simulate", str(d), "--seed", "9", "--frames", "30"])
    assert r.exit_code == 2 and "--overwrite" in r.output and (d / "scene.json").read_bytes() == before
    (d / "images" / "rig" / "left").mkdir(parents=True)
    (d / "images" / "rig" / "left" / "000000.png").write_bytes(b"an old scene's picture")
    (d / "detections" / "static_9.jsonl").write_text("")
    r = CliRunner().invoke(main, ["simulate", str(d), "--seed", "9", "--frames", "30", "--overwrite"])
    assert r.exit_code == 0 and (d / "scene.json").read_bytes() != before
    assert not (d / "images").exists() and not (d / "detections" / "static_9.jsonl").exists()


def test_graph_must_be_the_solve_recipe_when_the_summary_keeps_it(scene_dir, tmp_path):
    from stereobj_ba.recipe import _recipes_dir
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    other = tmp_path / "other.toml"
    other.write_text((_recipes_dir() / "default.toml").read_text().replace("click_px = 1.0", "click_px = 3.0"))
    r = CliRunner().invoke(main, ["covariance", str(d), "--graph", str(other)])
    assert r.exit_code == 2 and "not the recipe the solution was solved with" in r.output, r.output
    assert f"--graph 'default' ({other}):" in r.output      # the copy keeps its name: the file tells them apart
    r = CliRunner().invoke(main, ["solve", str(d), "--graph", str(other)])
    assert r.exit_code == 0 and f"with recipe 'default' ({other}):" in r.output.splitlines()[0], r.output
    r = CliRunner().invoke(main, ["covariance", str(d), "--graph", "default"])
    assert r.exit_code == 2 and "--graph 'default': not the recipe" in r.output, r.output   # not graphs/default.toml
    assert CliRunner().invoke(main, ["solve", str(d)]).output.startswith(f"solved {d / 'solution' / 'solution.json'} "
                                                                         f"with recipe 'default': ")
    same = tmp_path / "same.toml"
    same.write_text((_recipes_dir() / "default.toml").read_text())
    assert CliRunner().invoke(main, ["covariance", str(d), "--graph", str(same)]).exit_code == 0
    # a sequential solution has no joint-graph labeling error: the joint graph's would understate it
    assert CliRunner().invoke(main, ["solve", str(d), "--graph", "sequential"]).exit_code == 0
    for g in ("sequential", "default"):
        r = CliRunner().invoke(main, ["covariance", str(d), "--graph", g])
        assert r.exit_code == 2 and "sequential" in r.output and "understate" in r.output, (g, r.output)
        assert len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "hammer", "-n", "2", "--method", "information"])
    assert r.exit_code == 2 and "understate" in r.output and "--method fps" in r.output, r.output
    assert "solution.json" in r.output
    for extra in (["--method", "fps"], []):           # fps is also the default for a sequential solution
        r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "hammer", "-n", "2"] + extra)
        assert r.exit_code == 0 and "method fps" in r.output and "a sequential solution" in r.output, r.output
    r = CliRunner().invoke(main, ["solve", str(d), "--graph", "sequential", "--warm"])
    assert r.exit_code == 2 and "--warm does nothing with a sequential recipe" in r.output, r.output
    r = CliRunner().invoke(main, ["solve", str(d), "--graph", "sequential"])
    assert "the sequential recipe applies no estimate" in r.output, r.output


def test_an_object_without_clicks_is_solved_around_but_never_written_without_a_pose(scene_dir, tmp_path):
    """poses.jsonl lists every object of the scene (the contract): the CLI refuses to write a solution
    without one, leaving the earlier one whole; the library solves the rest, and FPS suggests frames."""
    import stereobj_ba as sb
    from stereobj_ba.suggest import suggest_frames
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    before = {p.name: p.read_bytes() for p in (d / "solution").iterdir() if p.is_file()}
    ann = [x for x in (d / "annotations.jsonl").read_text().splitlines() if '"hammer"' not in x]
    (d / "annotations.jsonl").write_text("\n".join(ann) + "\n")
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and "object 'hammer': no click in a posed rig frame yet" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in (d / "solution").iterdir() if p.is_file()} == before
    assert not (d / "solution" / "previous").exists()
    sc = sb.load_scene(d)
    res = sb.solve(sc)
    assert "hammer" not in res.estimate.world_T_object and list(res.summary["objects_not_solved"]) == ["hammer"]
    out = suggest_frames(sc, res.estimate, "hammer", 4)
    assert len({s.frame for s in out}) == 4 and all(s.predicted_keypoint_rmse_m is None for s in out)
    assert {s.frame for s in out} <= set(res.estimate.rig_frames.tolist())
    with pytest.raises(sb.StereoObjBAError, match="--method fps"):
        suggest_frames(sc, res.estimate, "hammer", 4, "information")
    # the command line: the solution on disk is stale and none can be written, so it solves in memory
    r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "hammer", "-n", "3"])
    assert r.exit_code == 0 and "these suggestions are from a solve in memory" in r.output, r.output
    assert "made from other inputs" in r.output
    rows = [ln.split() for ln in r.output.splitlines() if ln.strip() and ln.split()[0].isdigit()]
    assert len(rows) == 3 and {int(x[0]) for x in rows} <= set(res.estimate.rig_frames.tolist())
    # the information method cannot rank frames for it: one error line, not a note promising suggestions too
    r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "hammer", "-n", "3", "--method", "information"])
    assert r.exit_code == 2 and "--method fps" in r.output and "note" not in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "bracket", "-n", "2"])
    assert r.exit_code == 0 and "method information" in r.output, r.output
    shutil.rmtree(d / "solution")
    r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "hammer", "-n", "3"])
    assert r.exit_code == 0 and "file not found, and no solution can be written" in r.output, r.output


def test_a_scene_without_rig_frames_says_so(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    (d / "detections" / "rig.jsonl").write_text("")
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and "no rig frame could be posed" in r.output and len(r.output.strip().splitlines()) == 1


def test_html_report_when_a_rig_frame_cannot_be_marginalised_alone(tmp_path):
    """data_samples/small with bracket placed from its first 4 clicks (one view of frame 25): GTSAM
    cannot marginalise that rig frame alone; the report plots no sigma for it instead of failing."""
    from pathlib import Path
    d = tmp_path / "scene"
    shutil.copytree(Path(__file__).resolve().parent.parent / "data_samples" / "small", d,
                    ignore=shutil.ignore_patterns("solution"))
    rows = [json.loads(x) for x in (d / "annotations.jsonl").read_text().splitlines() if x.strip()]
    rows = [r for r in rows if r["object"] != "bracket"] + [r for r in rows if r["object"] == "bracket"][:4]
    assert {(r["frame"], r["view"]) for r in rows[-4:]} == {(25, "left")}
    (d / "annotations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    r = CliRunner().invoke(main, ["covariance", str(d), "--html", str(tmp_path / "r.html")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "r.html").read_text().lower().startswith("<!doctype html")
    cov = json.loads((d / "solution" / "covariance.json").read_text())
    assert "bracket" in cov["objects"]


def test_simulate_refuses_a_folder_with_another_scenes_files(tmp_path):
    out = tmp_path / "o"
    (out / "images").mkdir(parents=True)
    (out / "images" / "holiday.png").write_bytes(b"mine")
    (out / "models").mkdir()
    (out / "models" / "mine.stl").write_bytes(b"mine too")
    # no scene.json: not a scene, so not replaced even with --overwrite (that deleted the user's files)
    for extra in ([], ["--overwrite"]):
        r = CliRunner().invoke(main, ["simulate", str(out), "--frames", "20"] + extra)
        assert r.exit_code == 2 and "no scene.json" in r.output, r.output
        assert (out / "images" / "holiday.png").read_bytes() == b"mine" and (out / "models" / "mine.stl").is_file()
    shutil.rmtree(out)
    assert CliRunner().invoke(main, ["simulate", str(out), "--frames", "20"]).exit_code == 0
    r = CliRunner().invoke(main, ["simulate", str(out), "--frames", "20"])
    assert r.exit_code == 2 and "--overwrite" in r.output, r.output
    (out / "images").symlink_to(tmp_path)                   # a link is removed, never what it points at
    r = CliRunner().invoke(main, ["simulate", str(out), "--frames", "20", "--overwrite"])
    assert r.exit_code == 0 and not os.path.lexists(out / "images") and tmp_path.is_dir(), r.output


def test_a_missing_model_file_is_named(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    spec = json.loads((d / "scene.json").read_text())
    spec["objects"]["hammer"]["model"] = "models/nosuch.ply"
    (d / "scene.json").write_text(json.dumps(spec))
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0 and "note: model file not found for 'hammer' (models/nosuch.ply)" in r.output, r.output
    r = CliRunner().invoke(main, ["covariance", str(d)])
    assert r.exit_code == 0 and "'hammer' (models/nosuch.ply): its expected ADD is over its keypoints" in r.output


@pytest.mark.parametrize("args, needle", [
    (["covariance", "{scene}", "--workers", "3"], "--workers does nothing without --monte-carlo"),
    (["simulate", "{tmp}/sim", "--jpeg", "75"], "--jpeg does nothing without --images"),
    (["simulate", "{tmp}/sim", "--static-images", "1"], "--static-images does nothing without --images"),
    (["simulate", "{tmp}/sim", "--workers", "1"], "--workers does nothing without --images"),
    (["detect", "{scene}", "--detector", "apriltag3", "--thorough"], "--thorough does nothing without --detector hybrid"),
])
def test_an_option_that_would_do_nothing_is_refused(scene_dir, tmp_path, args, needle):
    args = [a.replace("{scene}", str(scene_dir)).replace("{tmp}", str(tmp_path)) for a in args]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and needle in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "sim").exists()


def test_commands_that_need_a_solution_say_to_solve_first(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    for cmd in (["covariance", str(d)], ["evaluate", str(d)], ["suggest-frames", str(d), "--object", "hammer"]):
        r = CliRunner().invoke(main, cmd)
        assert r.exit_code == 2 and f"file not found (run 'stereobj-ba solve {d}' first)" in r.output, r.output


def test_warm_with_an_unreadable_earlier_solution_solves_cold(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    (d / "solution" / "solution.json").write_text('{"format": "stereobj-ba.solution/1", "static')
    r = CliRunner().invoke(main, ["solve", str(d), "--warm"])
    assert r.exit_code == 0 and "--warm: the earlier solution could not be read" in r.output, r.output
    assert json.loads((d / "solution" / "solution.json").read_text())["summary"]["warm_start"] is None
    assert (d / "solution" / "previous" / "solution.json").read_text().startswith('{"format"')
    r = CliRunner().invoke(main, ["solve", str(d), "--warm"])
    assert r.exit_code == 0 and "warm start from the earlier solution" in r.output, r.output


def test_output_problems_are_found_before_the_solve(scene_dir, tmp_path, monkeypatch):
    import importlib
    solve_mod = importlib.import_module("stereobj_ba.solve")
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    (d / "solution" / "previous").write_text("the user's")
    called = []
    monkeypatch.setattr(solve_mod, "solve", lambda *a, **k: called.append(1))
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and "previous: not a directory" in r.output and not called, r.output
    (d / "solution" / "previous").unlink()
    (d / "solution" / "previous").symlink_to(tmp_path / "nowhere")
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and "previous: not a directory" in r.output and not called, r.output
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere" / "x")
    r = CliRunner().invoke(main, ["solve", str(d), "--out", str(tmp_path / "dangling")])
    assert r.exit_code == 2 and "symbolic link to nothing" in r.output and not called, r.output


@pytest.mark.parametrize("which", ["legacy_input_hash", "files_input_hash"])
def test_an_earlier_versions_solution_is_named_as_such(scene_dir, tmp_path, which):
    import importlib
    from stereobj_ba.io.scene_io import load_scene
    from stereobj_ba.recipe import load_recipe
    old_hash = getattr(importlib.import_module("stereobj_ba.solve"), which)
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    p = d / "solution" / "solution.json"
    sol = json.loads(p.read_text())
    sol["summary"]["input_hash"] = old_hash(load_scene(d), load_recipe("default"))
    p.write_text(json.dumps(sol))
    r = CliRunner().invoke(main, ["evaluate", str(d)])
    assert r.exit_code == 2 and "made by an earlier stereobj-ba" in r.output and "inputs are unchanged" in r.output


def test_a_solution_of_a_scene_changed_on_disk_after_loading_is_stale(scene_dir, tmp_path):
    """The hash had been taken from the files when the solve ran: a loaded scene solved after its
    detections moved 5 px on disk got the new files' hash, and covariance and evaluate took it."""
    import stereobj_ba as sb
    from stereobj_ba.io.outputs import write_solution
    d = fresh(scene_dir, tmp_path)
    sc = sb.load_scene(d)
    rig = d / "detections" / "rig.jsonl"
    rows = [json.loads(x) for x in rig.read_text().splitlines() if x.strip()]
    for tid, c in rows[10]["left"].items():
        rows[10]["left"][tid] = [[u + 5.0, v] for u, v in c]
    rig.write_text("".join(json.dumps(r) + "\n" for r in rows))
    write_solution(sb.solve(sc), d / "solution")                  # the scene as loaded, before the edit
    for cmd in ("covariance", "evaluate"):
        r = CliRunner().invoke(main, [cmd, str(d)])
        assert r.exit_code == 2 and "made from other inputs" in r.output, r.output
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    assert CliRunner().invoke(main, ["evaluate", str(d)]).exit_code == 0


def test_a_malformed_flag_in_the_earlier_solution_does_not_break_a_warm_solve(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    p = d / "solution" / "solution.json"
    sol = json.loads(p.read_text())
    sol["summary"]["flagged_clicks"] = [{"line": 3, "action": "dropped", "frame": {"a": 1}, "object": ["x"]}]
    p.write_text(json.dumps(sol))
    r = CliRunner().invoke(main, ["solve", str(d), "--warm"])
    assert r.exit_code == 0 and "Traceback" not in r.output, r.output


def test_an_error_is_one_line_whatever_its_message_holds(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    spec = json.loads((d / "scene.json").read_text())
    spec["objects"]["ham\u2028mer\nx"] = spec["objects"].pop("hammer")
    (d / "scene.json").write_text(json.dumps(spec))
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2, r.output
    assert len(r.output.strip().splitlines()) == 1 and "\u2028" not in r.output, repr(r.output)


def test_output_piped_into_a_reader_that_left_is_not_an_error(scene_dir, tmp_path):
    # `stereobj-ba evaluate SCENE | head -1`: the pipe closes before the output is written; that is no
    # user mistake (no "error:" line, no exit 2), the command stops quietly as click does
    import subprocess
    import sys
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    p = subprocess.Popen([sys.executable, "-c", "from stereobj_ba.cli import main; main()", "evaluate", str(d)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait() != 2 and "error" not in err, err


def test_the_cli_run_in_process_leaves_sigterm_as_it_was(scene_dir, tmp_path):
    import signal
    before = signal.getsignal(signal.SIGTERM)
    CliRunner().invoke(main, ["solve", str(fresh(scene_dir, tmp_path))])
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_read_only_solution_is_refused_before_the_covariance_work(scene_dir, tmp_path, monkeypatch):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    import importlib
    cov_mod = importlib.import_module("stereobj_ba.covariance")
    ran = []
    monkeypatch.setattr(cov_mod, "covariance", lambda *a, **k: ran.append(1))
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == d / "solution" else real(p, mode))
    r = CliRunner().invoke(main, ["covariance", str(d)])
    assert r.exit_code == 2 and "cannot write" in r.output and not ran, r.output


def _render_workers_of(pid: int) -> list[int]:
    """pids of render workers started by process pid (their job file's path holds its pid)."""
    out = []
    for p in Path("/proc").iterdir():
        try:
            cmd = (p / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"stereobj_ba.render" in cmd and any(f"stereobj-render.{pid}-".encode() in c for c in cmd):
            out.append(int(p.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="needs /proc to find the workers")
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_a_killed_command_leaves_no_workers_and_no_half_written_scene(tmp_path, sig):
    # `kill PID` (a scheduler, timeout) signals the command alone: SIGTERM runs Ctrl-C's clean-up (exit
    # 143, nothing half-written); after SIGKILL nothing can, but the workers die with it and the next run
    # removes the staging it left
    import signal
    import subprocess
    import sys
    import time
    out = tmp_path / "scene"
    cmd = [sys.executable, "-c", "from stereobj_ba.cli import main; main()", "simulate", str(out), "--preset",
           "small", "--seed", "2", "--images", "--static-images", "1", "--workers", "2"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.time()
    while not _render_workers_of(p.pid) and time.time() - t0 < 60 and p.poll() is None:
        time.sleep(0.1)
    assert _render_workers_of(p.pid), "the render workers never started"
    time.sleep(0.5)
    p.send_signal(getattr(signal, sig))
    _, err = p.communicate(timeout=30)
    t0 = time.time()
    while _render_workers_of(p.pid) and time.time() - t0 < 10:
        time.sleep(0.1)
    assert _render_workers_of(p.pid) == []
    if sig == "SIGTERM":
        assert p.returncode == 143 and "terminated" in err.decode(), (p.returncode, err)
        assert not out.exists()                               # nothing half-written, not even OUT
    else:
        assert p.returncode == -9 and not (out / "scene.json").exists()
        assert sorted(x.name.split(".")[1] for x in out.iterdir()) == ["old", "stage"]     # its staging only
        r = CliRunner().invoke(main, ["simulate", str(out), "--preset", "small", "--seed", "2", "--frames", "20"])
        assert r.exit_code == 0, r.output
        assert not [x.name for x in out.iterdir() if x.name.startswith(".")]    # the stale staging is gone


def test_a_failed_simulate_leaves_what_another_run_wrote_into_out(tmp_path, monkeypatch):
    # OUT did not exist; while this run works, another one writes a scene into it; this run then fails:
    # it takes only what is its own (the other scene stays)
    out = tmp_path / "scene"
    import stereobj_ba.simulate as sim_mod

    def other_run_then_fail(sim, stage):
        (out / "scene.json").write_text("another run's")
        raise OSError(28, "No space left on device", str(stage / "scene.json"))

    monkeypatch.setattr(sim_mod, "write_scene", other_run_then_fail)
    r = CliRunner().invoke(main, ["simulate", str(out), "--preset", "small", "--seed", "1", "--frames", "20"])
    assert r.exit_code == 2 and str(out / "scene.json") in r.output, r.output
    assert sorted(p.name for p in out.iterdir()) == ["scene.json"] and (out / "scene.json").read_text() == "another run's"


def test_a_simulate_refused_by_another_run_does_not_take_its_directory(tmp_path, monkeypatch):
    # both runs saw OUT missing; the other made it and holds its lock: this one, refused, must not remove
    # it (the other's staging directory would then fail to be made, after all its work)
    from contextlib import contextmanager

    from stereobj_ba.errors import StereoObjBAError
    from stereobj_ba.io import atomic
    out = tmp_path / "new"

    @contextmanager
    def other_run_holds_it(d, wait_s=None, doing=""):
        Path(d).mkdir()
        raise StereoObjBAError(f"{d}: another stereobj-ba process is {doing}")
        yield
    monkeypatch.setattr(atomic, "dir_lock", other_run_holds_it)
    r = CliRunner().invoke(main, ["simulate", str(out), "--preset", "small", "--seed", "1", "--frames", "20"])
    assert r.exit_code == 2 and "another stereobj-ba process" in r.output, r.output
    assert out.is_dir()


def test_an_overwrite_that_fails_midway_puts_the_old_scene_back(tmp_path, monkeypatch):
    out = tmp_path / "scene"
    assert CliRunner().invoke(main, ["simulate", str(out), "--preset", "small", "--seed", "1", "--frames",
                                     "20"]).exit_code == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    import stereobj_ba.cli as cli_mod
    real, calls = os.replace, []

    def flaky(src, dst):
        calls.append(dst)
        if ".stage." in str(src) and Path(dst).name == "models":        # a move of the new scene fails
            raise OSError(18, "Invalid cross-device link", str(src))
        return real(src, dst)

    monkeypatch.setattr(cli_mod.os, "replace", flaky)
    r = CliRunner().invoke(main, ["simulate", str(out), "--preset", "small", "--seed", "2", "--frames", "20",
                                  "--overwrite"])
    monkeypatch.undo()
    assert r.exit_code == 2 and "Invalid cross-device link" in r.output and "wrote" not in r.output, r.output
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before                                     # the old scene, whole


def test_a_second_writer_into_one_directory_is_refused_or_waits(scene_dir, tmp_path, monkeypatch):
    # simulate refuses at once while another run writes into OUT; a solve waits for another writer of its
    # solution/ (here: it waits 0.2 s, then gives up with one line, and the solution it would replace stays)
    from stereobj_ba.io import atomic
    out = tmp_path / "new"
    with atomic.dir_lock(out):
        r = CliRunner().invoke(main, ["simulate", str(out), "--preset", "small", "--seed", "1", "--frames", "20"])
    assert r.exit_code == 2 and f"{out}: another stereobj-ba process is writing a scene there" in r.output, r.output
    assert list(out.iterdir()) == []
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    before = (d / "solution" / "solution.json").read_bytes()
    (d / "annotations.jsonl").write_text("".join((d / "annotations.jsonl").read_text().splitlines(True)[:-3]))
    monkeypatch.setattr(atomic, "LOCK_WAIT_S", 0.2)
    with atomic.dir_lock(d / "solution"):
        r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and "another stereobj-ba process is writing a solution there" in r.output, r.output
    assert (d / "solution" / "solution.json").read_bytes() == before and not (d / "solution" / "previous").exists()


def test_covariance_is_not_written_for_a_solution_another_solve_replaced_meanwhile(scene_dir, tmp_path, monkeypatch):
    import importlib

    from stereobj_ba.io.atomic import write_bytes_atomic
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    sol = d / "solution" / "solution.json"
    cov = importlib.import_module("stereobj_ba.covariance")
    real = cov.covariance

    def and_a_solve_meanwhile(*a, **k):
        rep = real(*a, **k)
        write_bytes_atomic(sol, sol.read_bytes())                 # another solve renamed its solution in
        return rep

    monkeypatch.setattr(cov, "covariance", and_a_solve_meanwhile)
    r = CliRunner().invoke(main, ["covariance", str(d)])
    assert r.exit_code == 2 and f"{sol}: another solve replaced it while its covariance was computed" in r.output
    assert not (d / "solution" / "covariance.json").exists()
    monkeypatch.undo()
    assert CliRunner().invoke(main, ["covariance", str(d)]).exit_code == 0
    assert (d / "solution" / "covariance.json").exists()


def test_solve_notes_rig_frames_with_a_view_missing(scene_dir, tmp_path):
    # a detect that did not finish leaves a view out of a line (so a re-run tries it again): the solve says so
    d = fresh(scene_dir, tmp_path)
    p = d / "detections" / "rig.jsonl"
    rows = [json.loads(x) for x in p.read_text().splitlines()]
    for r in rows[:3]:
        del r["right"]
    p.write_text("".join(json.dumps(r) + "\n" for r in rows))
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0, r.output
    assert f"note: {p}: 3 of {len(rows)} frames have no 'right' view" in r.output


def test_an_output_directory_a_file_cannot_be_made_in_fails_before_the_work(scene_dir, tmp_path):
    # os.access says yes to root anywhere, and to /proc; the check makes (and removes) a file there
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    if not Path("/proc/self").is_dir():
        pytest.skip("no /proc")
    r = CliRunner().invoke(main, ["covariance", str(d), "--html", "/proc/report.html"])
    assert r.exit_code == 2 and "/proc/report.html: cannot write into the output directory" not in r.output
    assert "/proc: cannot write into the output directory" in r.output, r.output
    assert not (d / "solution" / "covariance.json").exists()


def test_suggest_frames_notes_a_missing_model(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    spec = json.loads((d / "scene.json").read_text())
    spec["objects"]["hammer"]["model"] = "models/nope.ply"
    (d / "scene.json").write_text(json.dumps(spec))
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "hammer", "-n", "2"])
    assert r.exit_code == 0 and "note: model file not found for 'hammer' (models/nope.ply)" in r.output, r.output


@pytest.mark.parametrize("rig_kernel", ["cauchy", "none"])
def test_a_one_static_camera_scene_solves_every_rig_frame(tmp_path, rig_kernel):
    # one static camera triangulates the markers badly (one view each, 13-38 mm off). Without a kernel on
    # the rig corners PnP against them left 73 of 150 frames out ("no consistent pose"), which the
    # optimised markers pose in a second pass; with the default's, all but 2 are posed in the first pass
    # by the corners that agree within 10 px (the same errors: mean keypoint RMSE 0.635 mm both ways)
    d = tmp_path / "one"
    assert CliRunner().invoke(main, ["simulate", str(d), "--seed", "2"]).exit_code == 0
    spec = json.loads((d / "scene.json").read_text())
    spec["static_cameras"] = ["static_1"]
    del spec["cameras"]["static_2"]
    (d / "scene.json").write_text(json.dumps(spec))
    (d / "detections" / "static_2.jsonl").unlink()
    args = []
    if rig_kernel == "none":
        (tmp_path / "ls.toml").write_text('[robust]\nrig_corners = { name = "none" }\n')
        args = ["--graph", str(tmp_path / "ls.toml")]
    r = CliRunner().invoke(main, ["solve", str(d), *args])
    assert r.exit_code == 0 and "rig frames: 150 solved, 0 left out" in r.output, r.output
    s = json.loads((d / "solution" / "solution.json").read_text())["summary"]
    assert s["warm_start"] is None
    if rig_kernel == "none":
        assert len(s["frames_reposed"]) > 50
    else:
        assert len(s.get("frames_reposed", [])) <= 5


def test_an_edited_solution_or_a_scene_without_clicks_is_one_line(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    p = d / "solution" / "solution.json"
    sol = json.loads(p.read_text())
    t = sorted(sol["markers"], key=int)[0]
    del sol["markers"][t]                          # a marker the solve used, gone from the file
    out = tmp_path / "edited"
    out.mkdir()
    (out / "solution.json").write_text(json.dumps(sol))
    for cmd in ("covariance", "evaluate"):
        r = CliRunner().invoke(main, [cmd, str(d), "--solution", str(out)])
        assert r.exit_code == 2 and f"markers: no estimate for tag {t}, which the solved rig frames see" in r.output, \
            (cmd, r.output)
    (d / "annotations.jsonl").unlink()
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and f"{d / 'annotations.jsonl'}: file not found: no object has a click yet" in r.output


def test_a_bad_recipe_in_an_outside_solution_is_named_by_its_path(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    sol = json.loads((d / "solution" / "solution.json").read_text())
    sol["summary"]["recipe_settings"]["optimizer"]["max_iterations"] = "many"
    out = tmp_path / "outside"
    out.mkdir()
    (out / "solution.json").write_text(json.dumps(sol))
    r = CliRunner().invoke(main, ["covariance", str(d), "--solution", str(out)])
    assert r.exit_code == 2 and f"{out / 'solution.json'}: summary.recipe_settings" in r.output, r.output


def test_another_scenes_solution_is_named_as_such_not_solved_again_into(scene_dir, tmp_path):
    """--solution pointing at another scene's solution: 'does not fit', not advice to solve into that directory
    (which would move the other scene's solution to previous/)."""
    d = fresh(scene_dir, tmp_path)
    other = tmp_path / "other"
    assert CliRunner().invoke(main, ["simulate", str(other), "--preset", "small", "--seed", "5", "--frames", "40",
                                     "--continuous-object"]).exit_code == 0
    assert CliRunner().invoke(main, ["solve", str(other)]).exit_code == 0
    for cmd in (["suggest-frames", str(d), "--object", "hammer"], ["covariance", str(d)], ["evaluate", str(d)]):
        r = CliRunner().invoke(main, cmd + ["--solution", str(other / "solution")])
        assert r.exit_code == 2 and "does not fit scene" in r.output and "--out" not in r.output, (cmd, r.output)


def test_suggest_frames_for_an_object_with_too_few_clicks_to_place(scene_dir, tmp_path):
    """An object that has 2 clicks, too few to place it: no solution can be written, so suggest-frames solves in
    memory (before: the written solution was 'no pose for hammer' -> 'does not fit, solve again', which fails)."""
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    lines = (d / "annotations.jsonl").read_text().splitlines()
    ham = [x for x in lines if '"hammer"' in x]
    (d / "annotations.jsonl").write_text("\n".join([x for x in lines if '"hammer"' not in x] + ham[:2]) + "\n")
    r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "hammer", "-n", "2"])
    assert r.exit_code == 0 and "these suggestions are from a solve in memory" in r.output, r.output


def test_a_missing_solution_is_asked_for_without_solving_when_a_solve_could_write_one(scene_dir, tmp_path,
                                                                                        monkeypatch):
    """Every object can be placed: 'run solve first' at once, not after a solve in memory thrown away."""
    import importlib
    solve_module = importlib.import_module("stereobj_ba.solve")
    d = fresh(scene_dir, tmp_path)
    calls = []
    monkeypatch.setattr(solve_module, "solve", lambda *a, **k: calls.append(1))
    r = CliRunner().invoke(main, ["suggest-frames", str(d), "--object", "hammer"])
    assert r.exit_code == 2 and "file not found (run 'stereobj-ba solve" in r.output and not calls, r.output


def test_simulate_keeps_an_existing_ground_truth_without_overwrite(tmp_path):
    d = tmp_path / "gt"
    d.mkdir()
    (d / "ground_truth.json").write_text('{"mine": 1}')
    for extra in ([], ["--overwrite"]):            # not a scene (no scene.json): not replaced even so
        r = CliRunner().invoke(main, ["simulate", str(d), "--frames", "3"] + extra)
        assert r.exit_code == 2 and "ground_truth.json" in r.output and "no scene.json" in r.output, r.output
        assert (d / "ground_truth.json").read_text() == '{"mine": 1}'


def test_solving_the_same_inputs_again_keeps_their_covariance(scene_dir, tmp_path):
    """covariance.json goes when the solution it describes does, not when the same solution is written
    again (it can take minutes: --monte-carlo, --frames all)."""
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    assert CliRunner().invoke(main, ["covariance", str(d)]).exit_code == 0
    cov = (d / "solution" / "covariance.json").read_bytes()
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0 and "covariance.json still holds" in r.output, r.output
    assert (d / "solution" / "covariance.json").read_bytes() == cov
    lines = (d / "annotations.jsonl").read_text().splitlines()
    (d / "annotations.jsonl").write_text("\n".join(lines[:-1]) + "\n")          # other inputs: another solution
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0 and "still holds" not in r.output, r.output
    assert not (d / "solution" / "covariance.json").exists()
    assert (d / "solution" / "previous" / "covariance.json").read_bytes() == cov


def test_a_bare_command_prints_its_help(scene_dir, tmp_path):
    r = CliRunner().invoke(main, [])
    assert r.exit_code == 0 and r.output.startswith("Usage: ") and "\n  solve " in r.output, r.output


def test_a_broken_model_file_is_refused_by_solve_not_by_every_later_command(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    spec = json.loads((d / "scene.json").read_text())
    (d / spec["objects"]["hammer"]["model"]).write_text("garbage\n")
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and "hammer.ply: cannot read the mesh" in r.output, r.output
    assert not (d / "solution").exists()
    r = CliRunner().invoke(main, ["solve", str(fresh(scene_dir, tmp_path / "w")), "--warm"])
    assert r.exit_code == 0 and "--warm: no earlier solution" in r.output, r.output


def test_options_that_would_do_nothing_are_refused(scene_dir, tmp_path):
    for args, msg in ((["simulate", str(tmp_path / "n"), "--noiseless", "--noise-scale", "2"], "--noiseless"),
                      (["detect", str(scene_dir), "--fps", "5"], "--fps does nothing without --video")):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 2 and msg in r.output, r.output
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    r = CliRunner().invoke(main, ["evaluate", str(d), "--graph", "sequential"])
    assert r.exit_code == 2 and "not the recipe the solution was solved with" in r.output, r.output


def test_evaluate_names_the_ground_truth_file_and_key_an_object_is_missing_from(scene_dir, tmp_path):
    d = fresh(scene_dir, tmp_path)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    gt = json.loads((d / "ground_truth.json").read_text())
    del gt["objects"]["hammer"]
    (d / "ground_truth.json").write_text(json.dumps(gt))
    r = CliRunner().invoke(main, ["evaluate", str(d)])
    assert r.exit_code == 2 and "ground_truth.json: key 'objects': no pose for object 'hammer'" in r.output, r.output


def test_a_ctrl_c_inside_code_that_catches_baseexception_is_delivered_after_it():
    # trimesh's optional imports catch BaseException: a Ctrl-C during them was lost (procs.interrupts_held)
    import signal

    from stereobj_ba.procs import interrupts_held
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    reached = []
    with pytest.raises(KeyboardInterrupt):
        with interrupts_held():
            try:
                signal.raise_signal(signal.SIGINT)
                reached.append("after the signal")
            except BaseException:       # as trimesh does
                reached.append("swallowed")
    assert reached == ["after the signal"]
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_a_ctrl_c_during_the_commands_imports_stops_it(scene_dir, tmp_path):
    # the Ctrl-C arrives while a library that swallows it (as trimesh's optional imports do) is imported:
    # before, the command ran on and wrote its solution; now it stops as a later Ctrl-C does (exit 130)
    import subprocess
    import sys
    d = fresh(scene_dir, tmp_path)
    script = (
        "import builtins, os, signal, sys\n"
        "real = builtins.__import__\n"
        "def imp(name, *a, **k):\n"
        "    if name == 'trimesh' and 'trimesh' not in sys.modules:\n"
        "        try:\n"
        "            os.kill(os.getpid(), signal.SIGINT)\n"
        "            sum(range(1000))\n"
        "        except BaseException:\n"
        "            pass\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = imp\n"
        "from stereobj_ba.__main__ import run\n"
        f"sys.argv = ['stereobj-ba', 'solve', {str(d)!r}]\n"
        "run()\n")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert p.returncode == 130 and p.stderr.strip() == "aborted", (p.returncode, p.stderr[-500:])
    assert not (d / "solution").exists()


def test_importing_the_package_loads_no_heavy_dependency_and_solve_stays_the_function():
    # `stereobj-ba --help` and a Ctrl-C in the first second need a light package import; the three
    # functions named as their modules stay functions once the modules are imported
    import subprocess
    import sys
    script = ("import sys, importlib, types\n"
              "import stereobj_ba as sb\n"
              "heavy = [m for m in ('gtsam', 'cv2', 'scipy', 'trimesh') if m in sys.modules]\n"
              "import stereobj_ba.cli\n"
              "heavy += [m for m in ('gtsam', 'cv2', 'scipy', 'trimesh') if m in sys.modules]\n"
              "for n in ('solve', 'covariance', 'evaluate'):\n"
              "    mod = importlib.import_module('stereobj_ba.' + n)\n"
              "    assert isinstance(mod, types.ModuleType) and getattr(sb, n) is getattr(mod, n), n\n"
              "assert all(hasattr(sb, n) for n in sb.__all__) and set(sb.__all__) <= set(dir(sb))\n"
              "print(heavy)\n")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "[]", (p.stdout, p.stderr[-500:])


def test_python_dash_m_runs_the_command_line():
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-m", "stereobj_ba", "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stdout.startswith("Usage: stereobj-ba "), p.stdout + p.stderr


def test_a_static_cameras_missing_detections_file_is_named(scene_dir, tmp_path):
    # it read as "0 board corners detected" (as an empty file does), without saying the file is not there
    d = fresh(scene_dir, tmp_path)
    (d / "detections" / "static_1.jsonl").rename(d / "detections" / "static1.jsonl")
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 2 and f"{d / 'detections' / 'static_1.jsonl'}: file not found" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and not (d / "solution").exists()


def test_a_solve_short_of_convergence_is_noted_where_it_is_read(scene_dir, tmp_path):
    """A solve that stops at optimizer.max_iterations exits 0 (its status says so), and covariance and
    evaluate say, on stderr, that the solution they read is short of convergence; a converged one gets no
    such note."""
    from stereobj_ba.recipe import _recipes_dir
    d = fresh(scene_dir, tmp_path)
    short = tmp_path / "short.toml"
    text = (_recipes_dir() / "default.toml").read_text()
    assert "max_iterations = " in text
    short.write_text(re.sub(r"max_iterations = \d+", "max_iterations = 1", text))
    r = CliRunner().invoke(main, ["solve", str(d), "--graph", str(short)])
    assert r.exit_code == 0 and ": max_iterations (" in r.output.splitlines()[0], r.output
    r = CliRunner().invoke(main, ["covariance", str(d)])
    assert r.exit_code == 0 and "short of convergence" in r.output, r.output
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    r = CliRunner().invoke(main, ["covariance", str(d)])
    assert r.exit_code == 0 and "short of convergence" not in r.output


def test_a_shipped_recipe_is_not_taken_for_a_file_of_the_current_directory(scene_dir, tmp_path, monkeypatch):
    """A recipe loaded by its name had the source "graphs/default.toml", which a directory holding its own
    graphs/default.toml (a source checkout, a user's modified copy) resolved to that file: the solve then
    printed and recorded the user's file as the recipe used."""
    from stereobj_ba.recipe import _recipes_dir
    d = fresh(scene_dir, tmp_path)
    work = tmp_path / "work"
    (work / "graphs").mkdir(parents=True)
    (work / "graphs" / "default.toml").write_text(
        (_recipes_dir() / "default.toml").read_text().replace("click_px = 1.0", "click_px = 3.0"))
    monkeypatch.chdir(work)
    r = CliRunner().invoke(main, ["solve", str(d)])
    assert r.exit_code == 0 and " with recipe 'default': " in r.output.splitlines()[0], r.output
    summary = json.loads((d / "solution" / "solution.json").read_text())["summary"]
    assert summary["recipe_source"] is None and summary["recipe_settings"]["noise"]["click_px"] == 1.0
    r = CliRunner().invoke(main, ["covariance", str(d), "--graph", "graphs/default.toml"])
    assert r.exit_code == 2 and "--graph 'default' (graphs/default.toml): not the recipe" in r.output, r.output
    r = CliRunner().invoke(main, ["solve", str(d), "--graph", "graphs/default.toml"])
    mine = str((work / "graphs" / "default.toml").resolve())
    assert r.exit_code == 0 and f" with recipe 'default' ({mine}): " in r.output.splitlines()[0], r.output
    assert json.loads((d / "solution" / "solution.json").read_text())["summary"]["recipe_source"] == mine
