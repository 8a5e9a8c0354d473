"""Writing a solve's outputs without ever losing an earlier solution.

``write_solution`` makes the text of solution.json, poses.jsonl and flags.json
first, then writes them to a staging directory and renames them into place,
solution.json last. If the output
directory already holds a solution made from *different* inputs (its summary's
input_hash differs), that solution is first moved to ``previous/`` inside
it, replacing an older ``previous/``.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..errors import SolveError, StereoObjBAError
from ..procs import interrupts_held
from .atomic import (dir_lock, dumps, json_safe, remove_path, renamed_error, sweep_stale, temp_prefix,
                     write_text_atomic)
from .scene_io import SCENE_EXTENT_M, SOLUTION_FORMAT, estimate_to_json, flags_to_json, poses_rows

OUTPUT_FILES = ("solution.json", "poses.jsonl", "flags.json", "covariance.json")


def _stored_hash(out: Path) -> str | None:
    try:
        return json.loads((out / "solution.json").read_text())["summary"]["input_hash"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def check_previous(out: Path) -> Path:
    """out/previous, where an earlier solution is kept; refused unless it is a directory or absent."""
    prev = Path(out) / "previous"
    if prev.is_symlink() or (prev.exists() and not prev.is_dir()):
        raise StereoObjBAError(f"{prev}: not a directory; the earlier solution is kept there before a new one is "
                               f"written: move it away")
    return prev


def keep_previous(out: Path, new_hash: str, undo: list | None = None) -> bool:
    """Copy an existing solution made from other inputs to out/previous/. Returns True if it did.

    undo: if given, the older previous/ is not deleted but set aside, and (restore, finish) callables are
    appended: restore puts the older previous/ back (a write that failed after this), finish deletes it."""
    if not (out / "solution.json").exists() or _stored_hash(out) == new_hash:
        return False
    prev = check_previous(out)
    staging = out / ".previous.tmp"
    older = out / ".previous.old.tmp"
    for p in (staging, older):            # a leftover staging path may be a file, a link or a tree
        remove_path(p)
    staging.mkdir()
    try:
        for name in OUTPUT_FILES:         # every file is replaced by a rename, never rewritten: links do
            if (out / name).exists():
                _link_or_copy(out / name, staging / name)
        if prev.exists():
            os.replace(prev, older)           # set aside, not deleted, until the new files are in place
        os.replace(staging, prev)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if older.exists() and not prev.exists():
            os.replace(older, prev)
        raise

    had_older = older.exists()

    def restore():                            # previous/ as it was: the older one, or none
        shutil.rmtree(prev, ignore_errors=True)
        if had_older:
            os.replace(older, prev)

    def finish():
        shutil.rmtree(older, ignore_errors=True)
    if undo is not None:
        undo.append((restore, finish))
    else:
        finish()
    return True


def _check_extent(est) -> None:
    """A solution the readers would refuse (a position over SCENE_EXTENT_M, or not finite: a solve gone
    astray) is a SolveError naming the variable, and nothing is written (the earlier solution stays)."""
    parts = [(f"static camera {n!r}", T[:3, 3]) for n, T in est.world_T_static.items()]
    parts += [(f"marker {t}", c) for t, c in est.marker_corners_world.items()]
    parts += [(f"object {n!r}", T[:3, 3]) for n, T in est.world_T_object.items()]
    t = np.asarray(est.world_T_left, float).reshape(-1, 4, 4)[:, :3, 3]
    bad = np.flatnonzero(~np.all(np.abs(t) <= SCENE_EXTENT_M, 1))          # (NaN fails it too)
    if len(bad):
        parts.append((f"rig frame {int(est.rig_frames[bad[0]])}", t[bad[0]]))
    for what, x in parts:
        x = np.asarray(x, float)
        if not np.all(np.abs(x) <= SCENE_EXTENT_M):
            raise SolveError(f"the solve went astray: {what} is at {np.round(x, 3).tolist()} m (more than "
                             f"{SCENE_EXTENT_M:g} m from the board, or not finite); no solution written")


def write_solution(result, out: str | Path) -> dict:
    """Write a SolveResult's files into ``out``; returns {"dir", "previous_kept", "previous_replaced" (the
    solution kept in previous/ before went), "covariance_kept"}
    (covariance.json is removed unless the solution is the one it describes, solved again).

    Every file's text is made before anything on disk changes (a result that cannot be written
    leaves the earlier solution whole); the files are written to a staging directory inside
    ``out`` and then renamed into place, solution.json last.
    """
    from ..scene import SceneEstimate
    if not (isinstance(getattr(result, "estimate", None), SceneEstimate) and hasattr(result, "labels")):
        raise StereoObjBAError(f"write_solution: expected the SolveResult of solve(), got {type(result).__name__}")
    out = Path(out)
    waiting = result.summary.get("objects_not_solved") or {}
    if waiting:      # poses.jsonl must list every object of the scene in every line (docs/scene-format.md)
        n, why = next(iter(waiting.items()))
        raise StereoObjBAError(f"object {n!r}: {why}" + (f" (and {len(waiting) - 1} more object(s) not solved)"
                                                         if len(waiting) > 1 else "")
                               + "; a solution lists every object of scene.json: click it, or leave it out of "
                                 "scene.json for now")
    _check_extent(result.estimate)
    sol = estimate_to_json(result.estimate, SOLUTION_FORMAT)
    if "summary" in sol:
        sol["summary"] = json_safe(sol["summary"])
    texts = {
        "poses.jsonl": "".join(dumps(r) + "\n" for r in poses_rows(result.labels)),
        "flags.json": json.dumps(json_safe(flags_to_json(result.flags)), allow_nan=False, indent=1) + "\n",
        "solution.json": json.dumps(sol, allow_nan=False) + "\n",
    }
    created = not out.exists()
    with dir_lock(out, doing="writing a solution there"):   # another solve's or covariance's renames wait
        try:
            sweep_stale(out, "solution")       # a staging directory a killed solve left
            staging = Path(tempfile.mkdtemp(prefix=temp_prefix("solution"), suffix=".tmp", dir=out))
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(out)) from None
        placed, undo, backed, removed, committed = [], [], [], [], False
        backup = staging / "old"
        # from the first change on disk to the last rename Ctrl-C and SIGTERM wait, the putting back of the
        # earlier set after a failure included: the old set or the new one, never a mix
        with interrupts_held():
            try:
                for name, text in texts.items():
                    write_text_atomic(staging / name, text)
                backup.mkdir()
                for name in OUTPUT_FILES:         # the old files aside (hard links), each listed once whole
                    if (out / name).is_file():
                        _link_or_copy(out / name, backup / name)
                        backed.append(name)
                had_previous = (out / "previous" / "solution.json").is_file()
                moved = keep_previous(out, result.summary["input_hash"], undo)
                stale_cov = out / "covariance.json"
                cov_kept = stale_cov.exists() and not moved and _same_solution(out, texts)
                if stale_cov.exists() and not cov_kept:   # a covariance of another solution would lie
                    stale_cov.unlink()
                    removed.append("covariance.json")
                for name in texts:       # solution.json last: a reader that sees it sees its poses and flags
                    os.replace(staging / name, out / name)
                    placed.append(name)
                committed = True
                for _, finish in undo:
                    finish()
            except BaseException as e:
                failed = [] if committed else _put_back(out, backup, backed, placed + removed, undo)
                if not failed:                   # (else the old files stay where the message says)
                    shutil.rmtree(staging, ignore_errors=True)
                if created and not committed:
                    try:
                        out.rmdir()      # a failed first solve leaves nothing behind (another's solution stays)
                    except OSError:
                        pass
                if failed:
                    raise StereoObjBAError(f"{out}: writing the solution failed ({e}), and so did putting the earlier "
                                           f"one back ({'; '.join(failed)}): its files are in {backup}") from None
                if isinstance(e, OSError) and not isinstance(e, BrokenPipeError):
                    raise renamed_error(e, staging, out) from None
                raise
        shutil.rmtree(staging, ignore_errors=True)
    return {"dir": str(out), "previous_kept": moved, "previous_replaced": moved and had_previous,
            "covariance_kept": cov_kept}


def _put_back(out: Path, backup: Path, backed: list, changed: list, undo: list) -> list[str]:
    """After a failed write: each file it replaced or removed back from ``backup`` (only those backed up
    whole), a new one it placed where there was none removed, previous/ as it was. Returns what failed."""
    failed = []
    for name in changed:
        try:
            if name in backed:
                os.replace(backup / name, out / name)
            else:
                (out / name).unlink()
        except OSError as e:
            failed.append(f"{name}: {e.strerror or e}")
    for restore, _ in undo:
        try:
            restore()
        except OSError as e:
            failed.append(f"previous/: {e.strerror or e}")
    return failed


def _link_or_copy(src: Path, dst: Path) -> None:
    """dst the same file as src (a hard link; a copy where the file system has none)."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _same_solution(out: Path, texts: dict) -> bool:
    """Whether the solution in ``out`` is the one about to be written (the same inputs solved again: every
    pose, flag and summary entry equal but the timings), so its covariance.json still describes it."""
    try:
        if any((out / n).read_text() != texts[n] for n in ("poses.jsonl", "flags.json")):
            return False
        old, new = json.loads((out / "solution.json").read_text()), json.loads(texts["solution.json"])
    except (OSError, ValueError):
        return False
    for d in (old, new):
        if isinstance(d.get("summary"), dict):
            d["summary"].pop("timings_s", None)
    return old == new
