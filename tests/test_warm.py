"""Warm-started re-solves (solve(..., start=previous)): the annotation tool's re-solve after new clicks."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import stereobj_ba as sb
from conftest import few_clicks
from stereobj_ba.scene import Annotations
from stereobj_ba.simulate import SimNoise, simulate, write_scene


def _without(scene, name, frame):
    a = scene.annotations
    return replace(scene, annotations=a.select(~((a.object == name) & (a.frame == frame))))


def _with_gross_click(scene):
    """The scene with one hammer click moved 43 px, and that click's row."""
    a = scene.annotations
    i = int(np.flatnonzero(a.object == "hammer")[5])
    uv = a.uv.copy()
    uv[i] += [35.0, -25.0]
    return replace(scene, annotations=replace(a, uv=uv)), i


def _kp_diff_m(scene, a, b):
    """Largest keypoint distance between two estimates' object poses (m), over the objects both have."""
    out = 0.0
    for n in a.world_T_object:
        kp = scene.spec.objects[n].keypoints
        pa = kp @ a.world_T_object[n][:3, :3].T + a.world_T_object[n][:3, 3]
        pb = kp @ b.world_T_object[n][:3, :3].T + b.world_T_object[n][:3, 3]
        out = max(out, float(np.linalg.norm(pa - pb, axis=1).max()))
    return out


@pytest.fixture(scope="module")
def cup(tmp_path_factory):
    d = tmp_path_factory.mktemp("warm_cup")
    sim = simulate("small", 43, n_frames=80, continuous_object=True)
    write_scene(sim, d)
    return sb.load_scene(d), sim.truth


def test_a_warm_re_solve_after_new_clicks_reaches_the_cold_optimum(small):
    scene, truth = small
    last = int(np.max(scene.annotations.frame[scene.annotations.object == "bracket"]))
    prev = sb.solve(_without(scene, "bracket", last))
    cold = sb.solve(scene)
    warm = sb.solve(scene, start=prev)
    assert warm.status == cold.status == "converged"
    assert set(warm.estimate.world_T_object) == set(cold.estimate.world_T_object)
    np.testing.assert_array_equal(warm.estimate.rig_frames, cold.estimate.rig_frames)
    assert _kp_diff_m(scene, warm.estimate, cold.estimate) < 2e-5          # 20 um: the noise-scale tolerance
    assert np.abs(warm.estimate.world_T_left[:, :3, 3] - cold.estimate.world_T_left[:, :3, 3]).max() < 2e-5
    # the start did the work: no rig frame posed again, the unchanged tag-corner factors reused, fewer iterations
    assert warm.timings["initialize.rig_pnp"] < 0.5 * cold.timings["initialize.rig_pnp"]
    w = warm.summary["warm_start"]
    assert w["fragments_reused"] == ["markers", "rig_corners", "static_corners"] and w["measurements_reused"]
    assert w["rig_frames"] == len(prev.estimate.rig_frames) and w["objects"] == sorted(prev.estimate.world_T_object)
    assert cold.summary["warm_start"] is None
    assert warm.iterations < cold.iterations
    ev = sb.evaluate(scene, warm.estimate, truth)
    assert ev["mean_keypoint_rmse_mm"] < 1.0


def test_a_warm_start_places_an_object_it_did_not_have(small):
    scene, _ = small
    a = scene.annotations
    prev = sb.solve(replace(scene, annotations=a.select(a.object != "hammer")))
    assert "hammer" not in prev.estimate.world_T_object
    warm = sb.solve(scene, start=prev)
    cold = sb.solve(scene)
    assert "hammer" in warm.estimate.world_T_object
    assert _kp_diff_m(scene, warm.estimate, cold.estimate) < 2e-5


def test_a_warm_start_read_from_solution_json_and_an_unchanged_scene(small, tmp_path):
    scene, _ = small
    first = sb.solve(scene)
    sb.write_solution(first, tmp_path / "solution")
    start = sb.load_solution(tmp_path / "solution" / "solution.json", scene.spec)
    again = sb.solve(scene, start=start)          # nothing changed: LM starts at the optimum, not an error
    assert again.status == "converged"
    w = again.summary["warm_start"]                # a SceneEstimate carries no graph or tables to reuse
    assert w["from"] == "estimate" and w["fragments_reused"] == [] and not w["measurements_reused"]
    assert _kp_diff_m(scene, again.estimate, first.estimate) < 2e-5
    same = sb.solve(scene, start=first)
    assert same.iterations <= 2 and _kp_diff_m(scene, same.estimate, first.estimate) < 2e-5


def test_a_changed_camera_model_rebuilds_what_depends_on_it(small):
    scene, _ = small
    prev = sb.solve(scene)
    rig = replace(scene.spec.rig, left_T_right=scene.spec.rig.left_T_right @ np.diag([1.0, 1, 1, 1]))
    rig.left_T_right[0, 3] += 0.002                               # a 2 mm longer stereo baseline
    moved = replace(scene, spec=replace(scene.spec, rig=rig))
    warm = sb.solve(moved, start=prev)
    cold = sb.solve(moved)
    w = warm.summary["warm_start"]
    assert w["fragments_reused"] == [] and not w["measurements_reused"]
    assert _kp_diff_m(scene, warm.estimate, cold.estimate) < 2e-5


def test_a_warm_start_keeps_a_flagged_click_flagged_in_one_round(small):
    scene, _ = small
    a = scene.annotations
    bad, i = _with_gross_click(scene)
    last = int(np.max(a.frame[a.object == "bracket"]))
    prev = sb.solve(_without(bad, "bracket", last))
    assert [c["line"] for c in prev.flags.clicks] == [int(a.line[i])]
    warm = sb.solve(bad, start=prev)
    cold = sb.solve(bad)
    assert [c["line"] for c in warm.flags.clicks] == [c["line"] for c in cold.flags.clicks] == [int(a.line[i])]
    assert "rounds" not in warm.reason                         # the flag was where the iteration started
    assert _kp_diff_m(scene, warm.estimate, cold.estimate) < 2e-5


def test_a_continuous_object_keeps_its_pose_and_a_new_frame_gets_its_phase_fitted(cup):
    scene, _ = cup
    cont = [n for n, o in scene.spec.objects.items() if o.symmetry.type == "continuous"]
    assert cont
    name = cont[0]
    obj = scene.spec.objects[name]
    last = int(np.max(scene.annotations.frame[scene.annotations.object == name]))
    prev = sb.solve(_without(scene, name, last))
    warm = sb.solve(scene, start=prev)
    cold = sb.solve(scene)
    assert warm.status == "converged"
    assert name in warm.summary["warm_start"]["objects"]          # kept, not seeded afresh
    assert set(warm.estimate.phases[name]) == set(cold.estimate.phases[name])
    # each frame's pose as its labels fit it (the phase about the axis is relative to an arbitrary gauge)
    for f in cold.estimate.phases[name]:
        kw = [obj.keypoints @ T[:3, :3].T + T[:3, 3] for T in
              (obj.pose_in_frame(e.world_T_object[name], e.phases[name], f) for e in (warm.estimate, cold.estimate))]
        assert np.linalg.norm(kw[0] - kw[1], axis=1).max() < 2e-5, f
    assert warm.summary["iterations"] <= cold.summary["iterations"]


def test_a_frames_phase_no_click_fixed_is_fitted_afresh_once_one_does(cup):
    # the start posed a frame of the body of revolution from its click on the axis only (any phase fits):
    # with the frame's rim clicks added, that phase is stale and is fitted to them, not kept
    scene, _ = cup
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "continuous")
    obj = scene.spec.objects[name]
    axis_kp = int(np.flatnonzero(np.hypot(obj.keypoints[:, 0], obj.keypoints[:, 1]) < 1e-9)[0])
    a = scene.annotations
    F = int(np.max(a.frame[(a.object == name) & (a.keypoint == axis_kp)]))
    off = (a.object == name) & (a.frame == F) & (a.keypoint != axis_kp)
    prev = sb.solve(replace(scene, annotations=a.select(~off)))
    # the seed: the start's pose, frame F's phase fitted to its rim clicks (LM may or may not find its way
    # from an arbitrary phase), the other frames' phases the start's
    from stereobj_ba.initialize import sequential_pipeline
    from stereobj_ba.measurements import build_measurements
    seed = sequential_pipeline(scene, build_measurements(scene, sb.load_recipe("default")), start=prev.estimate)
    assert name in seed.warm["objects"]
    for f, phi in prev.estimate.phases[name].items():
        d = np.angle(np.exp(1j * (seed.estimate.phases[name][f] - phi)))
        assert (abs(d) > np.radians(5)) if f == F else d == 0, (f, np.degrees(d))
    warm = sb.solve(scene, start=prev)
    cold = sb.solve(scene)
    assert name in warm.summary["warm_start"]["objects"] and not warm.flags.clicks
    kw = [obj.keypoints @ T[:3, :3].T + T[:3, 3] for T in
          (obj.pose_in_frame(e.world_T_object[name], e.phases[name], F) for e in (warm.estimate, cold.estimate))]
    assert np.linalg.norm(kw[0] - kw[1], axis=1).max() < 2e-5


def test_a_warm_start_keeps_the_phases_of_a_frame_with_a_dropped_gross_click(cup):
    # the gross click (dropped by the solve) is still among the clicks the start's phases are checked
    # against: it must not pull the frame's phase away from the solve's
    from stereobj_ba.initialize import sequential_pipeline
    from stereobj_ba.measurements import build_measurements
    scene, _ = cup
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "continuous")
    a = scene.annotations
    obj = scene.spec.objects[name]
    rim = np.flatnonzero((a.object == name) & (np.hypot(*obj.keypoints[a.keypoint][:, :2].T) > 1e-6))
    uv = a.uv.copy()
    uv[rim[3]] += [60.0, 60.0]
    scene = replace(scene, annotations=replace(a, uv=uv))
    prev = sb.solve(scene)
    assert [c["line"] for c in prev.flags.clicks] == [int(a.line[rim[3]])]
    seed = sequential_pipeline(scene, build_measurements(scene, sb.load_recipe("default")), start=prev.estimate)
    assert seed.estimate.phases[name] == prev.estimate.phases[name]


def test_object_alignment_keeps_each_continuous_frame_pose_relative_to_the_object(cup):
    # align_objects moves a continuous object's every frame with it, also one whose clicks are all out
    import gtsam

    from stereobj_ba import keys
    from stereobj_ba.frames import inv_T
    from stereobj_ba.solve import align_objects
    scene, _ = cup
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "continuous")
    oi = list(scene.spec.objects).index(name)
    r = sb.solve(scene)
    ck = r.measurements.clicks
    F = int(np.unique(ck.frame[ck.obj == oi])[1])
    rows = np.flatnonzero(np.isin(ck.frame, r.estimate.rig_frames) & ~((ck.obj == oi) & (ck.frame == F)))
    v = gtsam.Values(r.values)
    D = gtsam.Pose3(gtsam.Rot3.Rx(0.02), np.array([0.003, 0.0, 0.0]))     # the object and its frames moved
    v.update(keys.O(oi), D.compose(v.atPose3(keys.O(oi))))
    for f in r.estimate.phases[name]:
        v.update(keys.Q(oi, f), D.compose(v.atPose3(keys.Q(oi, f))))
    out = align_objects(scene, r.measurements, r.recipe, v, rows, None, 1.0)
    On, Oo = out.atPose3(keys.O(oi)).matrix(), v.atPose3(keys.O(oi)).matrix()
    assert np.abs(On - Oo).max() > 1e-3                     # it did turn the object back
    # every frame keeps its pose relative to the object up to one common rotation about the axis (the gauge
    # stays with O, the frames take it): frame F, with no clicks of its own, moved with the object too
    G = [inv_T(On) @ out.atPose3(keys.Q(oi, f)).matrix() @ inv_T(inv_T(Oo) @ v.atPose3(keys.Q(oi, f)).matrix())
         for f in r.estimate.phases[name]]
    tw = scene.spec.objects[name].symmetry_twist
    from stereobj_ba.frames import se3_log
    xi = se3_log(G[0])
    assert np.linalg.norm(xi - (xi @ tw / (tw @ tw)) * tw) < 1e-9
    assert all(np.abs(g - G[0]).max() < 1e-9 for g in G)
    assert F in r.estimate.phases[name]


def test_the_sequential_recipe_ignores_a_start(small):
    scene, _ = small
    prev = sb.solve(scene)
    a = sb.solve(scene, "sequential", start=prev)
    b = sb.solve(scene, "sequential")
    for n in b.estimate.world_T_object:
        np.testing.assert_allclose(a.estimate.world_T_object[n], b.estimate.world_T_object[n])


def test_clicks_added_as_an_annotation_tool_would_append_them(small):
    scene, _ = small
    a = scene.annotations
    keep = a.frame < 40
    prev = sb.solve(replace(scene, annotations=a.select(keep)))
    # the tool appends the new rows (fresh line numbers) and re-solves from what it shows
    new = a.select(~keep)
    rows = Annotations(*(np.concatenate([getattr(a.select(keep), f), getattr(new, f)]) for f in a.__dataclass_fields__))
    rows = replace(rows, line=np.arange(1, len(rows) + 1))
    sc = replace(scene, annotations=rows)
    warm = sb.solve(sc, start=prev)
    cold = sb.solve(sc)
    assert _kp_diff_m(scene, warm.estimate, cold.estimate) < 2e-5


def test_a_stale_start_is_not_trusted_where_it_does_not_fit(small):
    # rig frames whose start pose does not reproject their corners are posed again by PnP, and an object
    # whose start pose fits its clicks worse than a fresh seed is seeded afresh
    from stereobj_ba.frames import se3_exp
    scene, _ = small
    prev = sb.solve(scene).estimate
    T = prev.world_T_left.copy()
    T[10:15] = T[10:15] @ se3_exp(np.array([0.0, 0.3, 0.0, 0.2, 0.0, 0.0]))
    O = dict(prev.world_T_object)
    O["hammer"] = O["hammer"] @ se3_exp(np.array([1.5, 0.0, 0.0, 0.0, 0.3, 0.0]))
    stale = replace(prev, world_T_left=T, world_T_object=O)
    warm = sb.solve(scene, start=stale)
    cold = sb.solve(scene)
    w = warm.summary["warm_start"]
    assert w["rig_frames"] == len(prev.rig_frames) - 5
    assert w["objects"] == sorted(set(prev.world_T_object) - {"hammer"})
    assert _kp_diff_m(scene, warm.estimate, cold.estimate) < 2e-5
    assert np.abs(warm.estimate.world_T_left[:, :3, 3] - cold.estimate.world_T_left[:, :3, 3]).max() < 2e-5


def test_a_start_from_another_scene_or_with_moved_markers_is_not_trusted(small, tmp_path):
    # its static cameras and markers are checked against the static detections like the rest: a start
    # whose markers or cameras do not fit is seeded afresh, so the answer is the cold one
    from stereobj_ba.frames import se3_exp
    scene, _ = small
    cold = sb.solve(scene)
    e = cold.estimate
    t0 = sorted(e.marker_corners_world)[0]
    moved = {t: c + ([0.1, 0.0, 0.0] if t == t0 else 0.0) for t, c in e.marker_corners_world.items()}
    turned = {n: T @ se3_exp(np.array([0.3, 0, 0, 0, 0, 0])) for n, T in e.world_T_static.items()}
    other_sim = simulate("small", 12, n_frames=80)
    write_scene(other_sim, tmp_path / "other")
    other = sb.solve(sb.load_scene(tmp_path / "other")).estimate
    for start in (replace(e, marker_corners_world=moved), replace(e, world_T_static=turned), other):
        warm = sb.solve(scene, start=start)
        assert warm.status == "converged"
        np.testing.assert_array_equal(warm.estimate.rig_frames, e.rig_frames)
        assert _kp_diff_m(scene, warm.estimate, e) < 2e-5


def test_repeated_warm_re_solves_of_an_unchanged_scene_keep_their_flags(tmp_path):
    # a click at the test's threshold (flagged while in the fit, passed while out) made the click test
    # cycle; where the cycle was cut depended on the start, so warm re-solves flipped its flag each time
    sim = simulate("small", 11, n_frames=60)
    write_scene(sim, tmp_path)
    scene = sb.load_scene(tmp_path)
    r = sb.solve(scene)
    flags = [c["line"] for c in r.flags.clicks]
    for _ in range(3):
        r = sb.solve(scene, start=r)
        assert [c["line"] for c in r.flags.clicks] == flags


def test_warm_start_reports_the_flagged_clicks_it_started_from(small):
    from stereobj_ba.recipe import load_recipe
    scene, _ = small
    bad, _ = _with_gross_click(scene)
    prev = sb.solve(bad)
    assert sb.solve(bad, start=prev).summary["warm_start"]["flagged_clicks"] == 1
    rec = load_recipe("default")
    off = replace(rec, outliers=replace(rec.outliers, enabled=False))
    assert sb.solve(bad, off, start=prev).summary["warm_start"]["flagged_clicks"] == 0


@pytest.mark.parametrize("seed", [1, 43])
def test_warm_and_cold_agree_on_a_barely_posed_object_with_a_gross_click(seed):
    # 4 clicks in one view, one of them 60 px off: the error is plain but its click cannot be told (2
    # redundant measurements). The fit leaning on it flagged it with a good click, and the fit of the
    # 2 left (the cup unposed) took both back, so the test cycled; cold, the cut left the cup unsolved,
    # warm from the full scene's solve it was solved 68 mm off, fitting the gross click (seed 1)
    sim = simulate("small", seed, SimNoise(outlier_click_fraction=0.1, swapped_symmetric_fraction=0.3),
                   n_frames=None if seed == 1 else 80, continuous_object=True)
    full = sim.scene
    scene, _ = few_clicks(full, "cup", 4, offset=[60.0, 0.0])
    cold = sb.solve(scene)
    warm = sb.solve(scene, start=sb.solve(full))
    assert "cup" in cold.summary["objects_not_solved"]
    assert set(warm.summary["objects_not_solved"]) == set(cold.summary["objects_not_solved"])
    assert "cup" not in warm.estimate.world_T_object


def _least_squares_rig():
    """The default recipe without its kernel on the rig corners: frames whose PnP against markers seeded
    far off reprojects badly are left out of a first pass and posed again (frames_reposed)."""
    from stereobj_ba.recipe import Kernel, load_recipe
    d = load_recipe("default")
    return replace(d, robust={**d.robust, "rig_corners": Kernel()})


@pytest.mark.parametrize("kernel", ["default", "none"])
def test_which_rig_frames_are_solved_does_not_depend_on_the_start(kernel):
    # markers the static cameras triangulated 13-38 mm off left 8 of 80 frames out of a least-squares cold
    # solve ("no consistent pose") that a warm re-solve from that very solve took in: frames are decided at
    # the optimum. With the default's kernel on the rig corners the corners that agree pose them at once
    sim = simulate("small", 51, SimNoise(outlier_click_fraction=0.1, swapped_symmetric_fraction=0.3),
                   n_frames=80, continuous_object=True)
    rec = _least_squares_rig() if kernel == "none" else "default"
    cold = sb.solve(sim.scene, rec)
    assert not cold.summary["frames_left_out"]
    if kernel == "none":
        assert len(cold.summary["frames_reposed"]) >= 5
    else:
        assert "frames_reposed" not in cold.summary
    assert cold.summary["warm_start"] is None                  # the caller's start, not the internal one
    warm = sb.solve(sim.scene, rec, start=cold)
    assert "frames_reposed" not in warm.summary
    np.testing.assert_array_equal(warm.estimate.rig_frames, cold.estimate.rig_frames)
    assert [c["line"] for c in warm.flags.clicks] == [c["line"] for c in cold.flags.clicks]
    assert _kp_diff_m(sim.scene, warm.estimate, cold.estimate) < 2e-5


@pytest.mark.parametrize("second", ["fails", "gains_nothing"])
def test_frames_reposed_lists_what_a_later_solve_solved_not_what_pnp_predicted(monkeypatch, second):
    # the re-pose pass seeds afresh (stale markers are re-triangulated, kept frames re-checked), so the frames
    # PnP predicted against the optimised markers need not be solved by it; and a pass that cannot be solved
    # must not fail a solve that had succeeded
    import importlib
    from stereobj_ba.errors import SolveError
    solve_mod = importlib.import_module("stereobj_ba.solve")
    sim = simulate("small", 51, SimNoise(outlier_click_fraction=0.1, swapped_symmetric_fraction=0.3),
                   n_frames=80, continuous_object=True)
    real, calls = solve_mod._solve_pass, []

    def one_pass(scene, recipe, start):
        calls.append(start)
        if len(calls) == 1:
            return real(scene, recipe, start)
        if second == "fails":
            raise SolveError("a new frame is behind a camera")
        return start                 # solved nothing new
    monkeypatch.setattr(solve_mod, "_solve_pass", one_pass)
    res = sb.solve(sim.scene, _least_squares_rig())
    assert len(calls) == 2           # the markers predicted frames, so a second pass was tried, and only one
    first = calls[1]
    assert "frames_reposed" not in res.summary and len(res.summary["frames_left_out"]) >= 5
    np.testing.assert_array_equal(res.estimate.rig_frames, first.estimate.rig_frames)
    if second == "fails":
        assert res is first
    else:                            # the pass ran: its iterations and time count
        assert res.iterations == 2 * first.iterations and "the last of 2 solves" in res.summary["reason"]
