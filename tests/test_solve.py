"""End-to-end solves on small simulated scenes: accuracy, noiseless recovery, left-out frames, failures."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import few_clicks

import stereobj_ba as sb
from stereobj_ba.errors import InitializationError
from stereobj_ba.frames import inv_T, se3_exp
from stereobj_ba.graph import build_graph
from stereobj_ba.initialize import sequential_pipeline
from stereobj_ba.measurements import build_measurements
from stereobj_ba.simulate import SimNoise, simulate, write_scene
from stereobj_ba.solve import extract_estimate, optimize


@pytest.fixture(scope="module")
def noiseless(tmp_path_factory):
    d = tmp_path_factory.mktemp("noiseless")
    sim = simulate("small", 5, SimNoise.noiseless(), n_frames=60)
    write_scene(sim, d)
    return sb.load_scene(d), sim.truth


def test_joint_solve_is_accurate_and_converges(small):
    scene, truth = small
    r = sb.solve(scene)
    assert r.status == "converged" and r.iterations >= 1
    ev = sb.evaluate(scene, r.estimate, truth)
    assert ev["mean_keypoint_rmse_mm"] < 1.0            # sub-millimetre labels at paper-like noise
    assert ev["rig"]["translation_mm"]["median"] < 2.0
    # residuals are at the simulated noise level (rig 0.3 px per axis -> ~0.42 px per corner)
    assert 0.2 < r.residuals["rig_corners"]["rms_px"] < 0.7
    assert 0.7 < r.residuals["clicks"]["rms_px"] < 2.0
    # every solved frame has every object's label
    assert set(r.labels.left_T_object) == set(scene.spec.objects)
    T = r.labels.left_T_object[next(iter(scene.spec.objects))]
    assert T.shape == (len(r.estimate.rig_frames), 4, 4)


def test_labels_are_left_T_object(small):
    scene, _ = small
    r = sb.solve(scene)
    name = next(iter(scene.spec.objects))
    i = 3
    expect = inv_T(r.estimate.world_T_left[i]) @ r.estimate.world_T_object[name]
    np.testing.assert_allclose(r.labels.left_T_object[name][i], expect, atol=1e-12)


def test_joint_beats_sequential_on_labels(small):
    scene, truth = small
    ev_j = sb.evaluate(scene, sb.solve(scene, "default").estimate, truth)
    ev_s = sb.evaluate(scene, sb.solve(scene, "sequential").estimate, truth)
    label = lambda ev: np.mean([o["label_keypoint_rmse_mm"] for o in ev["objects"].values()])
    assert label(ev_j) < label(ev_s)


def test_noiseless_recovers_truth_from_a_perturbed_start(noiseless):
    """Start LM 5 mm / 0.5 deg away from the truth on every pose: it must come back to 1e-6 m."""
    scene, truth = noiseless
    recipe = sb.load_recipe("default")
    meas = build_measurements(scene, recipe)
    init = sequential_pipeline(scene, meas)
    rng = np.random.default_rng(0)

    def jiggle(T):
        return T @ se3_exp(np.r_[rng.normal(0, 0.009, 3), rng.normal(0, 0.005, 3)])

    i = np.searchsorted(truth.rig_frames, init.estimate.rig_frames)
    start = replace(init.estimate,
                    world_T_static={n: jiggle(T) for n, T in init.estimate.world_T_static.items()},
                    world_T_object={n: jiggle(T) for n, T in init.estimate.world_T_object.items()},
                    world_T_left=np.array([jiggle(T) for T in truth.world_T_left[i]]))
    squares = {t: jiggle(T) for t, T in init.world_T_marker.items()}
    bundle = build_graph(scene, meas, recipe, start, squares)
    values, it, e0, e1, status = optimize(bundle, recipe, scene)
    assert it >= 2 and e1 < 1e-6 * e0
    est = extract_estimate(scene, values, start, sorted(squares))
    for n, T in est.world_T_object.items():
        assert np.abs(T[:3, 3] - truth.world_T_object[n][:3, 3]).max() < 1e-6
        assert np.abs(T[:3, :3] - truth.world_T_object[n][:3, :3]).max() < 1e-6
    assert np.abs(est.world_T_left[:, :3, 3] - truth.world_T_left[i][:, :3, 3]).max() < 1e-6
    for n, T in est.world_T_static.items():
        assert np.abs(T[:3, 3] - truth.world_T_static[n][:3, 3]).max() < 1e-6
    for t, c in est.marker_corners_world.items():
        assert np.abs(c - truth.marker_corners_world[t]).max() < 1e-6


def test_frames_failing_the_rule_are_left_out_with_reason(small):
    scene, _ = small
    # keep only one marker, in the left view only, in frame f (4 corners): it must be left out,
    # with its reason in flags and summary
    rig = scene.rig
    f = int(rig.frame_numbers[10])
    in_f = rig.frame == f
    first_tag = rig.tag[in_f][0]
    keep = ~in_f | ((rig.tag == first_tag) & (rig.view == 0))
    cut = replace(rig, frame=rig.frame[keep], view=rig.view[keep], tag=rig.tag[keep], corners=rig.corners[keep],
                  line=rig.line[keep])
    r = sb.solve(replace(scene, rig=cut))
    assert f not in r.estimate.rig_frames
    flagged = {d["frame"]: d["reason"] for d in r.flags.frames}
    assert f in flagged and "1 marker" in flagged[f]
    assert any(d["frame"] == f for d in r.summary["frames_left_out"])
    assert f not in r.labels.frames
    # a click in the left-out frame is counted as not used (every click is accounted for)
    a = scene.annotations
    extra = a.select(np.arange(len(a)) < 1)
    extra = replace(extra, frame=np.array([f]), line=np.array([len(a) + 1]))
    clicks = type(a)(*(np.concatenate([getattr(a, k), getattr(extra, k)]) for k in a.__dataclass_fields__))
    r2 = sb.solve(replace(scene, rig=cut, annotations=clicks))
    assert r2.summary["ignored"].get("clicks in frames the solve left out (flags.json frames)") == 1
    assert r2.residuals["clicks"]["count"] + len(r2.flags.clicks) + 1 == len(clicks)


def test_frames_with_one_tag_in_both_views_are_posed_by_both_views():
    # one small tag in each view passes the rule (8 corners); its flipped planar pose can reproject as
    # well as the true one in one view (SQPnP picked it: frames 78 and 96 of this scene were 1.5-1.6 m off),
    # the other view tells them apart
    sim = simulate("small", 1)
    scene, det = sim.scene, sim.scene.rig
    keep = np.ones(len(det.frame), bool)
    cut = []
    for f in (12, 18, 33, 57, 65, 78, 96):
        rows = np.flatnonzero(det.frame == f)
        both = [t for t in np.unique(det.tag[rows]) if set(det.view[rows][det.tag[rows] == t]) == {0, 1}]
        keep[rows[det.tag[rows] != both[0]]] = False
        cut.append(f)
    rig = replace(det, frame=det.frame[keep], view=det.view[keep], tag=det.tag[keep], corners=det.corners[keep],
                  line=det.line[keep])
    est = sb.solve(replace(scene, rig=rig)).estimate
    for f in cut:
        e = inv_T(sim.truth.world_T_left[np.searchsorted(sim.truth.rig_frames, f)]) @ \
            est.world_T_left[np.searchsorted(est.rig_frames, f)]
        assert np.linalg.norm(e[:3, 3]) < 0.03, (f, np.linalg.norm(e[:3, 3]))


def test_a_gross_click_among_an_objects_first_few_does_not_stall_the_solve():
    # 8 clicks in one view, one 50 px off: the object must turn back once the click is dropped, and on the
    # rigid graph LM crawled (595 iterations, status max_iterations, 25 s) and the unconverged pose got a
    # good click flagged too; relaxing the ties when stuck converged in 73 iterations, and fitting the
    # object alone before each LM run (solve.align_objects) in 7
    sim = simulate("small", 3)
    scene, bad = few_clicks(sim.scene, "twinpost", 8, [40.0, -30.0])
    r = sb.solve(scene)
    assert r.status == "converged" and r.summary["iterations"] < 25, (r.status, r.summary["iterations"])
    assert [c["line"] for c in r.flags.clicks] == [int(scene.annotations.line[bad])]
    assert sb.evaluate(scene, r.estimate, sim.truth)["objects"]["twinpost"]["keypoint_rmse_mm"] < 6.0


def test_recipe_valid_frame_rule_is_used(small):
    scene, _ = small
    strict = replace(sb.load_recipe("default"), valid_frames=replace(sb.load_recipe("default").valid_frames,
                                                                    min_markers=50, min_corners=400))
    with pytest.raises(sb.StereoObjBAError):
        sb.solve(scene, strict)      # no frame passes: nothing can be triangulated


def test_static_camera_without_board_is_named(small):
    scene, _ = small
    cam = scene.spec.static_cameras[0]
    det = scene.static[cam]
    m = det.target != 0
    nob = replace(det, frame=det.frame[m], target=det.target[m], tag=det.tag[m], corners=det.corners[m],
                  line=det.line[m])
    with pytest.raises(InitializationError, match=f"static camera '{cam}': 0 board corners detected"):
        sb.solve(replace(scene, static={**scene.static, cam: nob}))
    # a scene made in memory (the simulator's, root "."): no file to call missing
    sim = simulate("small", 1, n_frames=20).scene
    with pytest.raises(InitializationError, match=f"static camera '{cam}': 0 board corners detected"):
        sb.solve(replace(sim, static={**sim.static, cam: nob}))


def test_unknown_tag_ids_are_counted_and_ignored(small):
    scene, _ = small
    rig = scene.rig
    extra_tag = 400
    rig2 = replace(rig, tag=np.where(np.arange(len(rig.tag)) % 50 == 0, extra_tag, rig.tag))
    r = sb.solve(replace(scene, rig=rig2))
    assert r.summary["ignored"]["rig: unknown tag ids"] == int(np.sum(np.arange(len(rig.tag)) % 50 == 0))


def test_clicks_on_frames_without_rig_detections_are_counted(small):
    scene, _ = small
    ann = scene.annotations
    moved = np.arange(len(ann)) < 3
    r = sb.solve(replace(scene, annotations=replace(ann, frame=np.where(moved, 999_999, ann.frame))))
    # the lines and frames are named (a frame number's typo is found at once)
    lines = ", ".join(f"line {int(x)}: frame 999999" for x in ann.line[:3])
    assert r.summary["ignored"] == {f"clicks in frames rig.jsonl does not list (annotations.jsonl {lines})": 3}
    assert not any(k.startswith("clicks in frames rig.jsonl") for k in sb.solve(scene).summary["ignored"])


def test_gtsam_messages_name_the_right_variable():
    """GTSAM prints an r key of index 3000001600000 as 'r30000016', as it does another r key: the raw
    key in the message decides, and an ambiguous printed symbol names nothing rather than a wrong one."""
    import gtsam

    from stereobj_ba import keys
    k, twin = keys.R(3, 16, 0), keys.R(0, 300, 16)
    assert gtsam.DefaultKeyFormatter(k) == gtsam.DefaultKeyFormatter(twin)
    msg = f"Indeterminant linear system detected while working near variable {k} " \
          f"(Symbol: {gtsam.DefaultKeyFormatter(k)})."
    assert keys.key_in_message(msg, [twin, keys.O(0), k]) == k
    assert keys.key_in_message(f"near (Symbol: {gtsam.DefaultKeyFormatter(k)})", [twin, k]) is None
    assert keys.key_in_message("near variable x5", [keys.X(5), keys.O(0)]) == keys.X(5)


def test_no_posable_rig_frame_counts_the_frames_the_rule_left_out(small):
    scene, _ = small
    rig = scene.rig
    _, first = np.unique(rig.frame, return_index=True)          # one tag per frame: fails the valid-frame rule
    m = np.zeros(len(rig.frame), bool)
    m[first] = True
    one = replace(rig, frame=rig.frame[m], view=rig.view[m], tag=rig.tag[m], corners=rig.corners[m], line=rig.line[m])
    n = len(rig.frame_numbers)
    with pytest.raises(InitializationError, match=f"lists {n} frame\\(s\\), {n} left out"):
        sb.solve(replace(scene, rig=one))


def test_annotations_made_in_memory_with_a_keypoint_clicked_twice_are_refused(small):
    # the reader refuses the file; an annotation tool's in-memory Annotations meet the same rule
    from stereobj_ba.scene import Annotations
    scene, _ = small
    a = scene.annotations
    twice = Annotations(*(np.concatenate([getattr(a, f), getattr(a, f)[:1]]) for f in a.__dataclass_fields__))
    twice = replace(twice, uv=twice.uv + np.r_[np.zeros((len(a), 2)), [[0.6, 0.0]]],
                    line=np.arange(1, len(twice) + 1))
    with pytest.raises(sb.StereoObjBAError, match=rf"annotations.jsonl:{len(a) + 1}: key 'keypoint'.*already clicked "
                                                  r"on line 1"):
        sb.solve(replace(scene, annotations=twice))


def test_held_objects_stay_at_their_seed(small):
    # recipe free.objects = false: the graph's priors hold the objects where initialisation put them, and
    # the object alignment before LM must not move them either
    scene, _ = small
    rec = sb.load_recipe("default")
    r = sb.solve(scene, replace(rec, free=replace(rec.free, objects=False)))
    seed = r.initialization.estimate.world_T_object
    for n, T in r.estimate.world_T_object.items():
        kp = scene.spec.objects[n].keypoints
        d = (kp @ T[:3, :3].T + T[:3, 3]) - (kp @ seed[n][:3, :3].T + seed[n][:3, 3])
        assert np.abs(d).max() < 1e-6, (n, np.abs(d).max())


def test_a_held_family_is_held_at_its_sequential_value_warm_or_cold(small, tmp_path):
    # a warm start had held the objects at the earlier joint optimum instead (0.31 mm against 0.16 mm cold),
    # and covariance gave them 0.000 mm: now the start is not used, covariance refuses, --warm is refused
    from stereobj_ba.cli import main
    from click.testing import CliRunner
    scene, _ = small
    rec = sb.load_recipe("default")
    held = replace(rec, free=replace(rec.free, objects=False))
    warm = sb.solve(scene, rec)
    a, b = sb.solve(scene, held), sb.solve(scene, held, start=warm)
    for n, T in a.estimate.world_T_object.items():
        assert np.abs(b.estimate.world_T_object[n] - T).max() < 1e-9
        assert np.abs(warm.estimate.world_T_object[n] - T).max() > 1e-6     # the start would have moved it
    with pytest.raises(sb.StereoObjBAError, match=r"holds free.objects = false"):
        sb.covariance(scene, a.estimate, held)
    p = tmp_path / "held.toml"
    p.write_text("[free]\nobjects = false\n")
    r = CliRunner().invoke(main, ["solve", str(scene.root), "--graph", str(p), "--warm", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "--warm does nothing with a recipe that holds a family" in r.output


@pytest.mark.parametrize("kernel", [("huber", 1.345), ("cauchy", 2.0), ("geman_mcclure", 2.0), ("tukey", 4.685)])
def test_object_alignment_descends_the_graphs_robust_cost(kernel):
    # align_objects accepts a step by the graph's own robust cost (sum of 2 rho): judged by n^2 w(n) instead,
    # a redescending kernel's good first step was refused, and with Geman-McClure the gross-click case
    # took 74 iterations
    from stereobj_ba.recipe import Kernel
    sim = simulate("small", 3)
    scene, bad = few_clicks(sim.scene, "twinpost", 8, [40.0, -30.0])
    rec = sb.load_recipe("default")
    rec = replace(rec, robust={**rec.robust, "clicks": Kernel(*kernel)})
    r = sb.solve(scene, rec)
    assert r.status == "converged" and r.summary["iterations"] < 25, (kernel, r.summary["iterations"])


def _solve_in_worker(path):
    s = sb.load_scene(path)
    r = sb.solve(s)
    return r, sb.covariance(s, r.estimate)


def test_results_come_back_from_a_worker_process(small):
    # a batch run (Dask, multiprocessing) pickles what a worker returns: results must travel as data;
    # GTSAM's graph and Bayes tree do not pickle and stay behind, and what needs them says so or rebuilds
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from stereobj_ba import keys
    from stereobj_ba.covariance import joint_marginal
    from stereobj_ba.errors import StereoObjBAError
    scene, _ = small
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        r, rep = pool.submit(_solve_in_worker, str(scene.root)).result()
    here = sb.solve(scene)
    assert r.bundle is None and rep.bayes_tree is None
    for n, T in here.estimate.world_T_object.items():
        assert np.allclose(r.estimate.world_T_object[n], T, atol=1e-9)
    assert r.summary["input_hash"] == here.summary["input_hash"] and r.flags == here.flags
    assert rep.objects["hammer"].keypoint_rmse_m == pytest.approx(
        sb.covariance(scene, here.estimate).objects["hammer"].keypoint_rmse_m, rel=1e-6)
    with pytest.raises(StereoObjBAError, match="no Bayes tree"):
        joint_marginal(rep, [keys.O(0)])
    again = sb.solve(scene, start=r)                      # a warm start from it
    assert again.iterations <= here.iterations and again.bundle is not None
    s = sb.Session(scene, r)                              # a live session from it (warm-solved once)
    assert np.allclose(s.world_T_object("hammer"), here.estimate.world_T_object["hammer"], atol=1e-7)
    assert sb.suggest_frames(scene, r.estimate, "hammer", 1, "information", report=rep)


def test_a_body_of_revolution_clicked_3_times_in_both_views_of_each_frame_is_placed():
    # the placement rule (initialize.can_place) says 3 keypoints in both views of one frame place it; its
    # seed took only a frame's single-view PnP (4 in a view), so the solve left it unposed ("cannot be
    # placed yet") and a live session re-solved at every later click of it, never placing it
    from stereobj_ba.initialize import can_place
    sim = simulate("small", 1, n_frames=60, continuous_object=True)
    a = sim.scene.annotations
    keep = a.object != "cup"
    for f in np.unique(a.frame[a.object == "cup"]):
        m = (a.object == "cup") & (a.frame == f)
        both = sorted(set(a.keypoint[m & (a.view == 0)]) & set(a.keypoint[m & (a.view == 1)]))[:3]
        if len(both) == 3:              # (a frame clicked in one view is left out)
            keep |= m & np.isin(a.keypoint, both)
    ann = a.select(keep)
    cup = ann.object == "cup"
    assert max(np.bincount(ann.frame[cup] * 2 + ann.view[cup])) == 3
    assert can_place(sim.scene.spec.objects["cup"], ann.frame[cup], ann.view[cup], ann.keypoint[cup])
    scene = replace(sim.scene, annotations=ann)
    r = sb.solve(scene)
    assert "cup" not in r.summary["objects_not_solved"]
    ev = sb.evaluate(scene, r.estimate, sim.truth)
    assert ev["objects"]["cup"]["keypoint_rmse_mm"] < 2.0, ev["objects"]["cup"]     # measured 0.37


def test_a_valid_frame_seeing_only_unplaced_markers_is_listed_as_left_out(tmp_path):
    # frame 10 sees markers 1 and 4 only (8 corners: valid), and no static camera sees either: the frame
    # was in neither the solved frames nor frames_left_out / flags.json, and its clicks went uncounted
    import json
    d = tmp_path / "scene"
    write_scene(simulate("small", 1, n_frames=60), d)

    def edit(path, fn):
        rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
        path.write_text("".join(json.dumps(fn(r)) + "\n" for r in rows))

    def frame10(r):
        if r["frame"] == 10:
            r.update({v: {k: c for k, c in r[v].items() if k in ("1", "4")} for v in ("left", "right")})
        return r

    edit(d / "detections" / "rig.jsonl", frame10)
    for cam in ("static_1", "static_2"):
        edit(d / "detections" / f"{cam}.jsonl", lambda r: {**r, "tags": {k: c for k, c in r["tags"].items()
                                                                         if r["target"] == "board" or k not in ("1", "4")}})
    scene = sb.load_scene(d)
    r = sb.solve(scene)
    assert 10 not in r.estimate.rig_frames and set(r.summary["unused_markers"]) == {"1", "4"}
    left_out = {x["frame"]: x["reason"] for x in r.summary["frames_left_out"]}
    assert "unused_markers" in left_out[10] and {x["frame"] for x in r.flags.frames} == {10}
    assert set(scene.rig.frame_numbers.tolist()) == set(r.estimate.rig_frames.tolist()) | set(left_out)
    n10 = int(np.sum(scene.annotations.frame == 10))
    assert n10 > 0 and r.summary["ignored"]["clicks in frames the solve left out (flags.json frames)"] == n10


def test_a_solve_gone_astray_writes_nothing_the_readers_would_refuse(small, tmp_path):
    # a rig frame 2 km away (or NaN) was written, and every later command refused the file the solve made
    from stereobj_ba.errors import SolveError
    scene, _ = small
    r = sb.solve(scene)
    out = tmp_path / "solution"
    sb.write_solution(r, out)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    for value, where in ((2000.0, "rig frame"), (np.nan, "object")):
        W = r.estimate.world_T_left.copy()
        objs = dict(r.estimate.world_T_object)
        if where == "rig frame":
            W[3, 0, 3] = value
        else:
            name = next(iter(objs))
            objs[name] = objs[name].copy()
            objs[name][1, 3] = value
        bad = replace(r, estimate=replace(r.estimate, world_T_left=W, world_T_object=objs))
        with pytest.raises(SolveError, match=f"went astray: {where}"):
            sb.write_solution(bad, out)
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    sb.load_solution(out / "solution.json", scene.spec)


def test_a_robust_kernel_without_the_outlier_test_reads_its_noise_robustly():
    # with outliers.enabled false the clicks' sigma was read from the plain chi2, gross clicks included
    # (6.6x the recipe's on a scene with 5 % of them), which stretched Huber's corner as far and disarmed it
    from stereobj_ba.recipe import Kernel
    from stereobj_ba.simulate import SimNoise
    from stereobj_ba.variance import robust_chi2
    rng = np.random.default_rng(0)
    n = np.linalg.norm(rng.normal(0, 1.7, (20000, 2)), axis=1)
    assert robust_chi2(n, 40000, Kernel("none")) == pytest.approx(np.sum(n ** 2))
    for k in ("huber", "cauchy", "tukey", "geman_mcclure"):     # Gaussian residuals: the plain estimate
        assert np.sqrt(robust_chi2(n, 40000, Kernel(k)) / 40000) == pytest.approx(1.7, rel=0.02), k
    sim = simulate("small", 5, SimNoise(outlier_click_fraction=0.05))
    rec = sb.load_recipe("default")
    off = replace(rec, outliers=replace(rec.outliers, enabled=False))
    r = sb.solve(sim.scene, off)
    assert 0.8 < r.summary["sigma_scales"]["clicks"] < 1.3
    rep = sb.covariance(sim.scene, r.estimate, off)          # reads it the same way (it had read 5x)
    assert rep.noise["clicks"].sigma_scale == pytest.approx(r.summary["sigma_scales"]["clicks"], rel=0.1)
    ev = sb.evaluate(sim.scene, r.estimate, sim.truth)["objects"]
    plain = sb.evaluate(sim.scene, sb.solve(sim.scene, off.with_noise(estimate=False)).estimate, sim.truth)["objects"]
    for n_ in ev:                        # as good as with the recipe's sigma kept (Huber at its own corner)
        assert ev[n_]["keypoint_rmse_mm"] < 1.15 * plain[n_]["keypoint_rmse_mm"] + 0.02, n_


@pytest.mark.parametrize("du", [120.0, 200.0])
def test_one_gross_click_along_the_baseline_does_not_lose_its_object(du):
    """Two views leave no residual along the epipolar line: a right-view click shifted along u triangulates
    its keypoint 1-9 m off, and Procrustes of all the keypoints had put the seed 0.17-1 m off (16 of 19
    clicks flagged and the object lost at 120 px; at 200 px the whole solve failed, blaming a good click)."""
    s = simulate("small", 0, n_frames=40)
    sc, a = s.scene, s.scene.annotations
    keep = (a.object != "hammer") | (a.frame == 1)        # the hammer clicked in one frame: 9 left, 10 right
    i = np.flatnonzero((a.object == "hammer") & (a.frame == 1) & (a.view == 1) & (a.keypoint == 9))[0]
    uv = a.uv.copy()
    uv[i, 0] += du
    sc2 = replace(sc, annotations=replace(a, uv=uv).select(keep))
    r = sb.solve(sc2)
    summ = r.estimate.extra["summary"]
    assert "hammer" not in summ["objects_not_solved"]
    assert sb.evaluate(sc2, r.estimate, s.truth)["objects"]["hammer"]["keypoint_rmse_mm"] < 0.6
    hammer = [d for d in summ["flagged_clicks"] if d["object"] == "hammer"]
    assert [(d["frame"], d["view"], d["keypoint"]) for d in hammer] == [(1, "right", 9)]


def test_one_misread_id_in_a_static_cameras_frame_is_left_out_of_its_average():
    """One of static_1's 30 marker frames decodes marker 2 as id 1: the plain mean over frames had moved
    marker 1 by 1.3 mm and static_1 by 2.1 mm, and read the static sigma 3.4x (nothing reported)."""
    s = simulate("small", 0, n_frames=40)
    sc, d = s.scene, s.scene.static["static_1"]
    rows = np.flatnonzero(d.frame == np.unique(d.frame[d.target == 1])[0])
    tag = d.tag.copy()
    tag[rows[1]] = d.tag[rows[0]]                       # the second tag read as the first's id ...
    keep = np.ones(len(tag), bool)
    keep[rows[0]] = False                               # ... which is not detected in that frame
    bad = replace(d, frame=d.frame[keep], target=d.target[keep], tag=tag[keep], corners=d.corners[keep],
                  line=d.line[keep])
    sc2 = replace(sc, static={**sc.static, "static_1": bad})
    r = sb.solve(sc2)
    ev = sb.evaluate(sc2, r.estimate, s.truth)
    summ = r.estimate.extra["summary"]
    assert ev["markers"][str(int(d.tag[rows[0]]))]["corner_rmse_mm"] < 0.3
    assert ev["static_cameras"]["static_1"]["translation_mm"] < 0.5
    assert summ["sigma_scales"]["static_corners"] < 1.5
    assert sum(v for k, v in summ["ignored"].items() if k.startswith("static_1: detections off")) == 1


def test_a_frame_left_with_one_placed_tag_in_one_view_is_left_out():
    """Marker 12 placed by no static camera: frames seeing it and one placed tag in one view pass the
    valid-frame rule (2 markers) but pose from 4 corners, where IPPE's flipped pose fits as well: one had
    been kept 84 deg, 0.95 m off."""
    from stereobj_ba.frames import rotation_angle
    s = simulate("small", 0, n_frames=40)
    sc, rig = s.scene, s.scene.rig
    B = 12
    st = {n: replace(d, **{k: getattr(d, k)[~((d.target == 1) & (d.tag == B))]
                           for k in ("frame", "target", "tag", "corners", "line")}) for n, d in sc.static.items()}
    keep, frames = np.ones(len(rig.frame), bool), []
    for f in range(1, 40, 3):
        m = rig.frame == f
        L = rig.tag[m & (rig.view == 0)]
        if B in L:
            A = [t for t in L if t != B][0]
            keep[m] = (((rig.view == 0) & (rig.tag == A)) | (rig.tag == B))[m]
            frames.append(f)
    assert len(frames) >= 5
    sc2 = replace(sc, static=st, rig=replace(rig, **{k: getattr(rig, k)[keep]
                                                      for k in ("frame", "view", "tag", "corners", "line")}))
    r = sb.solve(sc2)
    out = {d["frame"]: d["reason"] for d in r.estimate.extra["summary"]["frames_left_out"]}
    assert set(frames) <= set(out) and all("1 placed marker, 4 corners" in out[f] for f in frames)
    for f in r.estimate.rig_frames:              # every frame posed is posed right
        E = inv_T(s.truth.rig_pose(int(f))) @ r.estimate.rig_pose(int(f))
        assert np.degrees(rotation_angle(E[:3, :3])) < 2 and np.linalg.norm(E[:3, 3]) < 0.05
    # a warm start from a solve where marker 12 was placed (and those frames posed) leaves them out too
    placed = replace(sc2, static=sc.static)
    warm = sb.solve(sc2, start=sb.solve(placed))
    assert not set(frames) & set(warm.estimate.rig_frames.tolist())


@pytest.mark.parametrize("offset_px", [7.0, 15.0])
def test_a_frame_with_one_corner_detected_far_off_is_posed_from_its_other_view(offset_px):
    """Four frames see one marker in both views (8 corners, valid); one left corner is moved. Posed from
    the fuller view's PnP alone (the left, by a tie) all four had flipped, 111-137 deg and 1.4-1.6 m off, at
    15 px (two at 7 px). With the other view's PnP among the candidates none did at 7 px, and one (frame 9)
    still did at 15 px: its flipped pose fit both views better in least squares (2.4 px at every corner
    against 15 px at one); a Cauchy score of the candidates keeps the true one."""
    from stereobj_ba.frames import rotation_angle
    s = simulate("small", 0, n_frames=40)
    sc, rig = s.scene, s.scene.rig
    keep, c, fs = np.ones(len(rig.frame), bool), rig.corners.copy(), [5, 9, 13, 33]
    for f in fs:
        m = rig.frame == f
        A = np.intersect1d(rig.tag[m & (rig.view == 0)], rig.tag[m & (rig.view == 1)])[0]
        keep[m] = (rig.tag == A)[m]
        c[np.flatnonzero(m & (rig.tag == A) & (rig.view == 0))[0], 1, 0] += offset_px
    rc = replace(rig, corners=c)
    sc2 = replace(sc, rig=replace(rc, **{k: getattr(rc, k)[keep] for k in ("frame", "view", "tag", "corners", "line")}))
    r = sb.solve(sc2)
    flipped = 0
    for f in fs:
        E = inv_T(s.truth.rig_pose(f)) @ r.estimate.rig_pose(f)
        flipped += np.degrees(rotation_angle(E[:3, :3])) > 20
    assert flipped == 0
