"""The CLI through click's CliRunner: the main job, errors as one line with exit 2, nothing lost."""
from __future__ import annotations

import json
import shutil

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


@pytest.mark.parametrize("args,needle", [
    (["solve", "/nonexistent/scene"], "not a scene directory"),
    (["solve", "{scene}", "--graph", "nosuch"], "no recipe named 'nosuch'"),
    (["evaluate", "{scene}", "--solution", "/nonexistent"], "solution.json"),
])
def test_user_errors_exit_2(scene_dir, args, needle):
    args = [a.replace("{scene}", str(scene_dir)) for a in args]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and needle in r.output and "Traceback" not in r.output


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
