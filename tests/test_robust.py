"""Bad clicks, symmetric objects and degenerate data: the solve keeps its head and says what it did."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import few_clicks

import stereobj_ba as sb
from stereobj_ba.errors import SolveError
from stereobj_ba.frames import make_T
from stereobj_ba.measurements import build_measurements
from stereobj_ba.robust import click_outliers, predict_clicks
from stereobj_ba.simulate import SimNoise, simulate, write_scene
from stereobj_ba.solve import check_cheirality


def _make(tmp_path_factory, name, seed, noise=None, **kw):
    d = tmp_path_factory.mktemp(name)
    sim = simulate("small", seed, noise, **kw)
    write_scene(sim, d)
    return sb.load_scene(d), sim.truth


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return _make(tmp_path_factory, "clean", 41)


def test_gross_misclicks_are_flagged_dropped_and_harmless(tmp_path_factory, clean):
    scene, truth = _make(tmp_path_factory, "outl", 41, replace(SimNoise(), outlier_click_fraction=0.1))
    bad = set(truth.extra["noise"]["outlier_lines"])
    assert len(bad) > 10
    r = sb.solve(scene)
    flagged = {c["line"] for c in r.flags.clicks}
    assert len(bad & flagged) >= 0.95 * len(bad)
    assert len(flagged - bad) <= 0.01 * (len(scene.annotations) - len(bad)) + 1
    c = r.flags.clicks[0]
    assert set(c) >= {"line", "object", "frame", "view", "keypoint", "residual_px", "action"}
    assert c["action"] == "dropped" and c["residual_px"] > 5
    # the flagged click's line really is that click in annotations.jsonl
    row = int(np.flatnonzero(scene.annotations.line == c["line"])[0])
    assert scene.annotations.frame[row] == c["frame"] and scene.annotations.keypoint[row] == c["keypoint"]
    ev = sb.evaluate(scene, r.estimate, truth)
    ev0 = sb.evaluate(clean[0], sb.solve(clean[0]).estimate, clean[1])
    assert ev["mean_keypoint_rmse_mm"] < 1.25 * ev0["mean_keypoint_rmse_mm"]
    assert r.summary["flagged_clicks"] == r.flags.clicks


def test_downweighting_is_a_recipe_choice(tmp_path_factory):
    scene, truth = _make(tmp_path_factory, "outl2", 42, replace(SimNoise(), outlier_click_fraction=0.1))
    recipe = sb.load_recipe("default")
    recipe = replace(recipe, outliers=replace(recipe.outliers, action="downweighted"))
    r = sb.solve(scene, recipe)
    assert r.flags.clicks and all(c["action"] == "downweighted" for c in r.flags.clicks)
    assert sb.evaluate(scene, r.estimate, truth)["mean_keypoint_rmse_mm"] < 1.0
    assert "the flagged clicks down-weighted)" in r.reason and "clicks out" not in r.reason   # it said "out"


def test_symmetric_swaps_are_resolved_and_reported(tmp_path_factory, clean):
    scene, truth = _make(tmp_path_factory, "swap", 41, replace(SimNoise(), swapped_symmetric_fraction=0.3))
    nz = truth.extra["noise"]
    true_sets = {(s["object"], s["frame"]) for s in nz["swapped_sets"]}
    assert true_sets
    r = sb.solve(scene)
    found = {(x["object"], x["frame"]) for x in r.flags.relabels}
    sym = next(iter(true_sets))[0]
    annotated = {(sym, f) for f in nz["annotated_frames"][sym]}
    # the solve may settle on the symmetric twin as a whole: then it relabels the complement
    assert found == true_sets or found == annotated - true_sets
    for x in r.flags.relabels:
        perm = scene.spec.objects[x["object"]].symmetry.keypoint_permutations[0].tolist()
        assert x["permutation"] == perm
    ev = sb.evaluate(scene, r.estimate, truth)
    ev0 = sb.evaluate(clean[0], sb.solve(clean[0]).estimate, clean[1])
    assert ev["objects"][sym]["keypoint_rmse_mm"] < 1.3 * ev0["objects"][sym]["keypoint_rmse_mm"]


def test_continuous_symmetry_solves_and_reports_the_free_direction(tmp_path_factory):
    scene, truth = _make(tmp_path_factory, "cup", 43, continuous_object=True)
    r = sb.solve(scene)
    ev = sb.evaluate(scene, r.estimate, truth)
    assert ev["objects"]["cup"]["keypoint_rmse_mm"] < 1.0
    assert set(r.estimate.phases["cup"]) == set(truth.extra["noise"]["annotated_frames"]["cup"])
    rep = sb.covariance(scene, r.estimate)
    u = rep.objects["cup"].unobservable
    assert len(u) == 1 and abs(u[0] @ np.r_[0, 0, 1, 0, 0, 0]) > 0.999
    assert np.allclose(rep.objects["cup"].pose @ u[0], 0, atol=1e-12)
    # the solution round-trips the phases
    sb.save_solution(r.estimate, scene.root / "sol.json")
    back = sb.load_solution(scene.root / "sol.json")
    assert back.phases["cup"].keys() == r.estimate.phases["cup"].keys()


def _subset_clicks(scene, keep):
    return replace(scene, annotations=scene.annotations.select(keep))


def test_keypoint_clicked_in_a_single_view_is_used(clean):
    scene, truth = clean
    ann = scene.annotations
    name = ann.object[0]
    # keypoint 0 of that object: keep only its first click
    m = (ann.object == name) & (ann.keypoint == 0)
    keep = ~m
    keep[np.flatnonzero(m)[0]] = True
    r = sb.solve(_subset_clicks(scene, keep))
    assert np.isnan(r.initialization.keypoints_world[name][0]).all()   # not triangulable
    assert r.residuals["clicks"]["count"] == int(keep.sum())             # but its click is in the graph


def test_object_clicked_in_one_frame_and_one_view_uses_pnp(clean):
    scene, truth = clean
    ann = scene.annotations
    name = ann.object[0]
    m = ann.object == name
    f = ann.frame[m & (ann.view == 0)][0]
    keep = ~m | (m & (ann.frame == f) & (ann.view == 0))
    assert (m & keep).sum() >= 4
    r = sb.solve(_subset_clicks(scene, keep))
    ev = sb.evaluate(scene, r.estimate, truth)
    assert ev["objects"][name]["keypoint_rmse_mm"] < 10.0                 # one view: depth is weak, but placed


def test_object_with_too_few_clicks_is_left_out_and_named(clean):
    """Two clicks cannot place an object: the scene solves without it and says why; its clicks wait
    (they are not in the graph, not flagged, and covariance and evaluate cope)."""
    scene, truth = clean
    ann = scene.annotations
    name = str(ann.object[0])
    m = ann.object == name
    keep = ~m
    keep[np.flatnonzero(m)[:2]] = True
    sc = _subset_clicks(scene, keep)
    r = sb.solve(sc)
    assert name not in r.estimate.world_T_object and set(r.estimate.world_T_object) == set(scene.spec.objects) - {name}
    assert "cannot be placed yet: 2 clicks" in r.summary["objects_not_solved"][name]
    assert r.residuals["clicks"]["count"] == int((~m).sum()) - len(r.flags.clicks)     # flagged ones aside
    assert not any(c["object"] == name for c in r.flags.clicks)
    rep = sb.covariance(sc, r.estimate)
    assert set(rep.objects) == set(r.estimate.world_T_object)
    ev = sb.evaluate(sc, r.estimate, truth)
    assert ev["objects"][name] == {"solved": False} and ev["mean_keypoint_rmse_mm"] < 1.0


def test_marker_seen_by_one_static_camera_or_none(clean):
    scene, truth = clean
    cam2 = scene.spec.static_cameras[1]
    det = scene.static[cam2]
    t1, t2 = sorted(scene.spec.markers)[:2]
    m = ~((det.target == 1) & (det.tag == t1))
    one = replace(det, frame=det.frame[m], target=det.target[m], tag=det.tag[m], corners=det.corners[m], line=det.line[m])
    r = sb.solve(replace(scene, static={**scene.static, cam2: one}))
    assert t1 in r.estimate.marker_corners_world                         # placed from one camera (IPPE)
    err = np.abs(r.estimate.marker_corners_world[t1] - truth.marker_corners_world[t1]).max()
    assert err < 2e-3
    # and seen by none: reported, not used, the solve goes on
    statics = {}
    for cam, d in scene.static.items():
        k = ~((d.target == 1) & (d.tag == t2))
        statics[cam] = replace(d, frame=d.frame[k], target=d.target[k], tag=d.tag[k], corners=d.corners[k], line=d.line[k])
    r = sb.solve(replace(scene, static=statics))
    assert str(t2) in r.summary["unused_markers"] and t2 not in r.estimate.marker_corners_world


def test_point_behind_a_camera_at_the_start_is_refused(clean):
    scene, _ = clean
    recipe = sb.load_recipe("default")
    meas = build_measurements(scene, recipe)
    r = sb.solve(scene, "sequential")
    est = r.estimate
    name = next(iter(est.world_T_object))
    far = make_T(np.eye(3), est.world_T_left[0][:3, 3] - 5.0 * est.world_T_left[0][:3, 2])   # 5 m behind frame 0
    bad = replace(est, world_T_object={**est.world_T_object, name: far})
    with pytest.raises(SolveError, match="annotations.jsonl:[0-9]+: .* behind the"):
        check_cheirality(scene, meas, bad)


def test_covariance_reads_the_clicks_as_the_solve_relabelled_them(tmp_path_factory):
    """covariance rebuilds the graph from the files: it must apply the solve's relabels, or the swapped
    click sets pull the object apart (an unobservable or inflated covariance)."""
    scene, truth = _make(tmp_path_factory, "swapcov", 41, replace(SimNoise(), swapped_symmetric_fraction=0.3))
    r = sb.solve(scene)
    assert r.flags.relabels
    rep = sb.covariance(scene, r.estimate)
    # the same clicks with the relabels written into the file: nothing left to relabel, same answer
    ann = scene.annotations
    kp = ann.keypoint.copy()
    for x in r.flags.relabels:
        m = (ann.object == x["object"]) & (ann.frame == x["frame"])
        kp[m] = np.asarray(x["permutation"])[kp[m]]
    fixed = replace(scene, annotations=replace(ann, keypoint=kp))
    r2 = sb.solve(fixed)
    assert not r2.flags.relabels
    rep2 = sb.covariance(fixed, r2.estimate)
    for name, oc in rep2.objects.items():
        assert rep.objects[name].keypoint_rmse_m == pytest.approx(oc.keypoint_rmse_m, rel=0.02), name


def test_covariance_keeps_downweighted_clicks_downweighted(tmp_path_factory):
    from stereobj_ba.robust import solved_clicks
    scene, truth = _make(tmp_path_factory, "outl3", 42, replace(SimNoise(), outlier_click_fraction=0.1))
    recipe = sb.load_recipe("default")
    recipe = replace(recipe, outliers=replace(recipe.outliers, action="downweighted"))
    r = sb.solve(scene, recipe)
    lines = [c["line"] for c in r.flags.clicks]
    assert lines
    meas0 = build_measurements(scene, recipe)
    meas, rows, noise_rows = solved_clicks(scene, meas0, r.estimate, recipe.outliers.downweight)
    flag = np.isin(meas.clicks.line, lines)
    f = recipe.outliers.downweight
    np.testing.assert_allclose(meas.clicks.sigma_px[flag], f * meas0.clicks.sigma_px[flag])
    np.testing.assert_allclose(meas.clicks.sqrt_info[flag], meas0.clicks.sqrt_info[flag] / f)
    np.testing.assert_array_equal(meas.clicks.sqrt_info[~flag], meas0.clicks.sqrt_info[~flag])
    assert np.isin(np.flatnonzero(flag), rows).all() and not np.isin(np.flatnonzero(flag), noise_rows).any()
    # the click noise is estimated without the gross misclicks, as the solve's is
    rep = sb.covariance(scene, r.estimate, recipe)
    est = rep.noise["clicks"].estimated_sigma_px
    assert est == pytest.approx(truth.extra["noise"]["click_px"], rel=0.15)
    assert est == pytest.approx(r.summary["noise"]["clicks"]["estimated_sigma_px"], rel=0.05)


def test_continuous_object_is_not_placed_from_clicks_spread_over_frames(tmp_path_factory):
    """A body of revolution's labels agree only within a frame: 3 left-view clicks in each of two frames
    give no frame's pose, and triangulating across frames would place it wrongly: it waits."""
    scene, truth = _make(tmp_path_factory, "cont_few", 2, continuous_object=True)
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "continuous")
    ann = scene.annotations
    m = (ann.object == name) & (ann.view == 0)
    frames = np.unique(ann.frame[m])[:2]
    keep = ann.object != name
    for f in frames:
        keep[np.flatnonzero(m & (ann.frame == f))[:3]] = True
    r = sb.solve(_subset_clicks(scene, keep))
    assert name not in r.estimate.world_T_object
    assert "continuous-symmetry" in r.summary["objects_not_solved"][name]
    assert sb.evaluate(scene, r.estimate, truth)["mean_keypoint_rmse_mm"] < 1.0


def test_a_gross_click_among_few_is_the_only_one_flagged():
    # 5 clicks in one view of one frame, one 50 px off: a test of raw residuals also dropped a good click
    # (after the bad one left, 4 clicks fit with 2 redundant values and the fit's pull looked like an error;
    # dropping it left 3 clicks and a 22 mm pose). Studentized residuals flag only the bad one.
    sim = simulate("small", 3)
    scene, bad = few_clicks(sim.scene, "twinpost", 5, [40.0, -30.0])
    r = sb.solve(scene)
    assert [c["line"] for c in r.flags.clicks] == [int(scene.annotations.line[bad])]
    assert sb.evaluate(scene, r.estimate, sim.truth)["objects"]["twinpost"]["keypoint_rmse_mm"] < 10.0


def test_studentized_click_test_does_not_depend_on_the_clicks_own_exclusion():
    # a click's statistic in the fit, r^T (I - A)^-1 r, equals (in a linear model) that of its predicted
    # residual against the pose fitted without it, r'^T (I + A')^-1 r': judged the same in or out. Six
    # clicks in one view give high leverage, where raw residuals in and out differ 3.4x.
    sim = simulate("small", 3)
    scene = sim.scene
    full, k = few_clicks(scene, "twinpost", 6, [1.0, -0.7])   # within the Huber knee: the fit is least squares
    without = replace(full, annotations=full.annotations.select(np.arange(len(full.annotations.frame)) != k))
    rec = sb.load_recipe("default")
    rec = replace(rec, outliers=replace(rec.outliers, enabled=False))
    est_in, est_out = sb.solve(full, rec).estimate, sb.solve(without, rec).estimate
    ck = build_measurements(full, rec).clicks
    rows = np.flatnonzero(ck.obj == list(scene.spec.objects).index("twinpost"))
    j = int(np.flatnonzero(ck.row[rows] == k)[0])
    w = np.ones(len(rows))
    w[j] = 0.0
    _, e_in, _ = click_outliers(full, est_in, ck, rows, 0.999, scale=1.0)
    _, e_out, _ = click_outliers(full, est_out, ck, rows, 0.999, scale=1.0, weight=w)
    one = rows[j:j + 1]
    raw_in, raw_out = (np.sum((ck.sqrt_info[one[0]] @ (predict_clicks(full, e, ck, one, ck.keypoint[one])[0]
                                                        - ck.uv[one[0]])) ** 2) for e in (est_in, est_out))
    assert raw_out > 2 * raw_in                              # the fit leans on this click
    # measured: 0.64 in and out (raw 0.35 / 1.19)
    assert abs(e_in[j] / e_out[j] - 1) < 0.05, (e_in[j], e_out[j], raw_in, raw_out)


def test_click_leverages_count_a_continuous_objects_phases_and_gauge():
    # the fit's parameters for a continuous-symmetry object: its pose less the rotation about its axis
    # (gauge), plus one phase per annotated frame; the leverages of its clicks add up to that count
    # (measured 13.0 for 8 frames; 6.0 before phases and gauge were counted)
    from stereobj_ba.robust import _residual_covariance
    sim = simulate("small", 43, continuous_object=True)
    scene, est = sim.scene, sb.solve(sim.scene).estimate
    ck = build_measurements(scene, sb.load_recipe("default")).clicks
    oi = list(scene.spec.objects).index("cup")
    rows = np.flatnonzero((ck.obj == oi) & np.isin(ck.frame, est.rig_frames))
    n_frames = len(np.unique(ck.frame[rows]))
    C = _residual_covariance(scene, est, ck, rows, np.ones(len(rows)))
    leverage = float(np.sum(2 - np.trace(C, axis1=1, axis2=2)))
    assert abs(leverage - (5 + n_frames)) < 0.2, (leverage, n_frames)
    # with the object poses held (free.objects = false) the phases are still the fit's: one each
    C = _residual_covariance(scene, est, ck, rows, np.ones(len(rows)), objects_free=False)
    assert abs(float(np.sum(2 - np.trace(C, axis1=1, axis2=2))) - n_frames) < 0.2
    other = np.flatnonzero((ck.obj != oi) & np.isin(ck.frame, est.rig_frames))
    assert np.all(_residual_covariance(scene, est, ck, other, np.ones(len(other)), objects_free=False) == np.eye(2))


def test_a_solve_whose_click_tests_did_not_settle_says_so(monkeypatch):
    # the rounds ran out with the flagged set still changing: the last fit's clicks went untested, unsaid
    import importlib
    solve_mod = importlib.import_module("stereobj_ba.solve")
    scene = simulate("small", 41, replace(SimNoise(), outlier_click_fraction=0.1), n_frames=60).scene
    assert "not settled" not in sb.solve(scene).reason
    monkeypatch.setattr(solve_mod, "MAX_ROUNDS", 2)
    assert "had not settled after 2 rounds" in sb.solve(scene).reason


def test_the_solves_click_redundancy_counts_a_continuous_objects_phases():
    # the solve's fast count (variance.counted_redundancy) took 6 parameters per object; a body of
    # revolution has 5 and one phase per annotated frame (as the exact leverages count them, above)
    sim = simulate("small", 43, continuous_object=True)
    r = sb.solve(sim.scene)
    n_phases = len(r.estimate.phases["cup"])
    nz = r.summary["noise"]["clicks"]
    assert n_phases >= 5
    assert nz["redundancy"] == nz["measurements"] - 6 * len(r.estimate.world_T_object) + 1 - n_phases
    exact = sb.covariance(sim.scene, r.estimate).noise["clicks"].redundancy
    assert abs(nz["redundancy"] / exact - 1) < 0.008, (nz["redundancy"], exact)    # measured 0.56 % (was 1.4 %)


def test_a_lone_click_of_a_continuous_object_in_its_frame_is_still_tested():
    # its frame's phase takes the residual along the rim (variance ~1e-3 left), the other direction is
    # tested with 1 degree of freedom: a 50 px error is flagged, the clean click is not
    sim = simulate("small", 43, continuous_object=True)
    ann = sim.scene.annotations
    m = ann.object == "cup"
    inf = np.flatnonzero(m & (ann.frame == ann.frame[m][0]))
    keep = np.ones(len(ann.frame), bool)
    keep[inf[1:]] = False
    a = ann.select(keep)
    k = int(np.flatnonzero((a.object == "cup") & (a.frame == ann.frame[m][0]))[0])
    for off, flagged in (([40.0, -30.0], [int(a.line[k])]), ([0.0, 0.0], [])):
        uv = a.uv.copy()
        uv[k] += off
        r = sb.solve(replace(sim.scene, annotations=replace(a, uv=uv)))
        assert [c["line"] for c in r.flags.clicks] == flagged


def test_chi_square_quantiles_used_by_the_click_test():
    from stereobj_ba.robust import chi2_1_quantile, chi2_2_quantile
    assert abs(chi2_1_quantile(0.95) - 3.841459) < 1e-5 and abs(chi2_1_quantile(0.999) - 10.827566) < 1e-5
    assert abs(chi2_2_quantile(0.95) - 5.991465) < 1e-5 and abs(chi2_2_quantile(0.999) - 13.815511) < 1e-5


def test_one_swapped_frame_is_the_one_relabelled_whichever_it_is():
    # every frame's pose is close to every other's modulo the symmetry, so the reference must be chosen by
    # the labels as clicked: choosing it by closeness alone picked a swapped frame for some frames, and then
    # every other frame was relabelled (the example scene: 19 of 20 relabels, a 180-degree twin pose)
    from stereobj_ba.initialize import resolve_symmetric_labels
    from stereobj_ba.robust import permutations
    sim = simulate("small", 11, SimNoise(outlier_click_fraction=0.0, swapped_symmetric_fraction=0.0), n_frames=80)
    scene, truth = sim.scene, sim.truth
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "discrete")
    oi = list(scene.spec.objects).index(name)
    perm = permutations(scene.spec.objects[name])[1]
    a = scene.annotations
    frames = np.unique(a.frame[a.object == name])
    assert len(frames) >= 6
    for F in frames:
        kp = a.keypoint.copy()
        m = (a.object == name) & (a.frame == F)
        kp[m] = np.argsort(perm)[kp[m]]                         # the click at keypoint j labelled perm^-1(j)
        sc = replace(scene, annotations=replace(a, keypoint=kp))
        meas = build_measurements(sc, sb.load_recipe("default"))
        got = resolve_symmetric_labels(sc, meas.clicks, truth.rig_frames, truth.world_T_left)
        changed = sorted(f for (o, f), p in got.items() if o == oi and not np.array_equal(p, np.arange(len(p))))
        assert changed == [int(F)], (F, changed)


def test_an_object_whose_clicks_the_test_all_flags_is_not_solved(small, tmp_path):
    # every click of one object at one pixel: no pose fits them, the test flags them all, and what is
    # left is the seed's pose: it must not be written as a solved label
    scene, _ = small
    a = scene.annotations
    m = a.object == "hammer"
    uv = np.where(m[:, None], [300.0, 300.0], a.uv)
    r = sb.solve(replace(scene, annotations=replace(a, uv=uv)))
    assert "hammer" not in r.estimate.world_T_object and "hammer" not in r.labels.left_T_object
    why = r.summary["objects_not_solved"]["hammer"]
    assert f"{int(m.sum())} of its {int(m.sum())} clicks" in why and "outlier test" in why
    mine = [d for d in r.flags.clicks if d["object"] == "hammer"]
    assert sorted(d["line"] for d in mine) == sorted(a.line[m & np.isin(a.frame, r.estimate.rig_frames)].tolist())
    assert all(d["object_not_solved"] for d in mine)
    assert set(r.estimate.world_T_object) == set(scene.spec.objects) - {"hammer"}
    with pytest.raises(sb.StereoObjBAError, match="hammer.*outlier test"):
        sb.write_solution(r, tmp_path / "solution")
    assert not (tmp_path / "solution" / "solution.json").exists()
    _not_solved_anywhere(scene, replace(a, uv=uv), r, "hammer")


def _not_solved_anywhere(scene, ann, r, name):
    """The graph, the residuals, the click accounting and a session all treat the object as not solved."""
    from stereobj_ba import keys
    oi = list(scene.spec.objects).index(name)
    assert not r.values.exists(keys.O(oi)) and not r.bundle.values.exists(keys.O(oi))
    res = r.residuals["clicks"]
    assert np.isfinite(res["rms_px"]) and np.isfinite(res["max_px"])
    ign = r.summary["ignored"]
    assert res["count"] + len(r.flags.clicks) + sum(v for k, v in ign.items() if "clicks" in k) == len(ann)
    s = sb.Session(replace(scene, annotations=ann), r)
    assert s.world_T_object(name) is None and name not in s.estimate.world_T_object


def test_an_object_left_with_too_few_good_clicks_is_not_solved(small):
    # 4 clicks in one view, one of them 60 px off: the test drops one, 3 cannot pose the object
    scene, _ = small
    a = scene.annotations
    f = int(np.unique(a.frame[a.object == "hammer"])[0])
    rows = np.flatnonzero((a.object == "hammer") & (a.frame == f) & (a.view == 0))[:4]
    keep = (a.object != "hammer") | np.isin(np.arange(len(a)), rows)
    uv = a.uv.copy()
    uv[rows[0]] += [60.0, 0.0]
    ann = replace(a, uv=uv).select(keep)
    ann = replace(ann, line=np.arange(1, len(ann) + 1))
    import importlib
    solve_mod = importlib.import_module("stereobj_ba.solve")
    passes, real = [], solve_mod._joint

    def counted(*args, **kw):
        out = real(*args, **kw)
        passes.append(dict(args[4]))                 # its stage times (the tm it filled)
        return out

    from unittest import mock
    with mock.patch.object(solve_mod, "_joint", counted):
        r = sb.solve(replace(scene, annotations=ann))
    assert "hammer" in r.summary["objects_not_solved"] and "outlier test" in r.summary["objects_not_solved"]["hammer"]
    _not_solved_anywhere(scene, ann, r, "hammer")
    # flags.json names the click the test flagged, as the pass that flagged it read it (with 8 coordinates
    # for 6 degrees of freedom the fit spreads the 60 px over all four, and the largest residual is another
    # one's: the flag says where to look, not which click is wrong)
    mine = [d for d in r.flags.clicks if d["object"] == "hammer"]
    assert len(mine) == 1 and mine[0]["line"] in ann.line[ann.object == "hammer"]
    assert f"(annotations.jsonl line {mine[0]['line']})" in r.summary["objects_not_solved"]["hammer"]
    assert mine[0]["object_not_solved"] is True and mine[0]["residual_px"] > 10
    assert not any("object_not_solved" in d for d in r.flags.clicks if d["object"] != "hammer")
    assert r.summary["flagged_clicks"] == r.flags.clicks
    assert len(passes) == 2                          # solved again without it; both passes' times count
    for k in ("build", "optimize"):
        assert r.timings[k] == pytest.approx(passes[0][k] + passes[1][k], rel=1e-9)


def test_the_seed_pnp_of_few_clicks_finds_the_consensus_without_a_gross_one():
    # 6 keypoints of an object 0.8 m away, one click 60 px off: plain least squares is pulled far, the
    # consensus of the subsets without one or two clicks is not, and names the gross click
    from stereobj_ba.frames import make_T, rodrigues
    from stereobj_ba.initialize import best_pnp, consensus_pnp, project_ideal
    rng = np.random.default_rng(3)
    K = np.array([[700.0, 0, 640], [0, 700.0, 360], [0, 0, 1]])
    kp = rng.uniform(-0.06, 0.06, (6, 3))
    T = make_T(rodrigues(np.array([0.3, -0.5, 0.2])), np.array([0.02, -0.01, 0.8]))
    uv = project_ideal(kp @ T[:3, :3].T + T[:3, 3], K)[0] + rng.normal(0, 0.5, (6, 2))
    uv[2] += [60.0, 0.0]
    S = np.broadcast_to(np.eye(2), (6, 2, 2))
    kp_err = lambda X: np.sqrt(np.mean(np.sum((kp @ X[:3, :3].T + X[:3, 3] - kp @ T[:3, :3].T - T[:3, 3]) ** 2, 1)))
    plain, _ = best_pnp(kp, uv, K)
    robust, inliers = consensus_pnp(kp, uv, K, S)
    assert inliers.tolist() == [True, True, False, True, True, True]
    assert kp_err(robust) < 0.02 and kp_err(plain) > 0.1, (kp_err(robust), kp_err(plain))     # 8 mm, 201 mm
    # 4 clicks: nothing to tell a gross one by, so all are used
    assert consensus_pnp(kp[:4], uv[:4], K, S[:4])[1].all()
    # clean clicks whose fit costs less than the margin: no subset (cost >= 0) could win, none is solved
    import stereobj_ba.initialize as init_mod
    calls = []
    real = init_mod.pnp_candidates

    def counted(*a, **k):
        calls.append(len(a[0]))
        return real(*a, **k)
    uv[2] -= [60.0, 0.0]
    try:
        init_mod.pnp_candidates = counted
        clean, inl = consensus_pnp(kp, uv, K, S)
        assert calls == [6] and inl.all() and kp_err(clean) < 0.02
        calls.clear()
        uv[2] += [60.0, 0.0]
        consensus_pnp(kp, uv, K, S)
        assert calls[0] == 6 and len(calls) == 1 + 6 + 15       # the full set, every 5 and every 4
    finally:
        init_mod.pnp_candidates = real


def test_a_one_view_pnp_seed_is_chosen_by_the_other_views_clicks_too():
    # 4 clicks in the left view, 3 in the right (2 keypoints in both): every PnP solution of the left 4 was
    # 49-141 mm off (4 points are fitted exactly by poses turned far from the true one), the one picked
    # 103 mm, and refined on both views from there it stayed; the joint fit flagged 3 good clicks and the
    # object went unsolved. Each solution refined on both views, the best fit is the true pose
    sim = simulate("small", 114, SimNoise(outlier_click_fraction=0.05), n_frames=80)
    a = sim.scene.annotations
    keep = (a.object == "twinpost") & (a.frame == 22) & (((a.view == 0) & np.isin(a.keypoint, [3, 4, 5, 8]))
                                                         | ((a.view == 1) & np.isin(a.keypoint, [3, 8, 11])))
    scene = replace(sim.scene, annotations=replace(a.select(keep), line=np.arange(1, keep.sum() + 1)))
    r = sb.solve(scene)
    assert "twinpost" not in r.summary["objects_not_solved"] and r.flags.clicks == []
    assert sb.evaluate(scene, r.estimate, sim.truth)["objects"]["twinpost"]["keypoint_rmse_mm"] < 15   # 10.1


def test_the_outlier_test_starts_from_the_clicks_the_seed_set_aside():
    # 5 clicks in one view, one 49 px off: the seed's consensus PnP leaves it out (6 mm), but the first
    # joint fit had it in; leaning on it, the test flagged it and a good one, 3 were left and the object went
    # unsolved, where a warm solve (starting from the earlier solve's flags) had it 6 mm off with the one
    # flagged. Started like a warm start, from the seed's set-aside clicks, cold agrees
    sim = simulate("small", 126, SimNoise(outlier_click_fraction=0.05), n_frames=80)
    a = sim.scene.annotations
    keep = (a.object == "twinpost") & (a.frame == 39) & (a.view == 0) & np.isin(a.keypoint, [0, 1, 2, 6, 8])
    scene = replace(sim.scene, annotations=replace(a.select(keep), line=np.arange(1, keep.sum() + 1)))
    r = sb.solve(scene)
    assert "twinpost" not in r.summary["objects_not_solved"]
    assert [(c["line"], c["keypoint"]) for c in r.flags.clicks] == [(1, 0)]          # 48.7 px off
    assert sb.evaluate(scene, r.estimate, sim.truth)["objects"]["twinpost"]["keypoint_rmse_mm"] < 10   # 6.3


def test_few_clicks_per_object_do_not_talk_the_outlier_test_into_flagging_good_ones():
    # each object clicked 5 times in one frame, no gross click: the median behind the test's scale was of
    # ~6 independent draws; a low one flagged a good click, the fit without it was tighter, the scale fell
    # (0.70, 0.56, 0.31) and 3 good clicks were flagged, the click sigma estimated 0.18 px where it is 1
    sim = simulate("small", 45)
    a = sim.scene.annotations
    keep = np.zeros(len(a), bool)
    for name, f in (("twinpost", 119), ("bracket", 144), ("hammer", 23)):
        keep[np.flatnonzero((a.object == name) & (a.frame == f) & (a.view == 0))[:5]] = True
    scene = replace(sim.scene, annotations=replace(a.select(keep), line=np.arange(1, keep.sum() + 1)))
    r = sb.solve(scene)
    assert r.flags.clicks == []
    assert 0.6 < r.summary["noise"]["clicks"]["estimated_sigma_px"] / sim.truth.extra["noise"]["click_px"] < 1.6


# --------------------------------------------------------------------------- bad rig detections
def _least_squares_rig():
    from stereobj_ba.recipe import Kernel, load_recipe
    d = load_recipe("default")
    return replace(d, robust={**d.robust, "rig_corners": Kernel()})


@pytest.fixture(scope="module")
def rig_clean():
    sim = simulate("small", 5, n_frames=80)
    r = sb.solve(sim.scene)
    return sim, r, sb.evaluate(sim.scene, r.estimate, sim.truth)


def test_a_frame_whose_pnp_misread_ids_draw_off_gets_the_second_chance_too():
    # paperlike seed 2, 5 % of the rig's detections with a misread id: frame 97 has two among its 11
    # (left: tag 11 read as 6; right: 5 read as 8). Every PnP of all its corners was 160 mm off, where 23
    # of its 44 corners still agreed: consistent, so no second chance, and the joint LM stayed there. A
    # kept frame with corners beyond 10 px now gets the second chance (each tag's PnP alone) as well, and
    # takes its pose where more corners agree (36 of 44 here)
    from stereobj_ba.simulate import SimNoise, simulate
    sim = simulate("paperlike", 2, SimNoise(misread_id_fraction=0.05), n_frames=300)
    assert sorted(b[1] for b in sim.truth.extra["noise"]["misread_id_detections"] if b[0] == 97) == [0, 1]
    r = sb.solve(sim.scene)
    tr, ie = sim.truth, r.initialization.estimate
    seed_err = np.linalg.norm(ie.world_T_left[np.searchsorted(ie.rig_frames, 97), :3, 3]
                              - tr.world_T_left[np.searchsorted(tr.rig_frames, 97), :3, 3])
    assert seed_err < 0.005
    e = sb.evaluate(sim.scene, r.estimate, tr)
    assert e["rig"]["frames_compared"] == 300 and e["rig"]["translation_mm"]["max"] < 3.0


@pytest.mark.parametrize("kind", ["corner", "id"])
def test_bad_rig_detections_are_left_to_the_rig_corners_kernel(rig_clean, kind):
    # 2 % of the rig's tag detections with one corner 5-40 px off, or 5 % reported with the id of a marker
    # their view does not see (31 such). Least squares read the rig sigma 4.1x from the bad corners and
    # posed a frame 4.9 mm off (clean worst 1.6 mm), and left 25 frames of misread ids out ("no
    # consistent pose"); the default's Cauchy kernel on the rig corners solves both scenes as their
    # clean twin
    sim0, r0, e0 = rig_clean
    nz = SimNoise(outlier_corner_fraction=0.02) if kind == "corner" else SimNoise(misread_id_fraction=0.05)
    sim = simulate("small", 5, nz, n_frames=80)
    listed = sim.truth.extra["noise"]["outlier_corner_detections" if kind == "corner" else "misread_id_detections"]
    assert len(listed) >= 20
    r = sb.solve(sim.scene)
    e = sb.evaluate(sim.scene, r.estimate, sim.truth)
    assert e["rig"]["frames_compared"] == e0["rig"]["frames_compared"] == 80
    assert e["mean_keypoint_rmse_mm"] == pytest.approx(e0["mean_keypoint_rmse_mm"], rel=0.02)
    assert e["rig"]["translation_mm"]["max"] < 1.1 * e0["rig"]["translation_mm"]["max"] + 0.1
    assert r.summary["noise"]["rig_corners"]["sigma_scale"] == pytest.approx(
        r0.summary["noise"]["rig_corners"]["sigma_scale"], rel=0.02)
    # the summary counts the corners left to the kernel: each moved corner (5-40 px, 17+ sigmas), or the
    # four of each misread detection; none in the clean twin
    assert r.summary["left_to_kernel"]["rig_corners"]["count"] == len(listed) * (1 if kind == "corner" else 4)
    names = {"left": 0, "right": 1}
    bad = {(x[0], x[1], x[-1]) for x in listed}          # (frame, view, id as reported)
    shown = r.summary["left_to_kernel"]["rig_corners"]["detections"]
    assert len(shown) == min(20, len(listed))
    assert all((d["frame"], names[d["view"]], d["tag"]) in bad for d in shown)
    assert "left_to_kernel" not in r0.summary
    ls = sb.solve(sim.scene, _least_squares_rig())
    if kind == "corner":
        assert ls.summary["noise"]["rig_corners"]["sigma_scale"] > 2.0
    else:
        assert len(ls.summary["frames_left_out"]) >= 10
        assert all("no consistent pose" in d["reason"] for d in ls.summary["frames_left_out"])


def test_a_frame_with_a_misread_id_is_posed_by_the_corners_that_agree():
    # init_rig's refinement follows the recipe's rig kernel, and its consistency test asks more than half a
    # frame's corners within 10 px: a frame of one tag in each view whose right tag reads as another marker
    # has 4 of 8 (its left view's pose fits them alike), and is left out, not posed from one tag's view
    from stereobj_ba.initialize import sequential_pipeline as initialize
    sim = simulate("small", 5, SimNoise(misread_id_fraction=0.02), n_frames=80)
    sc = sim.scene
    meas = build_measurements(sc, load_default())
    init = initialize(sc, meas)
    bad_frames = {f for f, _, _, _ in sim.truth.extra["noise"]["misread_id_detections"]}
    posed = set(init.estimate.rig_frames.tolist())
    assert bad_frames <= posed
    for f in bad_frames:
        E = np.linalg.inv(sim.truth.rig_pose(f)) @ init.estimate.rig_pose(f)
        assert np.linalg.norm(E[:3, 3]) < 0.01
    lone = sc.rig.frame == 3
    keep = ~lone | (sc.rig.tag == sc.rig.tag[lone][0])
    rig = replace(sc.rig, **{k: getattr(sc.rig, k)[keep] for k in ("frame", "view", "tag", "corners", "line")})
    one_tag = rig.frame == 3
    assert len(set(rig.view[one_tag].tolist())) == 2 and len(set(rig.tag[one_tag].tolist())) == 1
    other = next(int(t) for t in sc.spec.markers if t != int(rig.tag[one_tag][0]))
    tag = rig.tag.copy()
    tag[np.flatnonzero(one_tag & (rig.view == 1))] = other
    sc2 = replace(sc, rig=replace(rig, tag=tag))
    init2 = initialize(sc2, build_measurements(sc2, load_default()))
    assert 3 not in init2.estimate.rig_frames
    assert any(d["frame"] == 3 and "4 of its 8 corners" in d["reason"] for d in init2.left_out)


def load_default():
    from stereobj_ba.recipe import load_recipe
    return load_recipe("default")


def test_robust_scale_leaves_gross_residuals_out_of_sum_and_count():
    # Cauchy's psi all but vanishes beyond a few sigmas: 2 % gross residuals in the count and not the sum
    # had read the scale 1 % low per 2 % of them; over GROSS_SIGMAS they leave both
    from stereobj_ba.recipe import Kernel
    from stereobj_ba.variance import GROSS_SIGMAS, robust_chi2
    g = np.random.default_rng(3)
    n = 1.3 * np.linalg.norm(g.standard_normal((50000, 2)), axis=1)
    gross = np.concatenate([n, g.uniform(1.3 * GROSS_SIGMAS + 1, 400, 5000)])
    for k in (Kernel("cauchy", 4.0), Kernel("huber", 1.345), Kernel("cauchy")):
        clean = np.sqrt(robust_chi2(n, 2 * len(n), k) / (2 * len(n)))
        mixed = np.sqrt(robust_chi2(gross, 2 * len(gross), k) / (2 * len(gross)))
        assert clean == pytest.approx(1.3, rel=0.01) and mixed == pytest.approx(clean, rel=0.002), k


def test_kernel_losses_are_gtsams():
    import gtsam  # noqa: F401
    from stereobj_ba.graph.build import _kernel, kernel_loss, kernel_weights
    from stereobj_ba.recipe import Kernel
    u = np.array([0.0, 0.2, 1.0, 1.4, 2.5, 4.0, 9.0, 150.0])
    for name in ("huber", "cauchy", "tukey", "geman_mcclure"):
        k = Kernel(name)
        g = _kernel(k)
        np.testing.assert_allclose(kernel_loss(k, u), [g.loss(x) for x in u], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(kernel_weights(k, u), [g.weight(x) for x in u], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(kernel_loss(Kernel(), u), u * u / 2)


def test_noise_models_keep_each_rows_sigma_and_are_shared_when_all_rows_have_one():
    from stereobj_ba.graph.build import noise_models
    from stereobj_ba.recipe import Kernel
    S = np.tile(np.eye(2) / 0.3, (6, 1, 1))
    for kern in (Kernel(), Kernel("cauchy", 4.0)):
        m = noise_models(S, kern, sigma_scale=2.0)
        assert len(m) == 6 and m[0] is m[5]
        S2 = S.copy()
        S2[4] = np.diag([1 / 0.6, 1 / 0.9])
        m2 = noise_models(S2, kern, sigma_scale=2.0)
        for mm in (m, m2):
            base = [x.noise() if kern.name != "none" else x for x in mm]
            np.testing.assert_allclose(base[0].sigmas(), [0.6, 0.6])
        base = [x.noise() if kern.name != "none" else x for x in m2]
        np.testing.assert_allclose(base[4].sigmas(), [1.2, 1.8])
        np.testing.assert_allclose(base[5].sigmas(), [0.6, 0.6])
        if kern.name != "none":
            assert all(isinstance(x, type(m2[0])) for x in m2) and "Robust" in type(m2[0]).__name__
    assert noise_models(np.zeros((0, 2, 2)), Kernel()) == []


def test_pose_refinement_with_a_kernel_is_not_pulled_by_a_gross_point():
    from stereobj_ba.initialize import refine_poses
    from stereobj_ba.recipe import Kernel
    g = np.random.default_rng(0)
    K = np.array([[800.0, 0, 640], [0, 800, 360], [0, 0, 1]])
    world_p = g.uniform([-0.3, -0.2, 1.5], [0.3, 0.2, 2.5], (12, 3))
    uv = world_p[:, :2] / world_p[:, 2:] * 800 + [640, 360] + 0.3 * g.standard_normal((12, 2))
    uv[0] += [30.0, -20.0]
    S = np.tile(np.eye(2) / 0.3, (12, 1, 1))
    start = make_T(np.eye(3), [0.01, -0.01, 0.02])
    cam = np.tile(np.eye(4), (12, 1, 1))
    ref, _ = refine_poses(start[None], np.zeros(11, int), cam[1:], K, world_p[1:], uv[1:], S[1:])   # without it
    off = {}
    for kern in (None, Kernel("cauchy", 4.0)):
        T, _ = refine_poses(start[None], np.zeros(12, int), cam, K, world_p, uv, S, kernel=kern)
        off[kern is None] = np.linalg.norm(T[0, :3, 3] - ref[0, :3, 3]) * 1e3
    assert off[False] < 0.3 and off[True] > 20           # mm: 0.14 against 57


@pytest.mark.parametrize("name", ["huber", "cauchy", "tukey", "geman_mcclure"])
def test_pose_refinement_with_a_kernel_ends_at_a_minimum_of_the_robust_cost(name, monkeypatch):
    # the reweighted steps with each row's curvature put back near the optimum (refine_poses): for every
    # kernel, with 3 gross points among 20 and a seed 2 cm / 3 deg off, the pose it returns is a minimum
    # of sum 2 rho (no move of 1e-6 along any of the 12 axis directions lowers it, and the gradient is
    # ~0), and its cost is the one a long run of plain reweighting reaches
    from stereobj_ba.frames import se3_exp
    from stereobj_ba.graph.build import kernel_loss
    from stereobj_ba.initialize import refine_poses
    from stereobj_ba.recipe import Kernel
    g = np.random.default_rng(3)
    K = np.array([[800.0, 0, 640], [0, 800, 360], [0, 0, 1]])
    world_p = g.uniform([-0.3, -0.2, 1.5], [0.3, 0.2, 2.5], (20, 3))
    uv = world_p[:, :2] / world_p[:, 2:] * 800 + [640, 360] + 0.3 * g.standard_normal((20, 2))
    uv[:3] += [[25.0, -15.0], [-12.0, 30.0], [18.0, 9.0]]
    S = np.tile(np.eye(2) / 0.3, (20, 1, 1))
    cam = np.tile(np.eye(4), (20, 1, 1))
    kern = Kernel(name, 4.0 if name == "cauchy" else float("nan"))
    start = make_T(se3_exp(np.array([0.03, -0.04, 0.02, 0, 0, 0]))[:3, :3], [0.02, -0.01, 0.01])

    def cost(T):
        pc = (world_p - T[:3, 3]) @ T[:3, :3]
        pred = pc[:, :2] / pc[:, 2:] * 800 + [640, 360]
        return float(np.sum(2 * kernel_loss(kern, np.linalg.norm((pred - uv) / 0.3, axis=1))))

    T, c = refine_poses(start[None], np.zeros(20, int), cam, K, world_p, uv, S, iterations=30, kernel=kern)
    assert c[0] == pytest.approx(cost(T[0]), rel=1e-9)
    h = 1e-6
    moves = [T[0] @ se3_exp(s * h * np.eye(6)[i]) for i in range(6) for s in (1, -1)]
    assert min(cost(M) for M in moves) > cost(T[0]) - 1e-9 * cost(T[0])
    grad = np.array([(cost(moves[2 * i]) - cost(moves[2 * i + 1])) / (2 * h) for i in range(6)])
    assert np.abs(grad).max() < 1e-2 * cost(T[0])
    # plain reweighting, given many more steps, gets no lower
    import stereobj_ba.initialize as ini
    monkeypatch.setattr(ini, "ROBUST_NEWTON_GAIN", 0.0)
    _, c_plain = refine_poses(start[None], np.zeros(20, int), cam, K, world_p, uv, S, iterations=200, kernel=kern)
    assert c[0] <= c_plain[0] * (1 + 1e-6)


def test_a_misread_id_in_the_sparser_view_does_not_pick_a_turned_pose():
    # paperlike seed 4 with 1 % misread ids, frame 457: tag 16 in the left view reads as 1, the right view
    # sees 15, 16 and 19. Its candidates scored by least squares, a pose 1.43 m off and 134 deg turned fit
    # the 16 corners better than the true one (the 4 misread ones far off), and with a kernel on the rig
    # corners more than half its corners agreed with it: kept. Scored as the kernel will weigh them: 3.6 mm
    from stereobj_ba.initialize import sequential_pipeline
    sim = simulate("paperlike", 4, SimNoise(misread_id_fraction=0.01))
    sc, rig = sim.scene, sim.scene.rig
    assert [457, 0, 16, 1] in sim.truth.extra["noise"]["misread_id_detections"]
    keep = (rig.frame >= 440) & (rig.frame < 470)
    fk = (rig.frame_numbers >= 440) & (rig.frame_numbers < 470)
    sub = replace(sc, rig=replace(rig, frame_numbers=rig.frame_numbers[fk], stamps=rig.stamps[fk],
                                  **{k: getattr(rig, k)[keep] for k in ("frame", "view", "tag", "corners", "line")}))
    init = sequential_pipeline(sub, build_measurements(sub, load_default()))
    for f in (457, 459):                    # 459: tag 19 in the right view reads as 13
        E = np.linalg.inv(sim.truth.rig_pose(f)) @ init.estimate.rig_pose(f)
        assert np.linalg.norm(E[:3, 3]) < 0.01, f


def test_a_frame_with_a_corner_behind_its_camera_is_not_consistent():
    # a misread id naming a marker behind the camera: the kernel cannot take that corner (the graph refuses
    # an estimate with a point behind a camera), so a majority agreeing is not enough. A warm start's frame
    # had been kept so, and the whole solve failed ("a marker corner lies behind a rig camera")
    from stereobj_ba.initialize import _consistent
    sim = simulate("small", 1, n_frames=80)
    sc, t = sim.scene, sim.truth
    meas = build_measurements(sc, load_default())
    f = 40
    m = (meas.rig.frame == f) & (meas.rig.view == 0)
    M = int(meas.rig.tag[m][0])
    T = np.asarray(t.world_T_left)[[int(np.flatnonzero(t.rig_frames == f)[0])]]
    assert np.sum(meas.rig.frame == f) >= 12                      # M's 4 corners are a minority
    ok, _, n_in, n = _consistent(sc, meas, t.marker_corners_world, np.array([f]), T)
    assert ok[0] and n_in[0] == n[0]
    C = t.marker_corners_world[M]
    cam = T[0][:3, 3]
    behind = {**t.marker_corners_world, M: 2 * cam - C}           # M mirrored through the camera centre
    ok, _, n_in, n = _consistent(sc, meas, behind, np.array([f]), T)
    assert not ok[0] and 2 * n_in[0] > n[0]


def test_simulated_misread_ids_survive_writing_the_scene(tmp_path):
    # the file holds one quad per id and view: a misread id that another detection of the view also
    # reported had lost one of the two when written (12 of 34 misreads overwrote the genuine detection,
    # 16 were not on disk at all)
    sim = simulate("paperlike", 1, SimNoise(misread_id_fraction=0.01), n_frames=300)
    rig = sim.scene.rig
    key = rig.frame.astype(np.int64) * 2 * 10**6 + rig.view.astype(np.int64) * 10**6 + rig.tag
    assert len(np.unique(key)) == len(key)
    write_scene(sim, tmp_path / "s")
    disk = sb.load_scene(tmp_path / "s").rig
    assert len(disk.tag) == len(rig.tag)
    listed = sim.truth.extra["noise"]["misread_id_detections"]
    assert len(listed) >= 25
    on_disk = set(zip(disk.frame.tolist(), disk.view.tolist(), disk.tag.tolist()))
    assert all((f, v, read) in on_disk for f, v, _, read in listed)
