"""Which frames to annotate next: FPS and the information method."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

import stereobj_ba as sb
from stereobj_ba.cli import main
from stereobj_ba.scene import Annotations
from stereobj_ba.simulate import annotate, simulate, write_scene
from stereobj_ba.suggest import suggest_frames, visible_keypoints


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("sug")
    sim = simulate("small", 51, n_frames=120)
    write_scene(sim, d)
    scene = sb.load_scene(d)
    sol = sb.solve(scene).estimate
    return sim, scene, sol, sb.covariance(scene, sol)


def test_fps_suggestions_are_new_visible_and_spread(case):
    sim, scene, sol, rep = case
    name = "hammer"
    out = suggest_frames(scene, sol, name, 4, "fps", report=rep)
    done = set(scene.annotations.frame[scene.annotations.object == name])
    frames = [s.frame for s in out]
    assert len(set(frames)) == 4 and not (set(frames) & done)
    _, vis, _ = visible_keypoints(scene, sol, name, 0, frames)
    assert np.all(vis.sum(1) >= 0.6 * len(scene.spec.objects[name].keypoints))
    r = [s.predicted_keypoint_rmse_m for s in out]
    assert all(a >= b for a, b in zip(r, r[1:])) and r[0] < rep.objects[name].keypoint_rmse_m


def test_information_prediction_matches_a_resolve(case):
    """Click the suggested frame with a simulated annotator, re-solve: the new covariance is as predicted."""
    sim, scene, sol, rep = case
    name = "bracket"
    best = suggest_frames(scene, sol, name, 1, "information", report=rep)[0]
    fps = suggest_frames(scene, sol, name, 1, "fps", report=rep)[0]
    assert best.predicted_keypoint_rmse_m <= fps.predicted_keypoint_rmse_m + 1e-12
    new = annotate(sim, name, [best.frame], np.random.default_rng(0))
    a = scene.annotations
    ann = Annotations(*(np.concatenate([getattr(a, f), getattr(new, f)]) for f in a.__dataclass_fields__))
    ann = replace(ann, line=np.arange(1, len(ann) + 1))
    sc = replace(scene, annotations=ann)
    after = sb.covariance(sc, sb.solve(sc).estimate).objects[name].keypoint_rmse_m
    assert after == pytest.approx(best.predicted_keypoint_rmse_m, rel=0.1)


def test_cli_suggest_frames(case):
    _, scene, _, _ = case
    assert CliRunner().invoke(main, ["solve", str(scene.root)]).exit_code == 0
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "hammer", "-n", "3"])
    assert r.exit_code == 0, r.output
    assert "method information" in r.output and len(r.output.strip().splitlines()) == 5
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "nope"])
    assert r.exit_code == 2 and "unknown object 'nope'" in r.output
