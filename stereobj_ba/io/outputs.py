"""Writing a solve's outputs without ever losing an earlier solution.

``write_solution`` writes solution.json, poses.jsonl and flags.json, each
atomically (temporary file, then rename), solution.json last. If the output
directory already holds a solution made from *different* inputs (its summary's
input_hash differs), that solution is first moved to ``previous/`` inside
it, replacing an older ``previous/``.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from .scene_io import save_flags, save_poses, save_solution

OUTPUT_FILES = ("solution.json", "poses.jsonl", "flags.json", "covariance.json")


def _stored_hash(out: Path) -> str | None:
    try:
        return json.loads((out / "solution.json").read_text())["summary"]["input_hash"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def keep_previous(out: Path, new_hash: str) -> bool:
    """Move an existing solution made from other inputs to out/previous/. Returns True if moved."""
    if not (out / "solution.json").exists() or _stored_hash(out) == new_hash:
        return False
    prev = out / "previous"
    staging = out / ".previous.tmp"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    for name in OUTPUT_FILES:
        if (out / name).exists():
            shutil.copy2(out / name, staging / name)
    if prev.exists():
        shutil.rmtree(prev)
    os.replace(staging, prev)
    return True


def write_solution(result, out: str | Path) -> dict:
    """Write a SolveResult's files into ``out``; returns {"dir", "previous_kept"}."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    moved = keep_previous(out, result.summary["input_hash"])
    save_poses(result.labels, out / "poses.jsonl")
    save_flags(result.flags, out / "flags.json")
    stale_cov = out / "covariance.json"
    if stale_cov.exists():   # a covariance of another solution would lie
        stale_cov.unlink()
    save_solution(result.estimate, out / "solution.json")
    return {"dir": str(out), "previous_kept": moved}
