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
from stereobj_ba import keys
from stereobj_ba.covariance import joint_marginal
from stereobj_ba.suggest import InformationModel, candidate_frames, suggest_frames, visible_keypoints


def _solved_case(d, sim):
    """(sim, scene, solution, covariance report) of a simulated scene written to d."""
    write_scene(sim, d)
    scene = sb.load_scene(d)
    sol = sb.solve(scene).estimate
    return sim, scene, sol, sb.covariance(scene, sol)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    return _solved_case(tmp_path_factory.mktemp("sug"), simulate("small", 51, n_frames=120))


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


def test_fps_takes_each_position_once_even_where_positions_coincide():
    from stereobj_ba.suggest import _fps
    P = np.array([[0.0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0], [0.4, 0, 0]])
    assert _fps(P, P[[2]], 10) == [0, 4, 1, 2, 3]     # those at a seed's or a chosen one's place come last
    assert _fps(P, P[[2]], 2) == [0, 4]
    assert sorted(_fps(P, np.empty((0, 3)), 10)) == list(range(5))
    assert _fps(P[:0], np.empty((0, 3)), 3) == [] and _fps(P, np.empty((0, 3)), 0) == []


def test_an_object_not_placed_yet_gets_unannotated_frames_each_once(case):
    """FPS over every solved frame for an object the solve could not place: never a frame annotated for
    it, each frame once, at most as many as there are such frames."""
    sim, scene, sol, rep = case
    a = scene.annotations
    keep = (a.object != "hammer") | (a.frame == a.frame[a.object == "hammer"][0])
    first = a.select(keep & (a.object == "hammer"))
    keep &= ~((a.object == "hammer") & np.isin(np.arange(len(a)), np.flatnonzero(keep & (a.object == "hammer"))[2:]))
    sc = replace(scene, annotations=replace(a.select(keep), line=np.arange(1, int(keep.sum()) + 1)))
    res = sb.solve(sc)
    assert "hammer" not in res.estimate.world_T_object
    done = set(first.frame.tolist())
    out = suggest_frames(sc, res.estimate, "hammer", 10_000, "fps")
    frames = [s.frame for s in out]
    assert len(frames) == len(set(frames)) == len(set(res.estimate.rig_frames.tolist()) - done)
    assert not set(frames) & done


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


def _with_clicks(scene, new):
    a = scene.annotations
    ann = Annotations(*(np.concatenate([getattr(a, f), getattr(new, f)]) for f in a.__dataclass_fields__))
    return replace(scene, annotations=replace(ann, line=np.arange(1, len(ann) + 1)))


def test_joint_model_matches_the_bayes_tree(case):
    """The candidates' rig poses as regressions on z = (objects, marker corners) reproduce GTSAM's joint
    marginals of (object pose, rig pose), both for frames posed by tag corners alone (closed form) and for
    frames that also hold other objects' clicks (regression on the Bayes tree)."""
    sim, scene, sol, rep = case
    name = "bracket"
    cand = candidate_frames(scene, sol, name)
    m = InformationModel(scene, sol, name, cand, rep)
    clicked = np.isin(cand, scene.annotations.frame)
    assert clicked.any() and (~clicked).any()
    oi = list(scene.spec.objects).index(name)
    for i in list(np.flatnonzero(clicked)[:3]) + list(np.flatnonzero(~clicked)[:3]):
        J = joint_marginal(rep, [keys.O(oi), keys.X(int(cand[i]))])
        SXX = m.A[i] @ m.Sigma0 @ m.A[i].T + m.P[i]
        SOX = m.Sigma0[:6] @ m.A[i].T
        assert np.allclose(SXX, J[6:, 6:], rtol=0, atol=1e-4 * np.abs(J[6:, 6:]).max())
        assert np.allclose(SOX, J[:6, 6:], rtol=0, atol=1e-4 * np.abs(J[:6, 6:]).max())
        assert np.allclose(m.Sigma0[:6, :6], J[:6, :6], rtol=0, atol=1e-6 * np.abs(J[:6, :6]).max())


def test_joint_model_weights_the_rig_corners_as_the_kernel_does(tmp_path):
    """Under the rig corners' robust kernel, a frame posed by tag corners alone still gets its closed form
    (each corner with its kernel weight at the solution, as GTSAM linearises it), and that reproduces the
    Bayes tree also where bad corners sit far down the kernel (2 % of detections with a corner 5-40 px
    off): within 1e-8 of its largest entry, where the closed form without the weights is off by 1e-2."""
    from stereobj_ba.simulate import SimNoise
    sim, scene, sol, rep = _solved_case(tmp_path, simulate("small", 5, SimNoise(outlier_corner_fraction=0.02),
                                                           n_frames=60))
    assert rep.recipe.robust["rig_corners"].name == "cauchy"
    name = "bracket"
    cand = candidate_frames(scene, sol, name)
    bad = {int(x[0]) for x in sim.truth.extra["noise"]["outlier_corner_detections"]}
    tagged_only = np.flatnonzero(~np.isin(cand, scene.annotations.frame) & np.isin(cand, list(bad)))
    assert len(tagged_only) >= 2
    from unittest import mock

    import stereobj_ba.suggest as sug
    m = InformationModel(scene, sol, name, cand, rep)
    with mock.patch.object(sug, "row_sqrt_weights", lambda k, S, r: np.ones(len(r))):
        m1 = InformationModel(scene, sol, name, cand, rep)           # the closed form without the weights
    oi = list(scene.spec.objects).index(name)
    for i in tagged_only[:4]:
        J = joint_marginal(rep, [keys.O(oi), keys.X(int(cand[i]))])
        for mm, tol, same in ((m, 1e-8, True), (m1, 1e-2, False)):
            SXX = mm.A[i] @ mm.Sigma0 @ mm.A[i].T + mm.P[i]
            assert np.allclose(SXX, J[6:, 6:], rtol=0, atol=tol * np.abs(J[6:, 6:]).max()) == same
        assert np.allclose(m.Sigma0[:6] @ m.A[i].T, J[:6, 6:], rtol=0, atol=1e-8 * np.abs(J[:6, 6:]).max())


def test_prediction_after_many_frames_matches_a_resolve(case):
    """Ten suggestions clicked at once (right views too): the last one's predicted RMSE is the re-solve's.
    The shared marker errors make later frames worth less than independent ones would be."""
    sim, scene, sol, rep = case
    name = "bracket"
    out = suggest_frames(scene, sol, name, 10, "information", report=rep, right_p=1.0)
    assert len({s.frame for s in out}) == 10
    sc = _with_clicks(scene, annotate(sim, name, [s.frame for s in out], np.random.default_rng(1), right_p=1.0))
    after = sb.covariance(sc, sb.solve(sc).estimate).objects[name].keypoint_rmse_m
    assert after == pytest.approx(out[-1].predicted_keypoint_rmse_m, rel=0.05)


def test_cli_suggest_frames(case):
    _, scene, _, _ = case
    assert CliRunner().invoke(main, ["solve", str(scene.root)]).exit_code == 0
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "hammer", "-n", "3"])
    assert r.exit_code == 0, r.output
    assert "method information" in r.output and len(r.output.strip().splitlines()) == 5
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "nope"])
    assert r.exit_code == 2 and "unknown object 'nope'" in r.output


def test_the_right_view_share_is_the_annotators_so_far(case):
    """An annotator who clicks left views only: by default the prediction expects that (the share of
    frames clicked in both views so far, shrunk toward 0.6 over the first few), and three suggested
    frames clicked so predict the re-solve within 3 %; a fixed 0.6 would promise too much."""
    from stereobj_ba.suggest import RIGHT_VIEW_P, right_view_share
    sim, scene, _, _ = case
    a = scene.annotations
    left = a.select(a.view == 0)
    left = replace(left, line=np.arange(1, len(left) + 1))
    sc = replace(scene, annotations=left)
    n_pairs = len({(o, f) for o, f in zip(left.object, left.frame)})
    assert right_view_share(left) == pytest.approx(RIGHT_VIEW_P * 4 / (n_pairs + 4))
    assert 0.5 < right_view_share(a) < 0.7 and right_view_share(Annotations.empty()) == RIGHT_VIEW_P
    sol = sb.solve(sc).estimate
    rep = sb.covariance(sc, sol)
    name = "bracket"
    out = suggest_frames(sc, sol, name, 3, "information", report=rep)
    fixed = suggest_frames(sc, sol, name, 3, "information", report=rep, right_p=RIGHT_VIEW_P)
    clicked = _with_clicks(sc, annotate(sim, name, [s.frame for s in out], np.random.default_rng(0), right_p=0.0))
    after = sb.covariance(clicked, sb.solve(clicked).estimate).objects[name].keypoint_rmse_m
    assert out[-1].predicted_keypoint_rmse_m == pytest.approx(after, rel=0.03)
    assert fixed[-1].predicted_keypoint_rmse_m < 0.96 * after
    assert CliRunner().invoke(main, ["solve", str(scene.root)]).exit_code == 0
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", name, "-n", "1",
                                  "--right-view-p", "0.25"])
    assert r.exit_code == 0 and "right view too in 25% of them" in r.output, r.output


def test_information_never_offers_two_views_of_the_object_from_nearly_the_same_direction(case):
    """Independent click errors make a near-identical view look as good as a new one; the model would
    offer runs of neighbouring frames. No suggestion is within 5 degrees of another or of an annotated
    frame (0 allows it, and then some are)."""
    from stereobj_ba.suggest import view_directions
    _, scene, sol, rep = case
    name = "bracket"
    done = np.unique(scene.annotations.frame[scene.annotations.object == name])

    def closest_deg(frames):
        d = view_directions(sol, name, np.r_[done, frames])
        c = np.clip(d @ d.T, -1, 1)
        np.fill_diagonal(c, -1)
        return np.degrees(np.arccos(c[len(done):].max(1)))

    out = [s.frame for s in suggest_frames(scene, sol, name, 12, "information", report=rep)]
    free = [s.frame for s in suggest_frames(scene, sol, name, 12, "information", report=rep, min_angle_deg=0)]
    assert len(out) == 12 and closest_deg(out).min() >= 5.0
    assert closest_deg(free).min() < 5.0


def test_cli_says_when_the_angle_rule_leaves_fewer_frames(case):
    _, scene, _, _ = case
    assert CliRunner().invoke(main, ["solve", str(scene.root)]).exit_code == 0
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "hammer", "-n", "500"])
    assert r.exit_code == 0 and "at least 5 degrees from the annotated frames and each other" in r.output, r.output
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "hammer", "--method", "fps",
                                  "--min-angle", "9"])
    assert r.exit_code == 2 and "--min-angle does nothing without --method information" in r.output, r.output


def _predicted_and_resolved(sim, scene, sol, rep, name, k, draws):
    """Suggest k frames (right views clicked: right_p 1), click them with fresh draws, re-solve: the last
    suggestion's predicted RMSE and the re-solved ones."""
    out = suggest_frames(scene, sol, name, k, "information", report=rep, right_p=1.0)
    after = []
    for d in range(draws):
        sc = _with_clicks(scene, annotate(sim, name, [s.frame for s in out], np.random.default_rng(d), right_p=1.0))
        after.append(sb.covariance(sc, sb.solve(sc).estimate).objects[name].keypoint_rmse_m)
    return out[-1].predicted_keypoint_rmse_m, np.array(after)


def test_the_prediction_counts_the_click_kernels_weight(case):
    # the graph linearises each click with its Huber weight (0.90 on average for good clicks): with weight 1
    # the model predicted 1.5-1.9 % too low; without a kernel there is nothing to count
    from stereobj_ba.recipe import Kernel
    from stereobj_ba.suggest import expected_weight
    assert expected_weight(Kernel("huber", 1.345)) == pytest.approx(0.8964, abs=2e-4)
    assert expected_weight(Kernel("none")) == 1.0
    sim, scene, sol, rep = case
    pred, after = _predicted_and_resolved(sim, scene, sol, rep, "bracket", 4, 3)
    assert abs(after.mean() / pred - 1) < 0.01, after / pred


@pytest.fixture(scope="module")
def cup_case(tmp_path_factory):
    return _solved_case(tmp_path_factory.mktemp("sug_cup"), simulate("small", 2, continuous_object=True))


def test_a_body_of_revolutions_prediction_pays_for_each_frames_phase(cup_case):
    # each clicked frame of a body of revolution has its own phase about the axis in the graph: the model
    # that credited its clicks to the object's pose alone predicted 4-7 % too low
    sim, scene, sol, rep = cup_case
    pred, after = _predicted_and_resolved(sim, scene, sol, rep, "cup", 3, 2)
    assert abs(after.mean() / pred - 1) < 0.025, after / pred


def test_the_models_start_is_the_reports_rmse_for_keypoints_unbalanced_about_the_axis(cup_case):
    # the model took the error modulo the phase by an orthogonal projection, the report by the best move
    # in keypoint distance: 0.394 against 0.358 mm for keypoints off balance about the axis
    sim, scene, sol, rep = cup_case
    obj = scene.spec.objects["cup"]
    a = scene.annotations
    keep = np.array([k for k in (0, 1, 4, 8, 10) if k < len(obj.keypoints)])
    new_id = {int(k): i for i, k in enumerate(keep)}
    m = (a.object != "cup") | np.isin(a.keypoint, keep)
    kp = np.array([new_id.get(int(k), int(k)) if o == "cup" else int(k) for o, k in zip(a.object, a.keypoint)])
    ann = replace(a, keypoint=kp).select(m)
    spec = replace(scene.spec, objects={**scene.spec.objects, "cup": replace(obj, keypoints=obj.keypoints[keep])})
    sc = replace(scene, spec=spec, annotations=replace(ann, line=np.arange(1, len(ann) + 1)))
    s2 = sb.solve(sc).estimate
    r2 = sb.covariance(sc, s2)
    model = InformationModel(sc, s2, "cup", candidate_frames(sc, s2, "cup"), r2)
    orth = np.eye(6) - np.outer(r2.objects["cup"].unobservable[0], r2.objects["cup"].unobservable[0])
    assert not np.allclose(orth, model.Q, atol=1e-3)                 # unbalanced: the two projections differ
    assert model.rmse(model.start()) == pytest.approx(r2.objects["cup"].keypoint_rmse_m, rel=1e-5)


def test_cli_refuses_right_view_p_and_graph_where_they_do_nothing(case, tmp_path):
    sim, scene, sol, rep = case
    seq = tmp_path / "seq"
    r = CliRunner().invoke(main, ["solve", str(scene.root), "--graph", "sequential", "--out", str(seq)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "bracket", "--solution", str(seq),
                                  "--right-view-p", "0.3"])
    assert r.exit_code == 2 and "--right-view-p does nothing without a predicted RMSE" in r.output
    other = tmp_path / "other.toml"
    other.write_text("[noise]\nclick_px = 2.0\n")
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "bracket", "--solution", str(seq),
                                  "--graph", str(other)])
    assert r.exit_code == 2 and "not the recipe the solution was solved with" in r.output
    with pytest.raises(sb.StereoObjBAError, match="sequential recipe"):
        suggest_frames(scene, sb.load_solution(seq / "solution.json", scene.spec), "bracket", 0, "information")


def test_a_solution_whose_recipe_holds_a_family_gets_fps_without_predictions(case, tmp_path):
    # covariance refuses such a solution (it gives the held family no error): suggest-frames had failed
    # outright, fps included; now fps answers without RMSEs, and information is refused with the reason
    sim, scene, sol, rep = case
    held = tmp_path / "held.toml"
    held.write_text("[free]\nmarkers = false\n")
    out = tmp_path / "held"
    assert CliRunner().invoke(main, ["solve", str(scene.root), "--graph", str(held), "--out", str(out)]).exit_code == 0
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "bracket", "--solution", str(out),
                                  "--method", "fps", "-n", "2"])
    assert r.exit_code == 0 and "holds a family" in r.output and "0." not in r.output.split("kp RMSE mm")[1], r.output
    r = CliRunner().invoke(main, ["suggest-frames", str(scene.root), "--object", "bracket", "--solution", str(out),
                                  "--method", "information"])
    assert r.exit_code == 2 and "holds free.markers = false" in r.output
