"""The library as a caller (an annotation tool, a batch worker) uses it: arguments checked with one-line
StereoObjBAErrors, a SolveResult taken where a SceneEstimate is meant, calls from two threads at once."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest

import stereobj_ba as sb
from stereobj_ba.errors import StereoObjBAError
from stereobj_ba.montecarlo import monte_carlo


@pytest.fixture(scope="module")
def solved(small):
    scene, truth = small
    return scene, truth, sb.solve(scene)


def test_a_solve_result_is_taken_where_its_estimate_is_meant(solved):
    """covariance, evaluate and suggest_frames had raised a bare AttributeError for a SolveResult."""
    scene, truth, res = solved
    assert sb.covariance(scene, res).objects.keys() == sb.covariance(scene, res.estimate).objects.keys()
    assert sb.evaluate(scene, res, truth) == sb.evaluate(scene, res.estimate, truth)
    name = next(iter(scene.spec.objects))
    a = sb.suggest_frames(scene, res, name, 2, "fps")
    assert [s.frame for s in a] == [s.frame for s in sb.suggest_frames(scene, res.estimate, name, 2, "fps")]


@pytest.mark.parametrize("call, words", [
    (lambda sc, r, t: sb.covariance(sc, r, frames="40"), "frames must be"),
    (lambda sc, r, t: sb.covariance(sc, r, frames=5), "frames must be"),
    (lambda sc, r, t: sb.covariance(sc, r, frames=[1.5]), "frames must be"),
    (lambda sc, r, t: sb.covariance(sc, r, frames=np.array(5)), "frames must be"),
    (lambda sc, r, t: sb.solve(replace(sc, static={})), "has no detections in the Scene"),
    (lambda sc, r, t: sb.covariance(sc, "solution.json"), "expected the solution as a SceneEstimate"),
    (lambda sc, r, t: sb.covariance(str(sc.root), r), "load_scene(path)"),
    (lambda sc, r, t: sb.evaluate(sc, r, None), "expected the ground truth"),
    (lambda sc, r, t: sb.solve(str(sc.root)), "expected a Scene"),
    (lambda sc, r, t: sb.solve(sc, start="x"), "start: expected"),
    (lambda sc, r, t: sb.suggest_frames(sc, r, next(iter(sc.spec.objects)), -1, "fps"), "non-negative integer"),
    (lambda sc, r, t: sb.suggest_frames(sc, r, next(iter(sc.spec.objects)), "5", "fps"), "non-negative integer"),
    (lambda sc, r, t: monte_carlo(sc, r, sb.covariance(sc, r), 0, workers=1), "n must be a positive integer"),
    (lambda sc, r, t: sb.write_solution(r.estimate, sc.root / "x"), "expected the SolveResult"),
])
def test_bad_library_arguments_are_one_line_errors(solved, call, words):
    scene, truth, res = solved
    with pytest.raises(StereoObjBAError) as ei:
        call(scene, res, truth)
    assert words in str(ei.value) and "\n" not in str(ei.value)


@pytest.mark.parametrize("field, index, value, words", [
    ("keypoint", 0, 99, "key 'keypoint': 99 is not a keypoint"),
    ("keypoint", 0, -1, "key 'keypoint': -1 is not a keypoint"),
    ("view", 0, 5, "key 'view': 5 is neither"),
    ("uv", 0, [np.nan, 1.0], "key 'uv': not finite"),
    ("sigma_px", 0, 0.0, "key 'sigma_px': must be a positive number"),
    ("sigma_px", 0, -1.0, "key 'sigma_px': must be a positive number"),
    ("object", 0, "nope", "key 'object': 'nope' is not an object"),
])
def test_clicks_made_in_memory_are_checked_as_a_files_are(solved, field, index, value, words):
    """They had given IndexErrors deep inside, a numpy LinAlgError, or (sigma -1) nothing at all."""
    scene = solved[0]
    a = scene.annotations
    col = getattr(a, field).copy() if field != "object" else a.object.astype(object)
    col[index] = value
    bad = replace(scene, annotations=replace(a, **{field: col.astype(str) if field == "object" else col}))
    for call in (sb.solve, sb.Session, lambda s: sb.covariance(s, solved[2])):
        with pytest.raises(StereoObjBAError, match="annotations.jsonl:") as ei:
            call(bad)
        assert words in str(ei.value)


def test_a_non_finite_detected_corner_made_in_memory_is_an_error(solved):
    scene = solved[0]
    c = scene.rig.corners.copy()
    c[3, 1, 0] = np.inf
    with pytest.raises(StereoObjBAError, match=r"detections/rig.jsonl:\d+: key '(left|right)\.\d+': a corner is not"):
        sb.solve(replace(scene, rig=replace(scene.rig, corners=c)))


def test_monte_carlo_in_the_calling_process_from_two_threads(solved):
    """With workers=1 the runs had shared the module's state: a second thread's call replaced the first's
    scene mid-run (a GTSAM key error), and the state outlived the call."""
    from stereobj_ba import montecarlo
    scene, _, res = solved
    rep = sb.covariance(scene, res)
    one = monte_carlo(scene, res.estimate, rep, 2, workers=1, seed=3)
    with ThreadPoolExecutor(2) as ex:
        got = list(ex.map(lambda s: monte_carlo(scene, res.estimate, rep, 2, workers=1, seed=s), (3, 4)))
    assert got[0] == one and got[1] != one
    assert not montecarlo._STATE
