"""The live session (iSAM2): clicks one at a time, predicted click positions and their ellipses."""
from __future__ import annotations

import json
from dataclasses import replace

import gtsam
import numpy as np
import pytest

import stereobj_ba as sb
from stereobj_ba import keys
from stereobj_ba.covariance import joint_marginal
from stereobj_ba.errors import StereoObjBAError
from stereobj_ba.frames import inv_T
from stereobj_ba.graph.build import elimination_ordering
from stereobj_ba.simulate import simulate, write_scene

VIEWS = ("left", "right")


@pytest.fixture(scope="module")
def cup(tmp_path_factory):
    """A small scene with a body of revolution (its rim keypoints and one on its axis): (scene, name, axis kp)."""
    d = tmp_path_factory.mktemp("session_cup")
    write_scene(simulate("small", 43, n_frames=60, continuous_object=True), d)
    scene = sb.load_scene(d)
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "continuous")
    obj = scene.spec.objects[name]
    on_axis = np.linalg.norm(np.cross(obj.keypoints - obj.symmetry.point, obj.symmetry.axis), axis=1) < 1e-6
    assert on_axis.sum() == 1
    return scene, name, int(np.flatnonzero(on_axis)[0])


def _split(scene, name, n_frames=1):
    """The scene without the object's last n annotated frames, and those frames' clicks."""
    a = scene.annotations
    fr = np.unique(a.frame[a.object == name])[-n_frames:]
    m = (a.object == name) & np.isin(a.frame, fr)
    return replace(scene, annotations=a.select(~m)), a.select(m)


def _add_all(s, new):
    return [s.add_click(str(new.object[i]), int(new.frame[i]), VIEWS[new.view[i]], int(new.keypoint[i]), new.uv[i])
            for i in range(len(new))]


def _kp(scene, name, T):
    kp = scene.spec.objects[name].keypoints
    return kp @ T[:3, :3].T + T[:3, 3]


def test_clicks_added_one_by_one_reach_the_batch_optimum_of_the_same_graph(small):
    scene, truth = small
    base, new = _split(scene, "bracket", 2)
    s = sb.Session(base)
    before = s.world_T_object("bracket").copy()
    out = _add_all(s, new)
    assert all(r.how == "incremental" and not r.flagged for r in out)
    assert all(r.residual_sigmas is not None and r.residual_sigmas < 5 for r in out)
    s.settle()
    # Gauss-Newton to convergence on exactly the factors iSAM2 holds
    g, est = s.isam.getFactorsUnsafe(), s.isam.calculateEstimate()
    p = gtsam.GaussNewtonParams()
    p.setRelativeErrorTol(1e-14)
    p.setLinearSolverType("SEQUENTIAL_CHOLESKY")
    p.setOrdering(elimination_ordering(est))
    opt = gtsam.GaussNewtonOptimizer(g, est, p).optimize()
    o = keys.O(list(scene.spec.objects).index("bracket"))
    T = s.world_T_object("bracket")
    assert np.abs(_kp(scene, "bracket", T) - _kp(scene, "bracket", opt.atPose3(o).matrix())).max() < 5e-6
    assert np.abs(_kp(scene, "bracket", T) - _kp(scene, "bracket", before)).max() > 2e-5      # it did move
    # and the batch solve of all the clicks agrees (its noise scales and tests may differ a little)
    full = sb.solve(scene)
    assert np.abs(_kp(scene, "bracket", T) - _kp(scene, "bracket", full.estimate.world_T_object["bracket"])).max() < 3e-5
    ev = sb.evaluate(scene, s.estimate, truth)
    assert ev["objects"]["bracket"]["keypoint_rmse_mm"] < 1.0
    # the labels are left_T_object of the session's poses
    f = int(new.frame[0])
    np.testing.assert_allclose(s.left_T_object("bracket", f),
                               inv_T(s.estimate.world_T_left[list(s.estimate.rig_frames).index(f)]) @ T, atol=1e-12)


def _numeric_prediction_cov(scene, result, report, name, frame, view):
    """J Sigma J^T by central differences of the raw projection through GTSAM's retractions."""
    oi = list(scene.spec.objects).index(name)
    O = gtsam.Pose3(result.estimate.world_T_object[name])
    X = gtsam.Pose3(result.estimate.world_T_left[list(result.estimate.rig_frames).index(frame)])
    rig = scene.spec.rig
    cam = scene.camera(rig.left if view == "left" else rig.right)
    cTl = np.eye(4) if view == "left" else inv_T(rig.left_T_right)
    kp = scene.spec.objects[name].keypoints

    def proj(Om, Xm):
        pc = (cTl @ inv_T(Xm) @ Om @ np.c_[kp, np.ones(len(kp))].T).T[:, :3]
        return cam.project(pc)
    h = 1e-7
    J = np.zeros((len(kp), 2, 12))
    for j in range(12):
        d = np.zeros(6)
        d[j % 6] = h
        if j < 6:
            up, dn = proj(O.retract(d).matrix(), X.matrix()), proj(O.retract(-d).matrix(), X.matrix())
        else:
            up, dn = proj(O.matrix(), X.retract(d).matrix()), proj(O.matrix(), X.retract(-d).matrix())
        J[:, :, j] = (up - dn) / (2 * h)
    S = joint_marginal(report, [keys.O(oi), keys.X(frame)])
    return proj(O.matrix(), X.matrix()), J @ S @ np.swapaxes(J, 1, 2)


def test_predicted_clicks_and_ellipses_are_the_projection_and_its_covariance(small):
    scene, _ = small
    r = sb.solve(scene)
    rep = sb.covariance(scene, r.estimate)
    s = sb.Session(scene, r)
    for name, frame, view in (("hammer", 7, "left"), ("twinpost", 40, "right"), ("bracket", 61, "left")):
        p = s.predict(name, frame, view)
        uv, cov = _numeric_prediction_cov(scene, r, rep, name, frame, view)
        np.testing.assert_allclose(p.uv, uv, atol=1e-6)
        # the same graph's marginals (the report adds 1 m / 1 rad priors on the objects and uses the same
        # estimated sigmas): the ellipses agree to 2 %
        np.testing.assert_allclose(p.cov, cov, rtol=0.02, atol=1e-4 * np.abs(cov).max())
        assert p.cov.shape == (len(p.keypoint), 2, 2) and np.all(np.linalg.eigvalsh(p.cov) > 0)
        assert p.visible.dtype == bool and not p.free.any()
        assert 0.5 < p.sigma_px < 2.0


def test_a_gross_click_is_flagged_before_it_moves_anything(small):
    scene, _ = small
    base, new = _split(scene, "hammer")
    s = sb.Session(base)
    T0 = s.world_T_object("hammer").copy()
    p = s.predict("hammer", int(new.frame[0]), "left")
    k = int(new.keypoint[new.view == 0][0])
    r = s.add_click("hammer", int(new.frame[0]), "left", k, p.uv[k] + [30.0, -20.0])
    assert r.flagged and r.how == "incremental" and r.residual_px > 30 and r.residual_sigmas > 10
    assert not s.click_state(r.id)["in_graph"]                           # the recipe drops flagged clicks
    np.testing.assert_allclose(s.world_T_object("hammer"), T0, atol=1e-12)
    ok = s.add_click("hammer", int(new.frame[0]), "left", (k + 1) % 5, p.uv[(k + 1) % 5] + [0.5, 0.3])
    assert not ok.flagged and s.click_state(ok.id)["in_graph"]
    full = s.resolve()                                                   # the batch solve agrees
    assert [(c["frame"], c["keypoint"]) for c in full.flags.clicks] == [(int(new.frame[0]), k)]
    assert s.click_state(r.id)["flagged"] and not s.click_state(r.id)["in_graph"]


def test_removing_a_click_undoes_it(small):
    scene, _ = small
    base, new = _split(scene, "twinpost")
    s = sb.Session(base)
    T0 = s.world_T_object("twinpost").copy()
    out = _add_all(s, new)
    assert np.abs(_kp(scene, "twinpost", s.world_T_object("twinpost")) - _kp(scene, "twinpost", T0)).max() > 1e-5
    for r in reversed(out):
        assert s.remove_click(r.id) == "incremental"
    s.settle()
    assert np.abs(_kp(scene, "twinpost", s.world_T_object("twinpost")) - _kp(scene, "twinpost", T0)).max() < 3e-6
    assert len(s.annotations) == len(base.annotations)
    with pytest.raises(StereoObjBAError, match="no click with id"):
        s.remove_click(out[0].id)
    moved = s.move_click(0, scene.annotations.uv[0] + [0.5, 0.0])
    assert moved.how == "incremental" and moved.id == len(s._clicks) - 1 and len(s.annotations) == len(base.annotations)


def test_a_session_keeps_an_outside_tools_keys_on_its_clicks(small, tmp_path):
    # the annotation tool's keys of a click line ("annotator") go back into the file the session saves,
    # a moved click's with it; a new click has none
    scene, _ = small
    base, new = _split(scene, "twinpost")
    extra = np.empty(len(base.annotations), object)
    extra[:] = [{"annotator": f"a{i}"} for i in range(len(extra))]
    s = sb.Session(replace(base, annotations=replace(base.annotations, extra=extra)))
    r = s.add_click(str(new.object[0]), int(new.frame[0]), VIEWS[new.view[0]], int(new.keypoint[0]), new.uv[0])
    m = s.move_click(3, base.annotations.uv[3] + [0.4, 0.0])
    sb.save_annotations(s.annotations, tmp_path / "a.jsonl")
    got = [json.loads(x).get("annotator") for x in (tmp_path / "a.jsonl").read_text().splitlines()]
    ids = s.click_ids()
    assert got[ids.index(m.id)] == "a3" and got[ids.index(r.id)] is None
    assert sorted(g for g in got if g) == sorted(f"a{i}" for i in range(len(extra)))


def test_an_object_is_placed_by_a_solve_once_it_has_enough_clicks(small):
    scene, _ = small
    a = scene.annotations
    s = sb.Session(replace(scene, annotations=a.select(a.object != "hammer")))
    assert s.world_T_object("hammer") is None
    with pytest.raises(StereoObjBAError, match="not placed yet"):
        s.predict("hammer", 3, "left")
    h = a.select(a.object == "hammer")
    hows = [r.how for r in _add_all(s, h.select(h.frame <= np.unique(h.frame)[1]))]
    # no solve is tried before the clicks could place it (4 keypoints in one view, or 3 in two views), then
    # one places it, then one factor each
    w = hows.index("re-solved")
    assert w >= 2 and set(hows[:w]) == {"waiting"}, hows
    first = hows.index("incremental")
    assert first == w + 1 and set(hows[first:]) == {"incremental"}, hows
    assert s.world_T_object("hammer") is not None
    # click ids and what they hold survive a solve
    states = [s.click_state(i) for i in range(len(s._clicks))]
    s.resolve()
    for i, st in enumerate(states):
        now = s.click_state(i)
        assert {k: v for k, v in now.items() if k != "in_graph"} == {k: v for k, v in st.items() if k != "in_graph"}
        assert now["in_graph"]


def test_bad_clicks_are_refused_with_a_reason(small):
    scene, _ = small
    s = sb.Session(scene)
    a = scene.annotations
    with pytest.raises(StereoObjBAError, match="unknown object"):
        s.add_click("anvil", 3, "left", 0, [10.0, 10.0])
    with pytest.raises(StereoObjBAError, match="keypoints 0"):
        s.add_click("hammer", 3, "left", 99, [10.0, 10.0])
    with pytest.raises(StereoObjBAError, match="view"):
        s.add_click("hammer", 3, "middle", 0, [10.0, 10.0])
    with pytest.raises(StereoObjBAError, match="not a pixel"):
        s.add_click("hammer", 3, "left", 0, [np.nan, 10.0])
    with pytest.raises(StereoObjBAError, match="already clicked"):
        s.add_click(str(a.object[0]), int(a.frame[0]), VIEWS[a.view[0]], int(a.keypoint[0]), a.uv[0])
    with pytest.raises(StereoObjBAError, match="frame number in"):
        s.add_click("hammer", -3, "left", 0, [10.0, 10.0])
    with pytest.raises(StereoObjBAError, match="sigma_px must be within"):
        s.add_click("hammer", 3, "left", 0, [10.0, 10.0], sigma_px=1e-6)
    r = s.add_click("hammer", 10_000, "left", 0, [10.0, 10.0])       # a frame no solve has posed: it waits
    assert r.how == "waiting" and not s.click_state(r.id)["in_graph"] and "not a rig frame" in r.why


def test_a_continuous_objects_new_frame_is_added_incrementally(cup):
    scene, name, _ = cup
    base, new = _split(scene, name)
    s = sb.Session(base)
    f = int(new.frame[0])
    p = s.predict(name, f, "left")
    assert p.free.any()                                  # its rim keypoints: anywhere around the axis
    r = _add_all(s, new)
    # the first click fits the frame's phase (its test: the distance from the keypoint's orbit)
    assert all(x.how == "incremental" for x in r) and not any(x.flagged for x in r), r
    assert not s.predict(name, f, "left").free.any()    # the frame has its phase now
    s.settle(3)
    full = sb.solve(scene)
    oi = list(scene.spec.objects).index(name)
    Q = s.isam.calculateEstimatePose3(keys.Q(oi, f)).matrix()
    Qb = full.values.atPose3(keys.Q(oi, f)).matrix()
    # the frame's pose (its phase included) is the batch solve's of the same clicks
    assert np.max(np.abs(_kp(scene, name, Q) - _kp(scene, name, Qb))) < 20e-6
    assert np.max(np.abs(_kp(scene, name, s.world_T_object(name)) - _kp(scene, name, full.estimate.world_T_object[name]))) < 20e-6


def test_a_new_frames_first_click_off_the_keypoints_orbit_is_flagged(cup):
    scene, name, _ = cup
    base, new = _split(scene, name)
    s = sb.Session(base)
    p = s.predict(name, int(new.frame[0]), "left")
    i = next(i for i in range(len(new)) if new.view[i] == 0 and p.free[new.keypoint[i]])
    good = s.add_click(name, int(new.frame[i]), "left", int(new.keypoint[i]), new.uv[i])
    assert good.how == "incremental" and not good.flagged and good.residual_sigmas < 3
    s.remove_click(good.id)
    s2 = sb.Session(base)
    # 40 px off: no phase puts the keypoint there
    bad = s2.add_click(name, int(new.frame[i]), "left", int(new.keypoint[i]),
                       new.uv[i] + 40.0 * _orbit_normal(s2, name, new, i))
    assert bad.flagged, bad


def test_a_new_frames_click_on_the_axis_waits_for_one_that_fixes_its_phase(cup):
    scene, name, axis_kp = cup
    F, base, new = _axis_frame(scene, name, axis_kp)        # clicked on the axis first
    order = np.argsort(new.keypoint != axis_kp, kind="stable")
    s = sb.Session(base)
    n_axis = int(np.sum(new.keypoint == axis_kp))
    add = [lambda i=i: s.add_click(name, F, VIEWS[new.view[i]], int(new.keypoint[i]), new.uv[i]) for i in order]
    out = [f() for f in add[:n_axis]]
    assert all(r.how == "waiting" and "axis" in r.why for r in out)
    assert s.predict(name, F, "left").free.sum() == len(s.scene.spec.objects[name].keypoints) - 1
    out += [f() for f in add[n_axis:]]
    assert all(r.how == "incremental" and not r.flagged for r in out[n_axis:]), out
    assert not s.predict(name, F, "left").free.any()
    assert all(s.click_state(r.id)["in_graph"] for r in out)          # the waiting ones went in with the frame
    s.settle(3)
    full = sb.solve(scene)
    oi = list(scene.spec.objects).index(name)
    Q = s.isam.calculateEstimatePose3(keys.Q(oi, F)).matrix()
    assert np.max(np.abs(_kp(scene, name, Q) - _kp(scene, name, full.values.atPose3(keys.Q(oi, F)).matrix()))) < 20e-6


def test_a_frame_posed_only_on_the_axis_is_re_solved_when_clicked_off_it(cup):
    scene, name, axis_kp = cup
    a = scene.annotations
    F = int(np.max(a.frame[(a.object == name) & (a.keypoint == axis_kp)]))
    off = (a.object == name) & (a.frame == F) & (a.keypoint != axis_kp)
    base, new = replace(scene, annotations=a.select(~off)), a.select(off)
    s = sb.Session(base)                  # the solve posed frame F from its click(s) on the axis only
    oi = list(scene.spec.objects).index(name)
    assert s.isam.valueExists(keys.Q(oi, F)) and s.predict(name, F, "left").free.any()
    out = _add_all(s, new)
    assert out[0].how == "re-solved" and all(r.how == "incremental" for r in out[1:])
    assert not any(r.flagged for r in out) and not s.result.flags.clicks
    full = sb.solve(scene)
    Q = s.isam.calculateEstimatePose3(keys.Q(oi, F)).matrix()
    assert np.max(np.abs(_kp(scene, name, Q) - _kp(scene, name, full.values.atPose3(keys.Q(oi, F)).matrix()))) < 20e-6


def _frame_clicks(scene, name, F):
    a = scene.annotations
    m = (a.object == name) & (a.frame == F)
    return replace(scene, annotations=a.select(~m)), a.select(m)


def _axis_frame(scene, name, axis_kp):
    """The last frame with a click on the axis, the scene without that frame's clicks, and those clicks."""
    a = scene.annotations
    F = int(np.max(a.frame[(a.object == name) & (a.keypoint == axis_kp)]))
    return (F, *_frame_clicks(scene, name, F))


def test_a_keypoint_by_the_axis_does_not_pose_a_new_frame(cup):
    # a keypoint 0.5 mm off the axis has next to no lever on the phase: its click must not pose the frame
    # (at an all but arbitrary phase, against which the rim clicks after it were flagged)
    scene, name, axis_kp = cup
    obj = scene.spec.objects[name]
    kp = obj.keypoints.copy()
    kp[axis_kp, 0] += 5e-4
    objects = {**scene.spec.objects, name: replace(obj, keypoints=kp)}
    scene = replace(scene, spec=replace(scene.spec, objects=objects))
    F, base, new = _axis_frame(scene, name, axis_kp)
    order = np.argsort(new.keypoint != axis_kp, kind="stable")
    s = sb.Session(base)
    out = [s.add_click(name, F, VIEWS[new.view[i]], int(new.keypoint[i]), new.uv[i]) for i in order]
    n_axis = int(np.sum(new.keypoint == axis_kp))
    assert all(r.how == "waiting" for r in out[:n_axis])
    assert all(r.how == "incremental" for r in out[n_axis:]) and not any(r.flagged for r in out), out


@pytest.mark.parametrize("action", ["dropped", "downweighted"])
def test_a_flagged_first_click_does_not_pose_a_new_frame(cup, action):
    from stereobj_ba.recipe import load_recipe
    scene, name, axis_kp = cup
    rec = load_recipe("default")
    rec = replace(rec, outliers=replace(rec.outliers, action=action))
    F = int(np.unique(scene.annotations.frame[scene.annotations.object == name])[-1])
    base, new = _frame_clicks(scene, name, F)
    rim = [i for i in range(len(new)) if new.keypoint[i] != axis_kp]
    s = sb.Session(base, recipe=rec)
    i0 = rim[0]
    bad = s.add_click(name, F, VIEWS[new.view[i0]], int(new.keypoint[i0]), new.uv[i0] + [60.0, 60.0])
    assert bad.flagged and not s.click_state(bad.id)["in_graph"]
    assert s.predict(name, F, "left").free.any()             # the frame is still unposed
    out = [s.add_click(name, F, VIEWS[new.view[i]], int(new.keypoint[i]), new.uv[i]) for i in rim[1:]]
    assert all(r.how == "incremental" and not r.flagged for r in out), out
    st = s.click_state(bad.id)                                # tested again against the posed frame
    assert st["flagged"] and st["in_graph"] == (action == "downweighted")
    for r in out:
        s.remove_click(r.id)
    # a downweighted click counts for the phase as little as it weighs: alone it does not fix it
    assert s.predict(name, F, "left").free.any()


def test_a_waiting_click_tested_when_its_frame_is_posed_reports_its_flag(cup):
    scene, name, axis_kp = cup
    F, base, new = _axis_frame(scene, name, axis_kp)
    j = next(i for i in range(len(new)) if new.keypoint[i] == axis_kp)
    s = sb.Session(base)
    w = s.add_click(name, F, VIEWS[new.view[j]], axis_kp, new.uv[j] + [50.0, -50.0])      # 70 px off, on the axis
    assert w.how == "waiting" and not w.flagged
    i = next(i for i in range(len(new)) if new.keypoint[i] != axis_kp)
    r = s.add_click(name, F, VIEWS[new.view[i]], int(new.keypoint[i]), new.uv[i])
    assert r.how == "incremental" and not r.flagged and r.changed == (w.id,)
    assert s.click_state(w.id)["flagged"]


def test_a_flush_that_re_solves_reports_the_flags_it_changed(cup):
    # a waiting click on the axis (70 px off) and two waiting flagged rim clicks; the good rim click that
    # poses the frame flags the axis click too: half the frame flagged, so it re-solves, and the axis
    # click's new flag is reported
    scene, name, axis_kp = cup
    F, base, new = _axis_frame(scene, name, axis_kp)
    j = next(i for i in range(len(new)) if new.keypoint[i] == axis_kp)
    rim = [i for i in range(len(new)) if new.keypoint[i] != axis_kp]
    s = sb.Session(base)
    w = s.add_click(name, F, VIEWS[new.view[j]], axis_kp, new.uv[j] + [50.0, -50.0])
    bad = [s.add_click(name, F, VIEWS[new.view[i]], int(new.keypoint[i]), new.uv[i] + [60.0, 60.0]) for i in rim[:2]]
    assert w.how == "waiting" and all(b.flagged for b in bad)
    r = s.add_click(name, F, VIEWS[new.view[rim[2]]], int(new.keypoint[rim[2]]), new.uv[rim[2]])
    assert r.how == "re-solved" and w.id in r.changed and s.click_state(w.id)["flagged"]
    assert not any(b.id in r.changed for b in bad)          # flagged before and after


def _look_at(eye, target, up):
    """world_T_cam of a camera at eye looking at target (its y axis away from up)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.c_[x, np.cross(z, x), z], eye
    return T


@pytest.mark.parametrize("elevation_deg, rival", [(0.0, True), (0.5, True), (5.0, False), (30.0, False)])
def test_one_click_on_a_rim_seen_edge_on_fits_two_phases(cup, elevation_deg, rival):
    # seen from its own plane a rim's near and far sides project to the same pixels: one click cannot
    # tell the two phases apart, and fit_phase says so; from a few degrees above the rim it can
    from stereobj_ba.initialize import fit_phase, points_about_axis, project_ideal
    scene, name, _ = cup
    obj = scene.spec.objects[name]
    K = scene.camera(scene.spec.rig.left).K
    a = obj.symmetry.axis / np.linalg.norm(obj.symmetry.axis)
    side = np.cross(a, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    e = np.radians(elevation_deg)
    for kp in range(len(obj.keypoints)):
        v = obj.keypoints[kp] - obj.symmetry.point
        if np.linalg.norm(np.cross(v, a)) < 0.02:         # the rims only (not the axis, nor the handle)
            continue
        centre = obj.symmetry.point + (v @ a) * a
        cTw = inv_T(_look_at(centre + 0.5 * (np.cos(e) * side + np.sin(e) * a), centre, a))
        # clicks where the rim's near and far sides do not meet: not near the ends of its edge-on line
        ph = np.radians(np.arange(0.0, 360.0, 7.0))
        ring = points_about_axis(obj, obj.keypoints[[kp]], ph)[:, 0] - centre
        toward = np.abs(ring @ side) / np.linalg.norm(ring, axis=1)
        for phi in ph[toward > 0.5][::5]:
            p = points_about_axis(obj, obj.keypoints[[kp]], np.array([phi]))[0]
            uv, _ = project_ideal(p @ cTw[:3, :3].T + cTw[:3, 3], K[None])
            got, other = fit_phase(obj, np.eye(4), cTw[None], K[None], np.array([kp]), uv, np.eye(2)[None],
                                   rival_chi2=3.84)
            assert (other is not None) == rival, (kp, phi, other)
            fits = [np.angle(np.exp(1j * (x - phi))) for x in (got, other) if x is not None]
            assert min(abs(d) for d in fits) < np.radians(1.5)            # the truth is one of them


def test_a_new_frames_click_that_fits_two_phases_waits_and_is_fitted_with_the_next(cup, monkeypatch):
    # the session side of the test above: a first rim click with a rival phase does not pose the frame;
    # the next rim click's phase is fitted with it, poses the frame, and the waiting click goes in
    from stereobj_ba import session as session_mod
    scene, name, axis_kp = cup
    F = int(np.unique(scene.annotations.frame[scene.annotations.object == name])[-1])
    base, new = _frame_clicks(scene, name, F)
    rim = [i for i in range(len(new)) if new.keypoint[i] != axis_kp]
    s = sb.Session(base)
    calls = []
    real = session_mod.fit_phase

    def first_has_a_rival(*args, **kw):
        phase, rival = real(*args, **kw)
        calls.append(len(args[4]))                            # how many clicks the phase was fitted to
        return phase, (phase + np.pi if len(calls) == 1 else rival)

    monkeypatch.setattr(session_mod, "fit_phase", first_has_a_rival)
    i0 = rim[0]
    w = s.add_click(name, F, VIEWS[new.view[i0]], int(new.keypoint[i0]), new.uv[i0])
    assert w.how == "waiting" and "two phases" in w.why and not w.flagged
    assert s.predict(name, F, "left").free.any()              # not posed
    out = [s.add_click(name, F, VIEWS[new.view[i]], int(new.keypoint[i]), new.uv[i]) for i in rim[1:]]
    assert calls[:2] == [1, 2]                                # the second fit took the waiting click too
    assert all(r.how == "incremental" and not r.flagged for r in out), out
    assert s.click_state(w.id)["in_graph"] and not s.click_state(w.id)["flagged"]
    monkeypatch.undo()
    s.settle(3)
    oi = list(scene.spec.objects).index(name)
    full = sb.solve(replace(scene, annotations=s.annotations))
    Q = s.isam.calculateEstimatePose3(keys.Q(oi, F)).matrix()
    assert np.max(np.abs(_kp(scene, name, Q) - _kp(scene, name, full.values.atPose3(keys.Q(oi, F)).matrix()))) < 20e-6


def _orbit_normal(s, name, new, i):
    """The image direction across keypoint i's orbit about the axis at its click (unit, raw px)."""
    f, k = int(new.frame[i]), int(new.keypoint[i])
    oi = list(s.scene.spec.objects).index(name)
    from stereobj_ba.initialize import points_about_axis
    obj = s.scene.spec.objects[name]
    T = s.world_T_object(name)
    Tl = s.isam.calculateEstimatePose3(keys.X(f)).matrix()
    ph = np.radians(np.arange(-180.0, 180.0, 0.5))
    w = points_about_axis(obj, obj.keypoints[[k]], ph)[:, 0] @ T[:3, :3].T + T[:3, 3]
    uv = s.scene.camera(s.scene.spec.rig.left).project(w @ inv_T(Tl)[:3, :3].T + inv_T(Tl)[:3, 3])
    j = int(np.argmin(np.linalg.norm(uv - new.uv[i], axis=1)))
    t = uv[(j + 1) % len(uv)] - uv[j - 1]
    assert oi >= 0
    return np.array([-t[1], t[0]]) / np.linalg.norm(t)


def test_the_session_needs_a_joint_solve(small):
    scene, _ = small
    with pytest.raises(StereoObjBAError, match="joint solve"):
        sb.Session(scene, sb.solve(scene, "sequential"))


def test_the_predictive_test_judges_with_the_batch_tests_click_scale(small):
    # with the recipe's click sigma twice the true one and no noise estimation, the solve's sigma scale is
    # 1 but the batch test's robust scale is ~0.5: the session must judge new clicks with the latter too
    from stereobj_ba.recipe import load_recipe
    scene, _ = small
    rec = load_recipe("default")
    wide = replace(rec, noise=replace(rec.noise, click_px=2.0, estimate=False))
    tight = replace(rec, noise=replace(rec.noise, click_px=0.5, estimate=False))
    base, new = _split(scene, "bracket", 2)
    for recipe in (wide, tight):
        full = sb.solve(scene, recipe)
        batch = sum(1 for c in full.flags.clicks if c["object"] == "bracket" and c["frame"] in set(new.frame.tolist()))
        s = sb.Session(base, recipe=recipe)
        out = _add_all(s, new)
        assert sum(r.flagged for r in out) <= batch + 1, (recipe.noise.click_px, [r.residual_sigmas for r in out])
        assert max(r.residual_sigmas for r in out) < 6


def test_a_relabelled_frame_re_clicked_is_read_as_clicked(small):
    # the solve read a swapped frame of the symmetric object with a permutation; once the annotator
    # removes that frame's clicks and clicks it again (correctly), the permutation no longer applies
    from stereobj_ba.robust import permutations
    scene, _ = small
    a = scene.annotations
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "discrete")
    F = int(np.unique(a.frame[a.object == name])[2])
    m = (a.object == name) & (a.frame == F)
    kp = a.keypoint.copy()
    kp[m] = np.argsort(permutations(scene.spec.objects[name])[1])[kp[m]]
    s = sb.Session(replace(scene, annotations=replace(a, keypoint=kp)))
    assert (name, F) in s._relabels
    for i in np.flatnonzero(m):
        s.remove_click(int(i))
    out = [s.add_click(name, F, VIEWS[a.view[i]], int(a.keypoint[i]), a.uv[i]) for i in np.flatnonzero(m)]
    assert not any(r.flagged for r in out) and all(r.how == "incremental" for r in out)
    assert not s.resolve().flags.relabels


def test_a_continuous_objects_frame_without_clicks_is_free_again(cup):
    scene, name, _ = cup
    a = scene.annotations
    F = int(np.unique(a.frame[a.object == name])[0])
    s = sb.Session(scene)
    assert not s.predict(name, F, "left").free.any()
    for i in np.flatnonzero((a.object == name) & (a.frame == F)):
        s.remove_click(int(i))
    assert s.predict(name, F, "left").free.any()


def test_a_click_whose_solve_fails_is_not_kept(small, monkeypatch):
    scene, _ = small
    a = scene.annotations
    s = sb.Session(replace(scene, annotations=a.select(a.object != "hammer")))
    h = a.select(a.object == "hammer")
    n = len(s.annotations)

    def broken(*args, **kw):
        raise sb.SolveError("a solve that fails")
    monkeypatch.setattr(s, "resolve", broken)
    kept = 0
    for i in range(len(h)):
        try:
            r = s.add_click("hammer", int(h.frame[i]), VIEWS[h.view[i]], int(h.keypoint[i]), h.uv[i])
        except sb.SolveError:
            break
        assert r.how == "waiting"
        kept += 1
    else:
        raise AssertionError("no click asked for a solve")
    assert kept >= 2 and len(s.annotations) == n + kept        # the click whose solve failed is not kept


def test_a_session_solution_is_fresh_only_for_the_clicks_it_was_solved_from(tmp_path):
    import shutil

    from click.testing import CliRunner

    from stereobj_ba.cli import main
    from pathlib import Path
    src = Path(__file__).resolve().parents[1] / "data_samples" / "small"
    shutil.copytree(src, tmp_path / "s", ignore=shutil.ignore_patterns("solution"))
    scene = sb.load_scene(tmp_path / "s")
    s = sb.Session(scene)
    p = s.predict("hammer", 40, "left")
    s.add_click("hammer", 40, "left", 3, p.uv[3] + [0.4, 0.2])
    sb.write_solution(s.resolve(), tmp_path / "s" / "solution")
    r = CliRunner().invoke(main, ["covariance", str(tmp_path / "s")])
    assert r.exit_code == 2 and "made from other inputs" in r.output, r.output      # the file lacks the click
    sb.save_annotations(s.annotations, tmp_path / "s" / "annotations.jsonl")
    r = CliRunner().invoke(main, ["covariance", str(tmp_path / "s")])
    assert r.exit_code == 0, r.output


def _truth_uv(scene, truth, name, frame, view):
    rig = scene.spec.rig
    cam = scene.camera(rig.left if view == "left" else rig.right)
    i = int(np.searchsorted(truth.rig_frames, frame))
    Tc = truth.world_T_left[i] @ (np.eye(4) if view == "left" else rig.left_T_right)
    kp = scene.spec.objects[name].keypoints
    pc = (inv_T(Tc) @ truth.world_T_object[name] @ np.c_[kp, np.ones(len(kp))].T).T[:, :3]
    return cam.project(pc), pc[:, 2] > 0


def _bracket_from_nothing(small, frame_index: int, n: int, off: dict):
    """A session without the bracket's clicks, then n clicks of it in one annotated frame's left view (truth +
    0.7 px noise, click j moved by off[j] px): (session, results, a function of its keypoint error vs the truth)."""
    scene, truth = small
    a = scene.annotations
    s = sb.Session(replace(scene, annotations=a.select(a.object != "bracket")))
    f = int(np.unique(a.frame[a.object == "bracket"])[frame_index])
    uv, front = _truth_uv(scene, truth, "bracket", f, "left")
    rng = np.random.default_rng(0)
    out = [s.add_click("bracket", f, "left", int(k), uv[k] + rng.normal(0, 0.7, 2) + off.get(j, 0.0))
           for j, k in enumerate(np.flatnonzero(front)[:n])]

    def err():
        T = s.world_T_object("bracket")
        return np.abs(_kp(scene, "bracket", T) - _kp(scene, "bracket", truth.world_T_object["bracket"])).max()
    return s, out, err


def test_an_object_placed_from_nothing_survives_a_mistake_among_its_first_clicks(small):
    # 4 clicks in one view would place it, but the second is 30 px off: the solve drops it, and 3 clicks
    # cannot pose the object, so it stays unplaced (it was placed wrong before, and the good clicks after
    # the mistake were flagged until the session doubted the pose); the 5th click places it, right, and
    # only the mistake is ever flagged
    s, out, err = _bracket_from_nothing(small, 2, 9, {1: np.array([30.0, 0.0])})
    assert all(r.how == "waiting" and "not placed yet" in r.why for r in out[:3])
    assert [r.how for r in out[3:5]] == ["re-solved", "re-solved"]           # not posed by 3, then placed
    assert all(r.how == "incremental" for r in out[5:])
    assert not any(r.flagged for j, r in enumerate(out) if j != 1)           # no good click flagged
    s.resolve()
    assert [i for i in s.click_ids() if s.click_state(i)["flagged"]] == [out[1].id]
    assert err() < 0.02


def test_an_object_placed_from_4_clicks_in_one_view_takes_qr_where_cholesky_loses_a_pivot(small):
    # such a graph crashed the session for good (Cholesky's indeterminate system): iSAM2 now falls back to
    # QR, and the clicks after it go in one by one
    s, out, err = _bracket_from_nothing(small, 0, 6, {})
    assert [r.how for r in out[:4]] == ["waiting"] * 3 + ["re-solved"] and s._factorization == "QR"
    assert all(r.how == "incremental" and not r.flagged for r in out[4:])
    assert err() < 0.02


def test_a_symmetric_frame_clicked_in_its_twins_labels_is_relabelled(small):
    from stereobj_ba.robust import permutations
    scene, truth = small
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "discrete")
    base, new = _split(scene, name)
    f = int(new.frame[0])
    perm = permutations(scene.spec.objects[name])[1]
    s = sb.Session(base)
    uv, front = _truth_uv(scene, truth, name, f, "left")
    out = [s.add_click(name, f, "left", int(np.argsort(perm)[k]), uv[k] + [0.3, -0.2]) for k in np.flatnonzero(front)]
    hows = [r.how for r in out]
    assert "re-solved" in hows and all(h == "incremental" for h in hows[hows.index("re-solved") + 1:])
    assert not any(r.flagged for r in out[hows.index("re-solved"):])
    p = s.predict(name, f, "left")
    assert p.permutation is not None
    k0 = int(np.flatnonzero(front)[0])                      # predict speaks the frame's labels, as add_click
    np.testing.assert_allclose(p.uv[np.argsort(perm)[k0]], uv[k0], atol=3.0)


def test_a_session_refuses_a_result_of_other_clicks_and_moves_all_or_nothing(small):
    scene, _ = small
    a = scene.annotations
    other = sb.solve(replace(scene, annotations=a.select(np.arange(len(a)) >= 5)))
    with pytest.raises(StereoObjBAError, match="not of this scene's clicks"):
        sb.Session(scene, other)
    s = sb.Session(scene)
    n = len(s.annotations)
    with pytest.raises(StereoObjBAError, match="not a pixel"):
        s.move_click(3, [np.nan, 1.0])
    assert len(s.annotations) == n and s.click_state(3)["in_graph"]
    with pytest.raises(StereoObjBAError, match="integer"):
        s.predict("hammer", 19.7, "left")
    assert s.click_ids() == list(range(n))


def test_every_bad_argument_is_a_stereobj_ba_error_and_changes_nothing(small):
    # a GUI catches StereoObjBAError: no other exception for a bad argument, and the clicks stay savable
    scene, _ = small
    s = sb.Session(scene)
    before = s.annotations
    f = int(scene.annotations.frame[0])
    calls = [
        lambda: s.add_click("hammer", 2 ** 64, "left", 3, [10.0, 10.0]),      # a frame no int64 holds
        lambda: s.add_click("hammer", 10_000_000, "left", 3, [10.0, 10.0]),   # past the graph's keys
        lambda: s.add_click("hammer", f, "left", 3, (1.0, 2.0, 3.0)),
        lambda: s.add_click("hammer", f, "left", 3, 5.0),
        lambda: s.add_click("hammer", f, "left", 3, None),
        lambda: s.add_click("hammer", f, "left", 3, "ab"),
        lambda: s.add_click("hammer", f, "left", 3, {"u": 1, "v": 2}),
        lambda: s.add_click("hammer", f, "left", 3, [1 + 2j, 3.0]),
        lambda: s.add_click("hammer", f, "left", 3, [10.0, 10.0], sigma_px="1"),
        lambda: s.add_click("hammer", f, "left", 3, [10.0, 10.0], sigma_px=True),
        lambda: s.add_click(["hammer"], f, "left", 3, [10.0, 10.0]),
        lambda: s.add_click("hammer", f, ["left"], 3, [10.0, 10.0]),
        lambda: s.remove_click("x"),
        lambda: s.remove_click(None),
        lambda: s.remove_click(1.7),                    # not click 1
        lambda: s.move_click(0, (1.0, 2.0, 3.0)),
        lambda: s.settle("a"),
        lambda: s.settle(-1),
    ]
    for i, call in enumerate(calls):
        with pytest.raises(StereoObjBAError):
            call()
        assert s.annotations == before, i
    sb.save_annotations(s.annotations, scene.root.parent / "annotations_after_bad_calls.jsonl")


def _twin_labelled(scene, n_frames=3):
    """The scene with the symmetric object's first n annotated frames clicked in its twin's labels."""
    from stereobj_ba.robust import permutations
    a = scene.annotations
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "discrete")
    kp = a.keypoint.copy()
    perm = permutations(scene.spec.objects[name])[1]
    for F in np.unique(a.frame[a.object == name])[:n_frames]:
        m = (a.object == name) & (a.frame == F)
        kp[m] = np.argsort(perm)[kp[m]]
    return replace(scene, annotations=replace(a, keypoint=kp)), name


def test_the_test_scale_reads_relabelled_frames_as_the_solve_did(small):
    """The solve's measurements hold its relabels already: the session's test scale is the batch test's,
    not one with relabelled frames read back in their twin's labels (as gross errors)."""
    from stereobj_ba.robust import click_outliers
    scene, _ = small
    sc, name = _twin_labelled(scene)
    s = sb.Session(sc)
    r = s.result
    assert len({d["frame"] for d in r.flags.relabels if d["object"] == name}) == 3
    ck = r.measurements.clicks
    rows = np.flatnonzero(np.isin(ck.frame, r.estimate.rig_frames))
    w = np.where(np.isin(ck.line[rows], [int(d["line"]) for d in r.flags.clicks]), 0.0, 1.0)
    _, _, batch = click_outliers(sc, r.estimate, ck, rows, r.recipe.outliers.confidence, weight=w,
                                 objects_free=r.recipe.free.objects)
    assert s._test_scale == pytest.approx(batch, rel=1e-9) and s._test_scale < 1.1


def _failing_solve(monkeypatch):
    import importlib
    session_mod = importlib.import_module("stereobj_ba.session")

    def failing(*args, **kw):
        raise sb.SolveError("a solve that fails")
    monkeypatch.setattr(session_mod, "solve", failing)


def test_a_click_whose_solve_fails_takes_its_factors_out_again(small, monkeypatch):
    """Gross clicks that went in as factors (downweighted) until the session doubts the pose and
    re-solves: if that solve fails, the click is not kept and neither is its factor."""
    from stereobj_ba.recipe import load_recipe
    scene, _ = small
    rec = load_recipe("default")
    rec = replace(rec, outliers=replace(rec.outliers, action="downweighted"))
    base, new = _split(scene, "hammer")
    s = sb.Session(base, recipe=rec)
    F = int(new.frame[0])
    p = s.predict("hammer", F, "left")
    ks = [int(k) for k in new.keypoint[new.view == 0]][:3]
    for k in ks[:2]:
        r = s.add_click("hammer", F, "left", k, p.uv[k] + [40.0, 25.0])
        assert r.how == "incremental" and r.flagged and s.click_state(r.id)["in_graph"]
    n_factors = sum(1 for i in range(s.isam.getFactorsUnsafe().size()) if s.isam.getFactorsUnsafe().exists(i))
    ids = s.click_ids()
    _failing_solve(monkeypatch)
    with pytest.raises(sb.SolveError):
        s.add_click("hammer", F, "left", ks[2], p.uv[ks[2]] + [40.0, 25.0])
    g = s.isam.getFactorsUnsafe()
    assert sum(1 for i in range(g.size()) if g.exists(i)) == n_factors
    assert s.click_ids() == ids and all(s.click_state(i)["in_graph"] for i in ids[-2:])


def test_a_move_whose_add_fails_leaves_the_click_as_it_was(cup, monkeypatch):
    """move_click is all or nothing: a continuous object's frame whose only phase-fixing click is moved
    needs a solve; if it fails, the click is back in the graph, same id, same pose."""
    scene, name, axis_kp = cup
    a = scene.annotations
    F = int(np.unique(a.frame[a.object == name])[0])
    m = (a.object == name) & (a.frame == F)
    keep = ~m | (a.keypoint == axis_kp) | (np.arange(len(a)) == np.flatnonzero(m & (a.keypoint != axis_kp))[0])
    sc = replace(scene, annotations=replace(a.select(keep), line=np.arange(1, int(keep.sum()) + 1)))
    s = sb.Session(sc)
    b = sc.annotations
    cid = int(np.flatnonzero((b.object == name) & (b.frame == F) & (b.keypoint != axis_kp))[0])
    assert s.click_state(cid)["in_graph"]
    T = s.world_T_object(name).copy()
    ids = s.click_ids()
    _failing_solve(monkeypatch)
    with pytest.raises(sb.SolveError):
        s.move_click(cid, np.asarray(b.uv[cid]) + [0.3, -0.2])
    assert s.click_ids() == ids and s.click_state(cid)["in_graph"]
    assert s.click_state(cid)["uv"] == b.uv[cid].tolist()
    s.settle(3)                            # the same graph as before: the same optimum
    np.testing.assert_allclose(s.world_T_object(name), T, atol=1e-6)


def test_a_body_of_revolution_waits_until_one_frame_can_pose_it(cup):
    """Its frames each have a phase of their own, so clicks spread over frames (2 a frame) cannot place
    it: they wait, with no solve, as the batch solve's rule says."""
    scene, name, axis_kp = cup
    a = scene.annotations
    s = sb.Session(replace(scene, annotations=replace(a.select(a.object != name),
                                                      line=np.arange(1, int(np.sum(a.object != name)) + 1))))
    c = a.select(a.object == name)
    out = []
    for F in np.unique(c.frame)[:6]:
        for i in np.flatnonzero((c.frame == F) & (c.view == 0))[:2]:
            out.append(s.add_click(name, int(F), "left", int(c.keypoint[i]), c.uv[i]))
    assert len(out) >= 10 and all(r.how == "waiting" for r in out), [r.how for r in out]
    assert "3 in both views of one" in out[-1].why and s.world_T_object(name) is None


def test_removing_clicks_below_the_placement_rule_takes_the_object_out_as_a_solve_would(small):
    """Down to 3 clicks in one view an object's pose is ambiguous (P3P): the batch solve does not place
    it, and neither does the session (it re-solves), though iSAM2 alone would keep the stale pose."""
    scene, _ = small
    a = scene.annotations
    F = int(np.unique(a.frame[a.object == "hammer"])[0])
    keep = (a.object != "hammer") | ((a.frame == F) & (a.view == 0))
    sc = replace(scene, annotations=replace(a.select(keep), line=np.arange(1, int(keep.sum()) + 1)))
    s = sb.Session(sc)
    ids = [i for i in s.click_ids() if s.click_state(i)["object"] == "hammer"]
    assert len(ids) >= 5 and s.world_T_object("hammer") is not None
    hows = [s.remove_click(i) for i in ids[:len(ids) - 3]]
    assert hows[:-1] == ["incremental"] * (len(hows) - 1) and hows[-1] == "re-solved"
    assert s.world_T_object("hammer") is None
    assert "hammer" not in sb.solve(replace(sc, annotations=s.annotations)).estimate.world_T_object
    with pytest.raises(StereoObjBAError, match="not placed"):
        s.predict("hammer", F, "left")


def test_left_t_object_and_predict_refuse_what_is_not_a_frame(small, monkeypatch):
    import importlib
    scene, _ = small
    s = sb.Session(scene)
    for bad in (None, "40", 40.7, [40], True):
        with pytest.raises(StereoObjBAError, match="integer"):
            s.left_T_object("hammer", bad)
    F = int(s.result.estimate.rig_frames[3])
    # iSAM2 refusing a joint marginal: one line naming the variable, not a RuntimeError
    session_mod = importlib.import_module("stereobj_ba.session")

    def refuses(bt, ks, dims):
        raise RuntimeError(f"Indeterminant linear system detected while working near variable {keys.X(F)} "
                           f"(Symbol: x{F}).")
    monkeypatch.setattr(session_mod, "_joint", refuses)
    with pytest.raises(StereoObjBAError, match=f"rig frame {F}"):
        s.predict("hammer", F, "left")


def test_the_removal_rule_reads_relabelled_frames_in_the_solves_labels():
    """A symmetric object's two frames, one clicked in its twin's labels (keypoints 4-7 read as 0-3):
    the rule after a removal counts each click as the solve reads it, so it re-solves where the batch
    solve of the same clicks would not place the object."""
    from pathlib import Path
    scene = sb.load_scene(Path(__file__).resolve().parent.parent / "data_samples" / "small")
    a = scene.annotations
    name = "twinpost"
    A, B = 35, 102
    m = a.object == name
    keep = ~m | ((a.frame == A) & (a.view == 0) & np.isin(a.keypoint, [0, 1, 2, 3])) \
        | ((a.frame == B) & (a.view == 0) & np.isin(a.keypoint, [4, 5, 6, 7]))
    b = a.select(keep)
    assert np.sum((b.object == name) & (b.frame == A)) == 4 and np.sum((b.object == name) & (b.frame == B)) == 4
    kp = b.keypoint.copy()
    mb = (b.object == name) & (b.frame == B)
    kp[mb] = np.array([4, 5, 6, 7, 0, 1, 2, 3])[kp[mb]]
    sc = replace(scene, annotations=replace(b, keypoint=kp, line=np.arange(1, len(b) + 1)))
    s = sb.Session(sc)
    # one of the two frames is read in the other's labels (which one is the solve's choice of the twin)
    assert len({(name, A), (name, B)} & set(s._relabels)) == 1 and s.world_T_object(name) is not None
    ids = {(s.click_state(i)["frame"], s.click_state(i)["keypoint"]): i for i in s.click_ids()
           if s.click_state(i)["object"] == name}
    hows = [s.remove_click(ids[(A, 3)]), s.remove_click(ids[(B, 3)])]
    placed = name in sb.solve(replace(sc, annotations=s.annotations)).estimate.world_T_object
    assert (s.world_T_object(name) is not None) == placed and "re-solved" in hows, (hows, placed)


def test_a_moved_last_click_of_a_relabelled_frame_keeps_the_frames_labels(small):
    # moving a frame's only click took it out first, which dropped the solve's relabel of the frame: the
    # click came back read in the other labels, 187 px off, and was flagged
    scene, _ = small
    sc, name = _twin_labelled(scene, 1)
    s = sb.Session(sc)
    (rl,) = [d for d in s.result.flags.relabels if d["object"] == name]
    ids = [i for i in s.click_ids() if (s.click_state(i)["object"], s.click_state(i)["frame"]) == (name, rl["frame"])]
    for i in ids[1:]:
        s.remove_click(i)
    st = s.click_state(ids[0])
    r = s.move_click(ids[0], np.array(st["uv"]) + 0.3)
    assert r.how == "incremental" and not r.flagged and r.residual_px < 5
    assert s.predict(name, rl["frame"], "left").permutation is not None


def test_a_move_from_the_fewest_clicks_that_place_an_object_is_one_update(small):
    # the removal half of a move left the object short of the placement rule: it re-solved to take the
    # object out, and the add re-solved to put it back (two solves for a 0.3 px move)
    s, out, err = _bracket_from_nothing(small, 0, 4, {})
    assert out[-1].how == "re-solved" and s.world_T_object("bracket") is not None
    e0 = err()
    st = s.click_state(out[1].id)
    r = s.move_click(out[1].id, np.array(st["uv"]) + [0.3, 0.0])
    assert r.how == "incremental" and not r.flagged
    assert abs(err() - e0) < 2e-3
    assert np.allclose(s.click_state(r.id)["uv"], np.array(st["uv"]) + [0.3, 0.0])


def test_an_edit_converges_to_the_optimum_of_the_graph_not_one_step_short(small):
    # one iSAM2 update is one Gauss-Newton step: after the first click in a second frame (the other view)
    # of an object placed from 4 clicks, it left the object 0.2 mm from the optimum of the same graph
    scene, truth = small
    s, out, err = _bracket_from_nothing(small, 0, 4, {})
    a = scene.annotations
    f2 = int(np.unique(a.frame[a.object == "bracket"])[3])
    uv, front = _truth_uv(scene, truth, "bracket", f2, "right")
    k = int(np.flatnonzero(front)[0])
    r = s.add_click("bracket", f2, "right", k, uv[k] + [0.5, -0.4])
    assert r.how == "incremental"
    T = s.world_T_object("bracket")
    b = sb.solve(replace(s.scene, annotations=s.annotations), start=s.result)
    assert b.summary["sigma_scales"]["clicks"] == pytest.approx(s._scale)       # the same graph
    d = np.abs(_kp(scene, "bracket", T) - _kp(scene, "bracket", b.estimate.world_T_object["bracket"])).max()
    assert d < 2e-6


def test_a_removed_click_can_be_put_back_as_it_was(small, tmp_path):
    # click_state gives what add_click takes, the click's own sigma and its line's other keys included
    scene, _ = small
    a = scene.annotations
    extra = np.empty(len(a), object)
    extra[0] = {"annotator": "bob", "nested": {"a": [1, 2]}}
    sc = replace(scene, annotations=replace(a, sigma_px=np.where(np.arange(len(a)) == 0, 1.5, a.sigma_px),
                                            extra=extra))
    s = sb.Session(sc)
    st = s.click_state(0)
    assert st["sigma_px"] == 1.5 and st["extra"] == extra[0]
    s.remove_click(0)
    s.add_click(st["object"], st["frame"], st["view"], st["keypoint"], st["uv"], st["sigma_px"], extra=st["extra"])
    sb.save_annotations(s.annotations, tmp_path / "a.jsonl")
    back = json.loads((tmp_path / "a.jsonl").read_text().splitlines()[-1])
    assert back["sigma_px"] == 1.5 and back["annotator"] == "bob" and back["nested"] == {"a": [1, 2]}
    with pytest.raises(StereoObjBAError, match="extra must be a dict"):
        s.add_click(st["object"], st["frame"], "right", st["keypoint"], st["uv"], extra=["x"])


def test_session_arguments_and_pickling_say_what_is_wrong(small):
    import pickle
    scene, _ = small
    with pytest.raises(StereoObjBAError, match="by keyword"):
        sb.Session(scene, "default")
    with pytest.raises(StereoObjBAError, match="must be a Scene"):
        sb.Session("data_samples/small")
    with pytest.raises(StereoObjBAError, match="relinearize_threshold"):
        sb.Session(scene, relinearize_threshold=float("nan"))
    r = sb.solve(scene)
    with pytest.raises(StereoObjBAError, match="not the one the result was solved with"):
        sb.Session(scene, r, recipe="sequential")
    from stereobj_ba.recipe import _recipes_dir
    sb.Session(scene, r, recipe=str(_recipes_dir() / "default.toml"))     # the same settings by path: taken
    s = sb.Session(scene, r, recipe="default")
    with pytest.raises(TypeError, match="cannot be pickled"):
        pickle.dumps(s)
