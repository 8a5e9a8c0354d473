"""Full-size and many-scene checks (marked slow: `python -m pytest -m slow`; .ci/run runs them)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import nees_over_scenes

import stereobj_ba as sb
from stereobj_ba.simulate import simulate, write_scene

pytestmark = pytest.mark.slow


def test_paperlike_joint_beats_sequential_and_reports_honestly(tmp_path):
    sim = simulate("paperlike", 7)
    write_scene(sim, tmp_path)
    scene = sb.load_scene(tmp_path)
    joint = sb.solve(scene)
    seq = sb.solve(scene, "sequential")
    ev_j = sb.evaluate(scene, joint.estimate, sim.truth)
    ev_s = sb.evaluate(scene, seq.estimate, sim.truth)
    assert joint.status == "converged" and len(joint.estimate.rig_frames) > 2000
    assert ev_j["mean_keypoint_rmse_mm"] < ev_s["mean_keypoint_rmse_mm"]
    rep = sb.covariance(scene, joint.estimate)
    pred = np.mean([o.keypoint_rmse_m for o in rep.objects.values()])
    actual = ev_j["mean_keypoint_rmse_mm"] / 1e3
    assert 0.5 < pred / actual < 2.0


def test_nees_over_twenty_scenes(tmp_path_factory):
    nees = nees_over_scenes(tmp_path_factory, 20, first_seed=900, rng_seed=11)
    assert 4.5 < nees.mean() < 7.5, nees.mean()
    assert 0.88 < np.mean(nees < 12.59) <= 1.0


def test_the_wheel_carries_the_recipes(tmp_path):
    """A plain `pip install .` must find graphs/*.toml: they ship as package data stereobj_ba/graphs/."""
    import subprocess
    import sys
    import zipfile
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(root)],
                   check=True, capture_output=True)
    wheel = next(tmp_path.glob("stereobj_ba-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for n in ("stereobj_ba/graphs/default.toml", "stereobj_ba/graphs/sequential.toml", "stereobj_ba/graphs/README.md"):
        assert n in names, n
