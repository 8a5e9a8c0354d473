"""The labeling error: contract output, honesty (static frames, noise estimation, unobservable
directions), the Monte Carlo check, NEES over a few scenes, the CLI."""
from __future__ import annotations

import importlib
import json
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import few_clicks, nees_over_scenes

import stereobj_ba as sb
from stereobj_ba.cli import main
from stereobj_ba.errors import StereoObjBAError
from stereobj_ba.covariance import (
    joint_marginal,
    keypoint_covariances,
    keypoint_jacobian,
    report_to_json,
)
from stereobj_ba.frames import se3_exp, transform_points
from stereobj_ba.montecarlo import monte_carlo
from stereobj_ba.simulate import SimNoise, simulate, write_scene


def _scene(tmp_path_factory, name, seed, noise=None, n_frames=80):
    d = tmp_path_factory.mktemp(name)
    sim = simulate("small", seed, noise, n_frames=n_frames)
    write_scene(sim, d)
    return sb.load_scene(d), sim.truth


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    scene, truth = _scene(tmp_path_factory, "cov", 21)
    return scene, truth, sb.solve(scene).estimate


def test_covariance_at_a_solution_is_the_reports_and_at_the_truth_a_bound_near_it(solved):
    # covariance_at (the Cramer-Rao bound of bench/bench_solve.py) builds the same graph as covariance:
    # at the solution with the recipe's sigmas it gives the report's covariance exactly; at the truth,
    # with the simulator's noise, the bound is near the report's (the noise is the recipe's here)
    from stereobj_ba.covariance import covariance_at
    from stereobj_ba.recipe import load_recipe
    scene, truth, sol = solved
    rec = load_recipe("default")
    at_sol = covariance_at(scene, rec, sol, robust=True)
    rep = sb.covariance(scene, sol, fixed_sigmas=True)
    assert set(at_sol) == set(rep.objects) == set(scene.spec.objects)
    for n, c in at_sol.items():
        np.testing.assert_allclose(c.pose, rep.objects[n].pose, rtol=1e-9, atol=1e-18)
    i = np.searchsorted(truth.rig_frames, sol.rig_frames)
    at = replace(truth, rig_frames=truth.rig_frames[i], world_T_left=truth.world_T_left[i])
    crb = covariance_at(scene, rec, at)
    for n, c in crb.items():
        assert 0.8 < c.keypoint_rmse_m / rep.objects[n].keypoint_rmse_m < 1.25, n


def test_contract_output(solved):
    scene, _, sol = solved
    rep = sb.covariance(scene, sol)
    d = report_to_json(rep)
    assert d["format"] == "stereobj-ba.covariance/1"
    for name, obj in scene.spec.objects.items():
        o = d["objects"][name]
        P = np.array(o["pose_covariance"])
        assert P.shape == (6, 6) and np.allclose(P, P.T) and np.all(np.linalg.eigvalsh(P) > 0)
        kc = np.array([k["covariance_world"] for k in o["keypoints"]])
        assert kc.shape == (len(obj.keypoints), 3, 3)
        assert o["keypoint_rmse_m"] == pytest.approx(np.sqrt(np.mean(np.trace(kc, axis1=1, axis2=2))))
        assert 2e-5 < o["keypoint_rmse_m"] < 2e-3          # tens of microns to a couple of mm
        assert o["unobservable_directions"] == []
    json.dumps(d, allow_nan=False)


def test_keypoint_covariance_follows_the_right_perturbation():
    """Sigma_k = J Sigma J^T with J from world_T_object * Exp(xi): check against sampling."""
    rng = np.random.default_rng(3)
    T = se3_exp(rng.normal(0, 1, 6))
    p = rng.normal(0, 0.1, (4, 3))
    A = rng.normal(0, 1e-3, (6, 6))
    P = A @ A.T
    xi = rng.multivariate_normal(np.zeros(6), P, 20000)
    pts = np.array([transform_points(T @ se3_exp(x), p[None])[0] for x in xi[:4000]])
    emp = np.array([np.cov(pts[:, k].T) for k in range(4)])
    np.testing.assert_allclose(keypoint_covariances(T, p, P), emp, rtol=0.12, atol=1e-12)
    J = keypoint_jacobian(T, p)
    h = 1e-7
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        fd = (transform_points(T @ se3_exp(d), p[None])[0] - transform_points(T @ se3_exp(-d), p[None])[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, i], fd, atol=1e-7)


def test_repeated_static_frames_do_not_shrink_the_static_covariance(solved):
    """A still camera seeing the same pixels twice as often learns nothing new about its bias."""
    scene, _, sol = solved
    rep1 = sb.covariance(scene, sol, fixed_sigmas=True)
    doubled = {}
    for cam, det in scene.static.items():
        off = int(det.frame_numbers.max()) + 1
        doubled[cam] = replace(det, frame_numbers=np.r_[det.frame_numbers, det.frame_numbers + off],
                               frame_targets=np.r_[det.frame_targets, det.frame_targets],
                               frame=np.r_[det.frame, det.frame + off], target=np.r_[det.target, det.target],
                               tag=np.r_[det.tag, det.tag], corners=np.r_[det.corners, det.corners],
                               line=np.r_[det.line, det.line])
    rep2 = sb.covariance(replace(scene, static=doubled), sol, fixed_sigmas=True)
    for cam in scene.static:
        t1 = np.trace(rep1.static_cameras[cam][3:, 3:])
        t2 = np.trace(rep2.static_cameras[cam][3:, 3:])
        assert t2 > 0.95 * t1, (cam, t1, t2)        # independent frames would give t2 ~ t1 / 2


def test_noise_is_estimated_per_family(tmp_path_factory):
    """True clicks 2x, rig corners 0.5x the recipe's: the estimates find it, and the covariance follows."""
    noise = replace(SimNoise(), click_px=2.0, rig_corner_px=0.15)
    scene, truth = _scene(tmp_path_factory, "noisy", 22, noise)
    sol = sb.solve(scene).estimate
    rep = sb.covariance(scene, sol)
    assert rep.noise["clicks"].estimated_sigma_px == pytest.approx(2.0, rel=0.12)
    assert rep.noise["rig_corners"].estimated_sigma_px == pytest.approx(0.15, rel=0.05)
    fixed = sb.covariance(scene, sol, fixed_sigmas=True)
    assert fixed.sigma_scales["clicks"] == 1.0
    for n in rep.objects:       # with 2x click noise the honest error is larger than the recipe's claim
        assert rep.objects[n].keypoint_rmse_m > 1.2 * fixed.objects[n].keypoint_rmse_m


def test_unobservable_direction_is_reported_not_crashed(solved):
    """Clicks on two keypoints only: the rotation about the line through them is unobservable."""
    scene, _, sol = solved
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "none")
    ann = scene.annotations
    oi = ann.object == name
    keep = ~oi | (oi & np.isin(ann.keypoint, [0, 1]))
    rep = sb.covariance(replace(scene, annotations=ann.select(keep)), sol)
    o = rep.objects[name]
    assert len(o.unobservable) == 1
    kp = scene.spec.objects[name].keypoints
    axis = (kp[1] - kp[0]) / np.linalg.norm(kp[1] - kp[0])
    u = o.unobservable[0]
    assert abs(u[:3] @ axis) / np.linalg.norm(u[:3]) > 0.999          # rotation about that line
    assert np.allclose(o.pose @ u, 0, atol=1e-12)                      # zero along it
    assert np.all(np.isfinite(o.pose)) and np.max(np.abs(o.pose)) < 1e-2   # no silent 1e6 numbers


def test_monte_carlo_agrees_with_the_analytic_covariance(solved):
    scene, _, sol = solved
    rep = sb.covariance(scene, sol)
    mc = monte_carlo(scene, sol, rep, 40, workers=2)
    ratio = mc["mean_keypoint_rmse_m"] / mc["mean_analytic_keypoint_rmse_m"]
    assert 0.8 < ratio < 1.25, mc
    assert mc["not_converged"] == 0


def test_monte_carlo_counts_the_re_solves_that_stopped_at_the_iteration_cap(solved):
    # their status was dropped: a stalled re-solve counted in the spread unsaid
    scene, _, sol = solved
    rep = sb.covariance(scene, sol)
    capped = replace(rep, recipe=replace(rep.recipe, optimizer=replace(rep.recipe.optimizer, max_iterations=1)))
    mc = monte_carlo(scene, sol, capped, 4, workers=1)
    assert mc["not_converged"] == 4
    from stereobj_ba.report import format_report
    assert "4 stopped at the iteration cap" in format_report(replace(rep, monte_carlo=mc), scene)


def _dies_on_the_third(seed):
    """A Monte Carlo task whose worker dies (os._exit, as if killed) on the third sample."""
    import importlib
    import os
    if seed % 100003 == 2:
        os._exit(1)
    return importlib.import_module("stereobj_ba.montecarlo")._real_run_for_test(seed)


def test_a_monte_carlo_worker_that_dies_is_an_error_not_a_hang(solved, monkeypatch):
    # e.g. killed for memory: the run says so (a multiprocessing Pool would wait for it for ever)
    import importlib
    mc_mod = importlib.import_module("stereobj_ba.montecarlo")
    scene, _, sol = solved
    rep = sb.covariance(scene, sol)
    monkeypatch.setattr(mc_mod, "_real_run_for_test", mc_mod._run, raising=False)
    monkeypatch.setattr(mc_mod, "_run", _dies_on_the_third)          # forked workers inherit it
    import multiprocessing
    before = {p.pid for p in multiprocessing.active_children()}      # (an earlier test's, still winding down)
    with pytest.raises(StereoObjBAError, match="worker process died"):
        monte_carlo(scene, sol, rep, 8, workers=2)
    assert not [p for p in multiprocessing.active_children() if p.is_alive() and p.pid not in before]
    import threading                # and the pool's manager thread, which joins them, is done
    assert not [t for t in threading.enumerate() if type(t).__name__ == "_ExecutorManagerThread" and t.is_alive()]


def test_nees_and_coverage_on_a_few_scenes(tmp_path_factory):
    """A regression guard for honesty (the full check is bench/bench_covariance.py)."""
    nees = nees_over_scenes(tmp_path_factory, 10, first_seed=300, rng_seed=7, n_frames=60)
    assert 4.0 < nees.mean() < 8.5, nees
    assert np.mean(nees < 12.59) > 0.8, nees


def test_cli_covariance_writes_json_and_html(solved, tmp_path):
    scene, _, _ = solved
    d = tmp_path / "s"
    import shutil
    shutil.copytree(scene.root, d)
    assert CliRunner().invoke(main, ["solve", str(d)]).exit_code == 0
    html = tmp_path / "r.html"
    r = CliRunner().invoke(main, ["covariance", str(d), "--html", str(html), "--frames", "3,10"])
    assert r.exit_code == 0, r.output
    assert "kp RMSE mm" in r.output and "camera : clicks" in r.output and "per frame" in r.output
    cov = json.loads((d / "solution" / "covariance.json").read_text())
    assert set(cov["objects"]) == set(scene.spec.objects) and "3" in cov["frames"]
    text = html.read_text()
    assert text.count("<img src='data:image/png;base64,") >= 4
    r = CliRunner().invoke(main, ["covariance", str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "Traceback" not in r.output


def test_noiseless_data_gives_a_tiny_covariance_not_a_failure(tmp_path):
    """Residuals ~1e-6 of the recipe's sigmas: the graph is weighted at MIN_SIGMA_SCALE, not at the
    estimate, whose information would drown the marginals in rounding."""
    from stereobj_ba.simulate import SimNoise, simulate, write_scene
    from stereobj_ba.variance import MIN_SIGMA_SCALE
    write_scene(simulate("small", 5, SimNoise.noiseless(), n_frames=60), tmp_path)
    scene = sb.load_scene(tmp_path)
    r = sb.solve(scene)
    assert all(s == pytest.approx(MIN_SIGMA_SCALE) for s in r.summary["sigma_scales"].values())
    rep = sb.covariance(scene, r.estimate)
    assert all(n.sigma_scale < MIN_SIGMA_SCALE for n in rep.noise.values())
    assert all(0 < o.keypoint_rmse_m < 1e-5 for o in rep.objects.values())


def test_a_determined_but_badly_scaled_object_gets_its_covariance():
    # 4 clicks in one view: the hammer's pose is determined (smallest Hessian eigenvalue 1.3e3 of 1.4e13),
    # but Cholesky lost a pivot to cancellation against the 1e-6 m keypoint ties ("keypoint 0 not
    # determined"); the QR fallback gives 6.6 mm predicted for 9.2 mm actual
    sim = simulate("small", 3)
    scene, _ = few_clicks(sim.scene, "hammer", 4)
    est = sb.solve(scene).estimate
    rep = sb.covariance(scene, est)
    actual = sb.evaluate(scene, est, sim.truth)["objects"]["hammer"]["keypoint_rmse_mm"] / 1e3
    assert 0.25 < rep.objects["hammer"].keypoint_rmse_m / actual < 4


def test_a_variable_the_data_does_not_determine_is_named_not_reported():
    # a rig pose seen through three points 1e-9 m apart (6 equations of numerical rank 2): Cholesky fails,
    # QR does not (no structural deficiency), and its factor's pivots (1.9e-16 of the largest) give it away
    import gtsam
    from types import SimpleNamespace

    from stereobj_ba import keys
    from stereobj_ba.covariance import _eliminate
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    cal = gtsam.Cal3_S2(500, 500, 0, 320, 240)
    cam = gtsam.PinholeCameraCal3_S2(gtsam.Pose3(), cal)
    for c, p in enumerate([(0, 0, 1), (1e-9, 0, 1), (0, 1e-9, 1)]):
        pt = gtsam.Point3(*p)
        g.add(gtsam.PriorFactorPoint3(keys.N(3, c), pt, gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
        g.add(gtsam.GenericProjectionFactorCal3_S2(cam.project(pt), gtsam.noiseModel.Isotropic.Sigma(2, 1.0),
                                                   keys.X(120), keys.N(3, c), cal))
        v.insert(keys.N(3, c), pt)
    v.insert(keys.X(120), gtsam.Pose3())
    scene = simulate("small", 3).scene
    with pytest.raises(sb.UnderconstrainedError, match="rig frame 120"):
        _eliminate(SimpleNamespace(graph=g, values=v), scene, [keys.N(3, c) for c in range(3)])


def test_a_clicked_frame_without_a_marginal_is_named_not_a_traceback(small, monkeypatch):
    # the click leverages need the joint marginal of each clicked frame and its keypoints; if GTSAM cannot
    # give one even with every root variable beside them, the frame is named in one UnderconstrainedError
    import importlib

    from stereobj_ba import keys
    cov_mod = importlib.import_module("stereobj_ba.covariance")
    scene, _ = small
    sol = sb.solve(scene).estimate
    f = int(np.unique(scene.annotations.frame)[0])
    real = cov_mod._joint

    def joint(bt, ks, dims):
        if keys.X(f) in ks:
            raise RuntimeError(f"Indeterminant linear system detected while working near variable "
                               f"{keys.X(f)} (Symbol: x{f}).")
        return real(bt, ks, dims)
    monkeypatch.setattr(cov_mod, "_joint", joint)
    with pytest.raises(sb.UnderconstrainedError, match=f"rig frame {f}"):
        sb.covariance(scene, sol)


def test_a_click_sigma_estimated_from_few_clicks_widens_the_covariance(small):
    # each object clicked in one frame and view (5 clicks): the click sigma comes from ~12 redundant
    # measurements, so the pose error is Student-t; the covariance takes r / (r - 2) of the plug-in one
    # (bench/bench_sparse_covariance.py measures the calibration this gives)
    from unittest import mock

    from stereobj_ba.variance import FamilyNoise
    scene, _ = small
    a = scene.annotations
    keep = np.zeros(len(a), bool)
    for name in np.unique(a.object):
        m = a.object == name
        rows = np.flatnonzero(m & (a.frame == np.unique(a.frame[m])[0]) & (a.view == 0))
        keep[rows[:5]] = True
    sparse = replace(scene, annotations=replace(a.select(keep), line=np.arange(1, keep.sum() + 1)))
    r = sb.solve(sparse)
    rep = sb.covariance(sparse, r.estimate)
    nz = rep.noise["clicks"]
    # the clicks are all each object has: their leverages add up to its 6 dof exactly (from the keypoint's
    # marginal alone, which carries its frame's uncertainty too, they added up to more)
    assert nz.redundancy == pytest.approx(nz.measurements - 6 * len(r.estimate.world_T_object), abs=0.01)
    assert 4 < nz.redundancy < 30
    t = np.sqrt(nz.redundancy / (nz.redundancy - 2))
    assert rep.sigma_scales["clicks"] == pytest.approx(nz.used_scale * t, rel=0.03)
    with mock.patch.object(FamilyNoise, "estimate_inflation", property(lambda self: 1.0)):
        plug_in = sb.covariance(sparse, r.estimate)
    assert plug_in.sigma_scales["clicks"] == pytest.approx(plug_in.noise["clicks"].used_scale, rel=0.03)
    for n, o in rep.objects.items():              # the clicks are nearly all of these objects' error
        ratio = np.trace(o.pose) / np.trace(plug_in.objects[n].pose)
        assert 1 + 0.7 * (t ** 2 - 1) < ratio < t ** 2 * 1.08, (n, ratio, t)
    # a fully clicked scene has hundreds: its covariance is the plug-in one
    full = sb.covariance(scene, sb.solve(scene).estimate)
    assert full.noise["clicks"].estimate_inflation < 1.01


def test_every_rig_frame_has_a_marginal_where_gtsams_shortcut_calls_it_indeterminate(tmp_path):
    # objects clicked in one frame each (5 clicks, left view): GTSAM's single-variable marginal of most rig
    # frames raises "indeterminate" (its shortcut through the 1e-6 m rigid ties); with a root variable
    # beside them it does not, and the frame's block is the same
    from stereobj_ba import keys
    from stereobj_ba.covariance import _root_of
    write_scene(simulate("small", 5), tmp_path)
    scene = sb.load_scene(tmp_path)
    a = scene.annotations
    keep = np.zeros(len(a), bool)
    for name, f in (("bracket", 57), ("hammer", 32), ("twinpost", 61)):
        keep[np.flatnonzero((a.object == name) & (a.frame == f) & (a.view == 0))[:5]] = True
    scene = replace(scene, annotations=replace(a.select(keep), line=np.arange(1, keep.sum() + 1)))
    rep = sb.covariance(scene, sb.solve(scene).estimate, rig_sigmas=True)
    bt, frames = rep.bayes_tree, sorted(rep.rig_translation_sigma_m)
    shortcut_fails = []
    for f in frames:
        try:
            bt.marginalCovariance(keys.X(f))
        except RuntimeError:
            shortcut_fails.append(f)
    assert len(shortcut_fails) > 10                          # the case this is about
    assert all(np.isfinite(v) and v > 0 for v in rep.rig_translation_sigma_m.values())
    root = _root_of(bt)[0]
    for f in shortcut_fails[:5]:
        alone = joint_marginal(rep, [keys.X(f)])
        assert np.allclose(alone, joint_marginal(rep, [keys.X(f), root])[:6, :6], rtol=1e-9, atol=0)
        assert rep.rig_translation_sigma_m[f] == pytest.approx(np.sqrt(np.trace(alone[3:, 3:])), rel=1e-9)


def test_observable_covariance_conditions_on_the_gauge_and_is_zero_along_what_it_reports():
    """Unobservable directions come from the data's information only (a continuous object's gauge prior
    at 1e-12 m^2 does not set the scale), and the covariance is the inverse of the information across
    them: zero along each reported direction, even one mixing rotation and translation."""
    from stereobj_ba.covariance import _complement, observable_covariance
    rng = np.random.default_rng(4)
    # a rotation about an axis through (0.05, 0, 0): [a, p x a]
    u = np.array([0.0, 0, 1, 0, -0.05, 0])
    u /= np.linalg.norm(u)
    B = _complement(u[None])
    G = rng.standard_normal((5, 5))
    info = B @ (G @ G.T + np.eye(5)) @ B.T * 1e6
    P, dirs = observable_covariance(np.linalg.inv(info + np.eye(6)), 1.0, 0.05)
    assert len(dirs) == 1 and abs(dirs[0] @ u) > 1 - 1e-9
    assert np.linalg.norm(P @ u) < 1e-9 * np.linalg.norm(P)
    np.testing.assert_allclose(P, B @ np.linalg.inv(B.T @ info @ B) @ B.T, rtol=1e-6, atol=1e-15)
    # a continuous object's axis s held by a 1e-6 gauge prior; one other direction known 1e5 times
    # less than the best, still observable
    s = np.array([0.0, 0, 1, 0, 0, 0])
    B = _complement(s[None])
    w = np.array([1e8, 5e7, 2e7, 1e7, 1e3])
    V, _ = np.linalg.qr(rng.standard_normal((5, 5)))
    info = B @ (V * w) @ V.T @ B.T
    cov = np.linalg.inv(info + np.eye(6) + 1e12 * np.outer(s, s))
    P, dirs = observable_covariance(cov, 1.0, 0.06, gauge=s)
    assert len(dirs) == 1 and abs(dirs[0] @ s) > 1 - 1e-9
    np.testing.assert_allclose(P, B @ np.linalg.inv(B.T @ info @ B) @ B.T, rtol=1e-4, atol=1e-12)


def _clicks_only_reference(scene, sol, name):
    """The object's information from its clicks in the graph itself, every camera, rig pose and marker
    held exact by 1e-9 priors (the kernel's weights and a continuous object's free phases included)."""
    import gtsam

    from stereobj_ba import keys
    from stereobj_ba.measurements import build_measurements
    from stereobj_ba.robust import solved_clicks
    cv = importlib.import_module("stereobj_ba.covariance")
    rep = sb.covariance(scene, sol)
    rec = rep.recipe
    meas, rows, _ = solved_clicks(scene, build_measurements(scene, rec), sol, rec.outliers.downweight)
    b = cv._graph_at(scene, meas, rec, sol, rep.sigma_scales, rows)
    g = gtsam.NonlinearFactorGraph(b.graph)
    for k in b.values.keys():
        ch = chr(gtsam.Symbol(k).chr())
        if ch in (keys.STATIC, keys.RIG, keys.MARKER):
            g.add(gtsam.PriorFactorPose3(k, b.values.atPose3(k), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
        elif ch == keys.MARKER_PT:
            g.add(gtsam.PriorFactorPoint3(k, b.values.atPoint3(k), gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
    oi = list(scene.spec.objects).index(name)
    C = gtsam.Marginals(g, b.values).marginalCovariance(keys.O(oi))
    H = cv._clicks_only_covariance(scene, meas, sol, oi, rep.sigma_scales["clicks"], rows, rec.robust["clicks"])
    s = cv.symmetry_direction(scene.spec.objects[name])
    B = np.eye(6) if s is None else cv._complement(s[None])
    return B.T @ H @ B, np.linalg.inv(B.T @ C @ B) - np.eye(B.shape[1]) / cv.WEAK_PRIOR_SIGMA**2


@pytest.fixture(scope="module")
def cup(tmp_path_factory):
    d = tmp_path_factory.mktemp("cup")
    write_scene(simulate("small", 3, continuous_object=True, n_frames=80), d)
    scene = sb.load_scene(d)
    return scene, sb.solve(scene).estimate


def test_the_click_share_is_the_graphs_own_click_information(solved, cup):
    """'camera : clicks' compares like with like: the clicks' information with the cameras exact is what
    the graph's linearised click factors give (Huber-weighted as there; a continuous object's phase
    free in each frame), within the 1e-6 m rigid ties."""
    scene, _, sol = solved
    for sc, so in ((scene, sol), cup):
        for n in so.world_T_object:
            got, ref = _clicks_only_reference(sc, so, n)
            assert np.abs(got - ref).max() < 1e-3 * np.abs(ref).max(), n


def test_a_continuous_object_clicked_in_one_view_has_only_its_axis_unobservable(cup):
    """A cup clicked in one frame and one view: its clicks fix everything but the rotation about its axis
    (the gauge prior on that rotation must not make weakly known directions look unobservable)."""
    scene, _ = cup
    a = scene.annotations
    first = a.frame[a.object == "cup"].min()
    keep = (a.object != "cup") | ((a.frame == first) & (a.view == 0))
    sc = replace(scene, annotations=replace(a.select(keep), line=np.arange(1, int(keep.sum()) + 1)))
    sol = sb.solve(sc).estimate
    rep = sb.covariance(sc, sol)
    o = rep.objects["cup"]
    s = importlib.import_module("stereobj_ba.covariance").symmetry_direction(scene.spec.objects["cup"])
    assert len(o.unobservable) == 1 and abs(o.unobservable[0] @ s) > 1 - 1e-9
    assert np.linalg.norm(o.pose @ s) < 1e-9 * np.linalg.norm(o.pose)
    # the five other directions are all in the covariance, none dropped
    assert np.linalg.matrix_rank(o.pose, tol=1e-12 * np.abs(o.pose).max()) == 5


def test_a_symmetric_objects_expected_add_s_is_evaluates_add_s_over_its_error(tmp_path):
    # covariance printed an expected ADD where evaluate scores a symmetric object by ADD-S (the BOP
    # convention): on a dense mesh (vertices ~1 mm apart, so the nearest vertex is not the same one)
    # the expected ADD-S is the mean of evaluate's own ADD-S over poses drawn from the covariance
    import trimesh
    from scipy.spatial import cKDTree
    d = tmp_path / "scene"
    write_scene(simulate("small", 5, SimNoise().scaled(10), n_frames=60), d)      # errors of ~2 mm
    scene = sb.load_scene(d)
    name = "twinpost"
    assert scene.spec.objects[name].symmetry.type == "discrete"
    kp = scene.spec.objects[name].keypoints
    dense = trimesh.creation.icosphere(subdivisions=6, radius=0.03)         # 40,962 vertices, ~0.6 mm apart
    dense.apply_translation(kp.mean(0))
    dense.export(d / scene.spec.objects[name].model)
    r = sb.solve(scene)
    rep = sb.covariance(scene, r.estimate)
    o = rep.objects[name]
    assert o.add_metric == "adds" and o.expected_add_bop_m == o.expected_adds_m
    assert o.expected_adds_m < 0.8 * o.expected_add_m                      # a sphere's turns cost it nothing
    T = r.estimate.world_T_object[name]
    v = np.asarray(dense.vertices)
    tree = cKDTree(transform_points(T, v[None])[0])
    w, V = np.linalg.eigh(o.pose)
    xi = np.random.default_rng(1).standard_normal((150, 6)) @ (V * np.sqrt(np.clip(w, 0, None))).T
    adds = [np.mean(tree.query(transform_points(T @ se3_exp(x), v[None])[0])[0]) for x in xi]
    # measured: 0.93 mm against 0.90 mm sampled (ADD 1.93 mm)
    assert abs(o.expected_adds_m / np.mean(adds) - 1) < 0.1, (o.expected_adds_m, np.mean(adds))
    from stereobj_ba.report import format_report
    row = next(ln for ln in format_report(rep, scene).splitlines() if ln.startswith(name))
    assert f"{o.expected_adds_m * 1e3:.3f}" in row.split()


def test_a_body_of_revolutions_keypoint_error_is_after_its_best_phase(tmp_path):
    # its keypoints unbalanced about the axis (a rim pair 90 degrees apart, a lower ring point, the bottom,
    # the centre): the error modulo the phase is what is left after the phase that fits the keypoints
    # best, as evaluate scores it; the orthogonal projection of the pose error overstated it by 8 %
    d = tmp_path / "scene"
    write_scene(simulate("small", 3, continuous_object=True, n_frames=80), d)
    keep = [0, 1, 4, 8, 10]
    s = json.loads((d / "scene.json").read_text())
    s["objects"]["cup"]["keypoints"] = [s["objects"]["cup"]["keypoints"][i] for i in keep]
    (d / "scene.json").write_text(json.dumps(s))
    rows = [json.loads(x) for x in (d / "annotations.jsonl").read_text().splitlines()]
    rows = [{**r, "keypoint": keep.index(r["keypoint"])} if r["object"] == "cup" else r
            for r in rows if r["object"] != "cup" or r["keypoint"] in keep]
    (d / "annotations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    scene = sb.load_scene(d)
    r = sb.solve(scene)
    o = sb.covariance(scene, r.estimate).objects["cup"]
    u = o.unobservable[0]
    J = keypoint_jacobian(r.estimate.world_T_object["cup"], scene.spec.objects["cup"].keypoints)   # (k, 3, 6)
    w, V = np.linalg.eigh(o.pose)
    xi = np.random.default_rng(0).standard_normal((4000, 6)) @ (V * np.sqrt(np.clip(w, 0, None))).T
    Ju = (J @ u).reshape(-1)                                     # the keypoints' motion along the phase
    D = np.einsum("kij,sj->ski", J, xi).reshape(len(xi), -1)
    best = D - np.outer(D @ Ju / (Ju @ Ju), Ju)                  # each error less its best phase
    sampled = np.sqrt(np.mean(np.sum(best ** 2, 1)) / len(J))
    assert abs(o.keypoint_rmse_m / sampled - 1) < 0.03, (o.keypoint_rmse_m, sampled)     # the old: 6.9 % over
    plain = np.sqrt(np.mean(np.sum(D ** 2, 1)) / len(J))        # the orthogonal projection's figure
    assert o.keypoint_rmse_m < 0.95 * plain, (o.keypoint_rmse_m, plain)


def test_a_frame_asked_for_that_is_not_solved_is_an_error(solved):
    scene, _, sol = solved
    bad = int(sol.rig_frames.max()) + 1000
    with pytest.raises(StereoObjBAError, match=f"frame {bad} is not a solved rig frame"):
        sb.covariance(scene, sol, frames=[int(sol.rig_frames[0]), bad])


def test_the_best_move_along_a_direction_that_moves_no_keypoint_is_none():
    # keypoints on a tilted axis: its phase moves none of them, so nothing is taken out (a pseudo-inverse of
    # roundoff gave |Q| = 16 and a keypoint RMSE 3 % over the orthogonal one)
    from stereobj_ba.covariance import best_move_projector
    a = np.array([0.3, -0.2, 0.93])
    a /= np.linalg.norm(a)
    p = np.array([0.01, 0.02, -0.01])
    kps = p + np.outer([0.0, 0.03, 0.07], a)
    u = np.r_[a, np.cross(p, a)]
    u /= np.linalg.norm(u)
    assert np.abs(best_move_projector(kps, u[None]) - np.eye(6)).max() < 1e-9
    off = kps + 0.02 * np.cross(a, [1.0, 0, 0]) / np.linalg.norm(np.cross(a, [1.0, 0, 0]))     # 2 cm off: a move
    Q = best_move_projector(np.vstack([kps, off]), u[None])
    J = keypoint_jacobian(np.eye(4), np.vstack([kps, off])).reshape(-1, 6)
    assert np.abs(J @ Q @ u).max() < 1e-12 and np.abs(Q @ u).max() < 1e-9      # the phase itself is taken out


def test_a_symmetric_object_without_a_mesh_has_an_expected_add_s_of_its_keypoints(tmp_path):
    # without a mesh the ADD(-S) column showed "-" for a symmetric object (ADD fell back to the keypoints,
    # ADD-S did not)
    d = tmp_path / "scene"
    write_scene(simulate("small", 3, n_frames=60), d)
    (d / "models" / "twinpost.ply").unlink()
    scene = sb.load_scene(d)
    o = sb.covariance(scene, sb.solve(scene).estimate).objects["twinpost"]
    # (at most ADD: equal where each displaced keypoint's nearest is itself, up to the two sums' rounding)
    assert o.add_metric == "adds" and o.expected_adds_m is not None
    assert 0 < o.expected_adds_m <= o.expected_add_m * (1 + 1e-12)
