"""Tests of the simulator (stereobj_ba.simulate).

The expected pixels are recomputed here with cv2.projectPoints / solvePnP
from the ground truth, independently of CameraModel, so a wrong corner order,
a_T_b direction or lens model in the simulator fails these tests.
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from stereobj_ba.frames import inv_T, kabsch, make_T, rodrigues, rotation_angle, tag_corners_local, transform_points
from stereobj_ba.io.scene_io import load_ground_truth, load_scene
from stereobj_ba.scene import LEFT, RIGHT
from stereobj_ba.simulate import (
    FPS,
    PRESETS,
    RIGHT_CLICK_P,
    SimNoise,
    _Occluder,
    simulate,
    write_scene,
)

S_Z180 = make_T(np.diag([-1.0, -1.0, 1.0]), np.zeros(3))


# --------------------------------------------------------------------------- helpers
def project(cam, world_T_cam, pw):
    """Raw pixels of world points pw (n, 3) in a camera at world_T_cam, with cv2 directly."""
    cam_T_world = inv_T(world_T_cam)
    rvec, _ = cv2.Rodrigues(cam_T_world[:3, :3])
    uv, _ = cv2.projectPoints(np.asarray(pw, float).reshape(-1, 1, 3), rvec, cam_T_world[:3, 3], cam.K, cam.dist)
    return uv.reshape(-1, 2)


def rig_pose(sim, frame, view):
    T = sim.truth.rig_pose(frame)
    return T if view == LEFT else T @ sim.scene.spec.rig.left_T_right


def marker_pose(sim, tag):
    size = sim.scene.spec.markers[tag]
    return kabsch(tag_corners_local(size), sim.truth.marker_corners_world[tag])


def static_tag(sim, target, tag):
    """(size, world_T_tag) of a static detection's tag; the target says board or marker."""
    spec = sim.scene.spec
    if target == 0:
        return spec.board[tag].size, spec.board[tag].world_T_tag
    return spec.markers[tag], marker_pose(sim, tag)


def true_click_uv(sim, i, twin_frames=frozenset()):
    """Pixel of click row i if it were exact.

    Under world_T_object @ S for frames in twin_frames, and, for a continuous
    object, under world_T_object @ Rz(phase of that frame).
    """
    ann, spec = sim.scene.annotations, sim.scene.spec
    obj, f, v, k = str(ann.object[i]), int(ann.frame[i]), int(ann.view[i]), int(ann.keypoint[i])
    T = sim.truth.world_T_object[obj]
    if (obj, f) in twin_frames:
        T = T @ S_Z180
    phase = sim.truth.extra["noise"]["continuous_phase"].get(obj)
    if phase is not None:
        T = T @ make_T(rodrigues([0.0, 0.0, phase[str(f)]]), np.zeros(3))
    cam = spec.cameras[spec.rig.left if v == LEFT else spec.rig.right]
    pw = transform_points(T, spec.objects[obj].keypoints[k][None])
    return project(cam, rig_pose(sim, f, v), pw)[0]


@pytest.fixture(scope="module")
def noiseless():
    return simulate("small", seed=2, noise=SimNoise.noiseless(), n_frames=60)


@pytest.fixture(scope="module")
def default_small():
    return simulate("small", seed=1)


# --------------------------------------------------------------------------- API
def test_noise_helpers():
    n = SimNoise()
    d = n.scaled(2.0)
    assert (d.static_bias_px, d.static_jitter_px, d.rig_corner_px, d.click_px) == (0.5, 0.1, 0.6, 2.0)
    assert (d.miss_rate, d.outlier_click_fraction, d.outlier_px, d.swapped_symmetric_fraction) == \
        (n.miss_rate, n.outlier_click_fraction, n.outlier_px, n.swapped_symmetric_fraction)
    z = SimNoise.noiseless()
    assert z.static_bias_px == z.static_jitter_px == z.rig_corner_px == z.click_px == 0
    assert z.miss_rate == z.outlier_click_fraction == z.swapped_symmetric_fraction == 0
    with pytest.raises(ValueError):
        simulate("huge")


def test_determinism_per_seed(tmp_path):
    a = simulate("small", seed=7, n_frames=40)
    b = simulate("small", seed=7, n_frames=40)
    c = simulate("small", seed=8, n_frames=40)
    assert a.scene == b.scene and a.truth == b.truth
    assert not (a.scene.rig == c.scene.rig)
    pa, pb = write_scene(a, tmp_path / "a"), write_scene(b, tmp_path / "b")
    files = sorted(p.relative_to(pa) for p in pa.rglob("*") if p.is_file())
    assert Path("scene.json") in files and Path("ground_truth.json") in files
    for rel in files:
        assert (pa / rel).read_bytes() == (pb / rel).read_bytes(), rel


def test_noise_does_not_change_the_geometry(noiseless):
    noisy = simulate("small", seed=2, n_frames=60)
    assert noisy.scene.spec == noiseless.scene.spec
    a, b = noisy.truth, noiseless.truth
    for key in ("world_T_static", "marker_corners_world", "world_T_object"):
        d1, d2 = getattr(a, key), getattr(b, key)
        assert d1.keys() == d2.keys() and all(np.array_equal(d1[k], d2[k]) for k in d1)
    assert np.array_equal(a.rig_frames, b.rig_frames) and np.array_equal(a.world_T_left, b.world_T_left)


def test_noise_seed_redraws_only_the_camera_side_errors():
    a = simulate("small", seed=2, n_frames=60)
    b = simulate("small", seed=2, n_frames=60, noise_seed=5)
    assert a.truth == b.truth and a.scene.spec == b.scene.spec
    assert a.scene.annotations == b.scene.annotations          # clicks: same draw
    assert b.scene == simulate("small", seed=2, n_frames=60, noise_seed=5).scene
    n = SimNoise()
    pairs = [(a.scene.rig, b.scene.rig, n.rig_corner_px)] + [
        (a.scene.static[c], b.scene.static[c], np.hypot(n.static_bias_px, n.static_jitter_px)) for c in a.scene.static]
    for da, db, level in pairs:
        assert np.array_equal(da.tag, db.tag) and np.array_equal(da.frame, db.frame)     # same detections
        d = (da.corners - db.corners).ravel()
        # another draw of the same noise: the difference of two draws has sqrt(2) x its level
        assert abs(d.std() / (np.sqrt(2) * level) - 1) < 0.2 and abs(d.mean()) < 0.1

def test_n_frames_and_stamps(noiseless):
    rig = noiseless.scene.rig
    assert list(rig.frame_numbers) == list(range(60))
    np.testing.assert_allclose(rig.stamps, np.arange(60) / FPS, atol=1e-6)
    assert list(noiseless.truth.rig_frames) == list(range(60))
    spec = noiseless.scene.spec
    assert set(spec.static_cameras) == {"static_1", "static_2"}
    n = PRESETS["small"].n_static
    for det in noiseless.scene.static.values():
        assert list(det.frame_numbers) == list(range(2 * n))
        assert list(det.frame_targets) == [0] * n + [1] * n
        assert np.all(det.target == (det.frame >= n))


# --------------------------------------------------------------------------- geometry
def test_noiseless_static_detections_match_opencv(noiseless):
    sim = noiseless
    spec = sim.scene.spec
    n_checked = 0
    for cname in spec.static_cameras:
        det, cam, W = sim.scene.static[cname], spec.cameras[cname], sim.truth.world_T_static[cname]
        # the whole board is seen in every board frame (no misses when noiseless)
        board_rows = det.target == 0
        assert np.sum(board_rows) == PRESETS["small"].n_static * len(spec.board)
        for k in range(0, len(det.frame), 7):
            size, wT = static_tag(sim, int(det.target[k]), int(det.tag[k]))
            corners_w = transform_points(wT, tag_corners_local(size))
            np.testing.assert_allclose(det.corners[k], project(cam, W, corners_w), atol=1e-5)
            ok, rvec, tvec = cv2.solvePnP(tag_corners_local(size), det.corners[k].reshape(-1, 1, 2), cam.K, cam.dist,
                                          flags=cv2.SOLVEPNP_IPPE_SQUARE)
            assert ok
            cam_T_tag = inv_T(W) @ wT
            assert rotation_angle(rodrigues(rvec.ravel()).T @ cam_T_tag[:3, :3]) < 1e-6
            np.testing.assert_allclose(tvec.ravel(), cam_T_tag[:3, 3], atol=1e-6)
            n_checked += 1
    assert n_checked > 50


def test_noiseless_rig_detections_match_opencv(noiseless):
    sim = noiseless
    spec, rig = sim.scene.spec, sim.scene.rig
    for k in range(0, len(rig.frame), 5):
        f, v, tag = int(rig.frame[k]), int(rig.view[k]), int(rig.tag[k])
        cam = spec.cameras[spec.rig.left if v == LEFT else spec.rig.right]
        W = rig_pose(sim, f, v)
        size, wT = spec.markers[tag], marker_pose(sim, tag)
        np.testing.assert_allclose(rig.corners[k], project(cam, W, sim.truth.marker_corners_world[tag]), atol=1e-5)
        ok, rvec, tvec = cv2.solvePnP(tag_corners_local(size), rig.corners[k].reshape(-1, 1, 2), cam.K, cam.dist,
                                      flags=cv2.SOLVEPNP_IPPE_SQUARE)
        cam_T_tag = inv_T(W) @ wT
        assert ok and rotation_angle(rodrigues(rvec.ravel()).T @ cam_T_tag[:3, :3]) < 1e-6
        np.testing.assert_allclose(tvec.ravel(), cam_T_tag[:3, 3], atol=1e-6)
        # detection rules: face towards the camera, big enough
        to_cam = W[:3, 3] - wT[:3, 3]
        assert to_cam @ wT[:3, 2] / np.linalg.norm(to_cam) > np.cos(np.radians(75)) - 1e-9
        assert np.min(np.linalg.norm(rig.corners[k] - np.roll(rig.corners[k], -1, 0), axis=1)) >= 12 - 1e-6
        assert np.all(rig.corners[k] >= 0) and np.all(rig.corners[k] < [cam.width, cam.height])


def test_setup_geometry(default_small):
    sim = default_small
    spec, truth = sim.scene.spec, sim.truth
    assert spec.tag_family == "tag36h11"
    assert len(spec.board) == 24 and len(spec.markers) == 8 and set(spec.markers) <= set(spec.board)
    assert all(0.035 <= s <= 0.05 for s in spec.markers.values())
    lTr = spec.rig.left_T_right
    assert abs(np.linalg.norm(lTr[:3, 3]) - 0.12) < 0.005 and lTr[0, 3] > 0.11
    assert np.degrees(rotation_angle(lTr[:3, :3])) < 1.0
    dirs = []
    for n in spec.static_cameras:
        W = truth.world_T_static[n]
        assert 1.0 <= np.linalg.norm(W[:3, 3]) <= 1.5 and W[2, 3] > 0.5
        dirs.append(W[:3, 2])
    assert 40 <= np.degrees(np.arccos(dirs[0] @ dirs[1])) <= 70
    P = truth.world_T_left[:, :3, 3]
    r = np.hypot(P[:, 0], P[:, 1])
    assert r.min() > 0.44 and r.max() < 0.92 and P[:, 2].min() > 0.29 and P[:, 2].max() < 0.62
    sweep = np.unwrap(np.arctan2(P[:, 1], P[:, 0]))
    assert abs(sweep[-1] - sweep[0]) > np.radians(270)
    # every rig camera looks roughly at the table centre and is upright-ish
    forward = truth.world_T_left[:, :3, 2]
    to_centre = -P / np.linalg.norm(P, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", forward, to_centre) > np.cos(np.radians(20)))
    # objects rest on the table: lowest mesh point at z = 0
    for name, T in truth.world_T_object.items():
        zmin = transform_points(T, sim.meshes[name].vertices)[:, 2].min()
        assert abs(zmin) < 1e-9
        ext = sim.meshes[name].extents
        assert 0.05 <= ext.max() <= 0.25


def test_symmetries_and_keypoints():
    sim = simulate("small", seed=4, n_frames=30, continuous_object=True)
    objs = sim.scene.spec.objects
    kinds = {n: o.symmetry.type for n, o in objs.items()}
    assert sorted(kinds.values()) == ["continuous", "discrete", "none", "none"]
    for n, o in objs.items():
        kp, v = o.keypoints, np.asarray(sim.meshes[n].vertices)
        assert 8 <= len(kp) <= 12
        # keypoints lie on the mesh (they are mesh vertices)
        assert np.max(np.min(np.linalg.norm(kp[:, None] - v[None], axis=2), axis=1)) < 1e-9
        if o.symmetry.type == "discrete":
            (p,) = o.symmetry.keypoint_permutations
            assert sorted(p) == list(range(len(kp)))
            np.testing.assert_allclose(transform_points(S_Z180, kp), kp[p], atol=1e-12)
            # the mesh itself is symmetric under S
            sv = transform_points(S_Z180, v)
            assert np.max(np.min(np.linalg.norm(sv[:, None] - v[None], axis=2), axis=1)) < 1e-9
        if o.symmetry.type == "continuous":
            np.testing.assert_allclose(o.symmetry.axis, [0, 0, 1])
            np.testing.assert_allclose(o.symmetry.point, [0, 0, 0])
            # a body of revolution (64-gon): a 1/64 turn maps the vertex set onto itself
            rv = transform_points(make_T(rodrigues([0, 0, 2 * np.pi / 64]), np.zeros(3)), v)
            assert np.max(np.min(np.linalg.norm(rv[:, None] - v[None], axis=2), axis=1)) < 1e-9
            # keypoints on rims (same-height ones have the same radius) and one on the axis (the top's centre)
            r_all = np.hypot(kp[:, 0], kp[:, 1])
            on_axis = r_all < 1e-9
            assert on_axis.sum() == 1 and np.isclose(kp[on_axis, 2], kp[:, 2].max())
            for z in np.unique(np.round(kp[~on_axis, 2], 9)):
                rr = r_all[~on_axis][np.abs(kp[~on_axis, 2] - z) < 1e-9]
                assert np.ptp(rr) < 1e-9 and rr.min() > 0.02


def test_occluder_ray_cast():
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    occ = _Occluder([box])
    eye = np.array([[0.0, 0.0, 1.0]])
    near = np.array([[0.05, 0.05, 0.05]])      # top corner: visible from above
    far = np.array([[0.05, 0.05, -0.05]])      # bottom corner: behind the box
    beside = np.array([[0.2, 0.0, -0.05]])     # off the box
    assert occ.visible(eye, np.concatenate([near, far, beside]), 0.002).tolist() == [True, False, True]


# --------------------------------------------------------------------------- noise
def test_static_bias_is_shared_across_frames():
    noise = SimNoise(static_bias_px=0.25, static_jitter_px=0.05, rig_corner_px=0.0, click_px=0.0, miss_rate=0.0)
    sim = simulate("small", seed=3, noise=noise, n_frames=20)
    means, devs, first, second = [], [], [], []
    for cname in sim.scene.spec.static_cameras:
        det, cam, W = sim.scene.static[cname], sim.scene.spec.cameras[cname], sim.truth.world_T_static[cname]
        for target in (0, 1):
            for tag in np.unique(det.tag[det.target == target]):
                rows = np.flatnonzero((det.target == target) & (det.tag == tag))
                size, wT = static_tag(sim, target, int(tag))
                err = det.corners[rows] - project(cam, W, transform_points(wT, tag_corners_local(size)))[None]
                m = err.mean(axis=0)
                means.append(m.ravel())
                devs.append((err - m).ravel())
                first.append(err[0].ravel())
                second.append(err[1].ravel())
    means, devs = np.concatenate(means), np.concatenate(devs)
    assert 0.21 < np.std(means) < 0.29, np.std(means)
    assert 0.045 < np.std(devs) < 0.055, np.std(devs)
    assert np.corrcoef(np.concatenate(first), np.concatenate(second))[0, 1] > 0.9


def test_rig_noise_is_iid():
    noise = SimNoise(rig_corner_px=0.3, miss_rate=0.0)
    sim = simulate("small", seed=3, noise=noise, n_frames=60)
    spec, rig = sim.scene.spec, sim.scene.rig
    err = {}
    for k in range(len(rig.frame)):
        f, v, tag = int(rig.frame[k]), int(rig.view[k]), int(rig.tag[k])
        cam = spec.cameras[spec.rig.left if v == LEFT else spec.rig.right]
        err[(f, v, tag)] = rig.corners[k] - project(cam, rig_pose(sim, f, v), sim.truth.marker_corners_world[tag])
    e = np.array(list(err.values()))
    assert 0.28 < np.std(e) < 0.32
    pairs = [(err[k].ravel(), err[(k[0] + 1, k[1], k[2])].ravel()) for k in err if (k[0] + 1, k[1], k[2]) in err]
    a, b = np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.1


def test_miss_rate():
    sim = simulate("small", seed=5, noise=SimNoise(miss_rate=0.2), n_frames=20)
    n = PRESETS["small"].n_static
    board = sum(int(np.sum(d.target == 0)) for d in sim.scene.static.values())
    assert 0.72 < board / (2 * n * 24) < 0.88


# --------------------------------------------------------------------------- rig frames, clicks
def test_most_rig_frames_valid_and_annotated_frames(default_small):
    sim = default_small
    rig, ann = sim.scene.rig, sim.scene.annotations
    nfr = len(rig.frame_numbers)
    per_view = np.stack([np.bincount(rig.frame[rig.view == v], minlength=nfr) for v in (LEFT, RIGHT)])
    valid = per_view.max(axis=0) >= 2        # where the simulator clicks: >= 2 tags in one view
    assert valid.mean() > 0.85
    noise = sim.truth.extra["noise"]
    # the count it reports is the solver's rule (distinct markers or corners over both views)
    from stereobj_ba.measurements import valid_rig_frames
    from stereobj_ba.recipe import load_recipe
    solver_valid, _ = valid_rig_frames(sim.scene, load_recipe("default"), np.ones(len(rig.tag), bool))
    assert noise["valid_rig_frames"] == len(solver_valid) >= int(valid.sum())
    assert set(noise["annotated_frames"]) == set(sim.scene.spec.objects)
    for obj, frames in noise["annotated_frames"].items():
        assert len(frames) == PRESETS["small"].n_annotated == len(set(frames))
        assert all(valid[f] for f in frames)
        sel = ann.object == obj
        assert set(ann.frame[sel].tolist()) == set(frames)
        n_kp = len(sim.scene.spec.objects[obj].keypoints)
        for f in frames:
            n_left = np.sum(sel & (ann.frame == f) & (ann.view == LEFT))
            assert n_left >= 0.6 * n_kp
    # right view clicked in about RIGHT_CLICK_P of the annotated frames
    sets = {(str(o), int(f)) for o, f in zip(ann.object, ann.frame)}
    right = {(str(o), int(f)) for o, f, v in zip(ann.object, ann.frame, ann.view) if v == RIGHT}
    assert 0.3 < len(right) / len(sets) < 0.9, RIGHT_CLICK_P


def test_noiseless_clicks_reproject(noiseless):
    ann = noiseless.scene.annotations
    assert len(ann) > 50
    for i in range(len(ann)):
        np.testing.assert_allclose(ann.uv[i], true_click_uv(noiseless, i), atol=1e-5)


def test_continuous_object_clicks_use_a_random_phase_per_frame():
    sim = simulate("small", seed=9, noise=SimNoise.noiseless(), n_frames=60, continuous_object=True)
    phases = sim.truth.extra["noise"]["continuous_phase"]
    (obj,) = phases
    assert sim.scene.spec.objects[obj].symmetry.type == "continuous"
    assert set(phases[obj]) == {str(f) for f in sim.truth.extra["noise"]["annotated_frames"][obj]}
    assert len(set(phases[obj].values())) > 1
    ann = sim.scene.annotations
    assert np.sum(ann.object == obj) > 20
    for i in range(len(ann)):
        np.testing.assert_allclose(ann.uv[i], true_click_uv(sim, i), atol=1e-5)
    # the turned keypoints are still points of the (revolved) mesh: they are mesh vertices
    v = np.asarray(sim.meshes[obj].vertices)
    kp = sim.scene.spec.objects[obj].keypoints
    for phi in phases[obj].values():
        turned = transform_points(make_T(rodrigues([0, 0, phi]), np.zeros(3)), kp)
        assert np.max(np.min(np.linalg.norm(turned[:, None] - v[None], axis=2), axis=1)) < 1e-9


def test_swapped_sets_are_the_twin_pose():
    noise = SimNoise(**{**SimNoise.noiseless().__dict__, "swapped_symmetric_fraction": 0.5})
    sim = simulate("small", seed=6, noise=noise, n_frames=80)
    info = sim.truth.extra["noise"]
    sym = [n for n, o in sim.scene.spec.objects.items() if o.symmetry.type == "discrete"]
    assert len(sym) == 1
    sets = info["swapped_sets"]
    assert len(sets) == round(0.5 * len(info["annotated_frames"][sym[0]]))
    p = sim.scene.spec.objects[sym[0]].symmetry.keypoint_permutations[0].tolist()
    assert all(s["object"] == sym[0] and s["permutation"] == p for s in sets)
    twin = frozenset((s["object"], s["frame"]) for s in sets)
    ann = sim.scene.annotations
    n_twin = 0
    for i in range(len(ann)):
        np.testing.assert_allclose(ann.uv[i], true_click_uv(sim, i, twin), atol=1e-5)
        if (str(ann.object[i]), int(ann.frame[i])) in twin:
            n_twin += 1
            # ... and not where the true pose would put that label
            assert np.linalg.norm(ann.uv[i] - true_click_uv(sim, i)) > 1.0
    assert n_twin > 10


def test_outlier_clicks():
    noise = SimNoise(**{**SimNoise.noiseless().__dict__, "outlier_click_fraction": 0.1})
    sim = simulate("small", seed=6, noise=noise, n_frames=60)
    ann, info = sim.scene.annotations, sim.truth.extra["noise"]
    lines = set(info["outlier_lines"])
    assert len(lines) == round(0.1 * len(ann)) > 0
    for i in range(len(ann)):
        d = np.linalg.norm(ann.uv[i] - true_click_uv(sim, i))
        if int(ann.line[i]) in lines:
            assert 15 - 1e-6 <= d <= 60 + 1e-6
        else:
            assert d < 1e-5


def test_click_noise_level(default_small):
    ann = default_small.scene.annotations
    err = np.array([ann.uv[i] - true_click_uv(default_small, i) for i in range(len(ann))])
    assert 0.85 < np.std(err) < 1.15


# --------------------------------------------------------------------------- files
def test_written_scene_round_trips_and_is_small(default_small, tmp_path):
    out = write_scene(default_small, tmp_path / "scene")
    assert out == tmp_path / "scene"
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    assert size < 2_000_000, size
    scene = load_scene(out)
    for f in ("spec", "static", "rig", "annotations"):
        assert getattr(scene, f) == getattr(default_small.scene, f), f
    truth = load_ground_truth(out / "ground_truth.json")
    assert truth == default_small.truth
    noise = truth.extra["noise"]
    for key in ("preset", "seed", "static_bias_px", "static_jitter_px", "rig_corner_px", "click_px", "miss_rate",
                "right_click_p", "outlier_clicks", "outlier_px", "outlier_lines", "swapped_symmetric",
                "swapped_sets", "annotated_frames"):
        assert key in noise
    assert noise["preset"] == "small" and noise["seed"] == 1
    for name, obj in scene.spec.objects.items():
        m = trimesh.load(out / obj.model, force="mesh", process=False)
        np.testing.assert_allclose(m.vertices, default_small.meshes[name].vertices, atol=1e-7)
        assert np.array_equal(m.faces, default_small.meshes[name].faces)


def test_paperlike_shape_and_speed():
    t0 = time.perf_counter()
    sim = simulate("paperlike", seed=0)
    dt = time.perf_counter() - t0
    assert dt < 30
    spec, truth = sim.scene.spec, sim.truth
    assert len(truth.rig_frames) == 2100 and len(spec.objects) == 5
    assert all(len(d.frame_numbers) == 300 for d in sim.scene.static.values())
    assert all(len(v) == 20 for v in truth.extra["noise"]["annotated_frames"].values())


def test_the_reported_valid_frame_count_is_the_solvers_rule():
    """With half the tags missed, frames with one tag in each view (8 corners: valid) are common; the simulator
    had counted tags per view and reported fewer valid frames than the solver finds."""
    from stereobj_ba.measurements import valid_rig_frames
    from stereobj_ba.recipe import load_recipe
    sim = simulate("small", seed=2, noise=SimNoise(miss_rate=0.6), n_frames=60)
    rig = sim.scene.rig
    solver_valid, _ = valid_rig_frames(sim.scene, load_recipe("default"), np.ones(len(rig.tag), bool))
    nfr = len(rig.frame_numbers)
    per_view = np.stack([np.bincount(rig.frame[rig.view == v], minlength=nfr) for v in (LEFT, RIGHT)])
    assert len(solver_valid) > int((per_view.max(axis=0) >= 2).sum())      # the case is there
    assert sim.truth.extra["noise"]["valid_rig_frames"] == len(solver_valid)
    for frames in sim.truth.extra["noise"]["annotated_frames"].values():    # clicks still go to >= 2 tags a view
        assert all(per_view[:, f].max() >= 2 for f in frames)
