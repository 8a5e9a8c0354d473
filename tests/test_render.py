"""Rendered images: tag geometry through the true lens, corner order, layout of images/, determinism.

A few frames of a small simulated scene are rendered once per module. OpenCV's
ArucoDetector (tag36h11, SUBPIX refinement) must find the tags with their ids
and corners at the true raw pixels of images/truth_corners.json.

Why two looks: a real camera blurs in linear light and then applies a gamma;
that moves every detected corner of a black-bordered tag inward (towards the
dark side of each edge). With the default look (gamma 2.0-2.4, blur sigma
0.5-1.2 px) OpenCV's SUBPIX corners sit ~0.8 px inside the true corners (the
render itself is exact: AprilTag 3's edge-fitted corners on a gamma-1 render
are within ~0.1 px). The < 0.5 px corner check therefore runs on a linear
(gamma 1), lightly blurred render; the default look is checked for recall and
for the absence of any offset common to all corners (a half-pixel convention
error would show there).
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereobj_ba.camera import CameraModel
from stereobj_ba.frames import inv_T, make_T, rodrigues, tag_corners_local, transform_points
from stereobj_ba.render import project_tag_corners, render_scene_images, render_tag_image, tag_pattern
from stereobj_ba.simulate import simulate

SEED = 3
RIG = [0, 7, 14, 19]
SUBSET = {"rig": RIG, "static_1": [0, 30], "static_2": [5, 45, 46]}


@pytest.fixture(scope="module")
def sim():
    return simulate("small", SEED, n_frames=20)


@pytest.fixture(scope="module")
def linear_render(sim, tmp_path_factory):
    out = tmp_path_factory.mktemp("linear")
    res = render_scene_images(sim, out, frames=SUBSET, seed=11, workers=1, gamma=1.0, blur_px=0.6)
    return out, res


@pytest.fixture(scope="module")
def default_render(sim, tmp_path_factory):
    out = tmp_path_factory.mktemp("default")
    res = render_scene_images(sim, out, frames=SUBSET, seed=11, workers=2)
    return out, res


def _aruco():
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params)


def _detectable(sim) -> dict[str, set[int]]:
    """image key -> tags the simulator found unoccluded, facing and inside (its detections, misses aside)."""
    out = {}
    rig = sim.scene.rig
    for view, name in ((0, "left"), (1, "right")):
        for f in RIG:
            sel = (rig.frame == f) & (rig.view == view)
            out[f"rig/{name}/{f:06d}"] = {int(t) for t in rig.tag[sel]}
    for cam in ("static_1", "static_2"):
        det = sim.scene.static[cam]
        for f in SUBSET[cam]:
            out[f"{cam}/{f:06d}"] = {int(t) for t in det.tag[det.frame == f]}
    return out


def _score(out: Path, truth: dict, detectable: dict[str, set[int]], min_side: float = 20.0):
    det = _aruco()
    n_cand = n_found = n_wrong = 0
    err, vec = [], []
    for key, tags in truth.items():
        img = cv2.imread(str(out / "images" / f"{key}.png"), cv2.IMREAD_GRAYSCALE)
        corners, ids, _ = det.detectMarkers(img)
        found = {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}
        n_wrong += len(set(found) - {int(k) for k in tags})
        for k, uv in tags.items():
            uv = np.asarray(uv)
            side = np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1).min()
            if side >= min_side and int(k) in detectable.get(key, set()):
                n_cand += 1
                n_found += int(k) in found
            if int(k) in found:
                e = found[int(k)] - uv
                err += list(np.linalg.norm(e, axis=1))
                vec += list(e)
    return n_cand, n_found, n_wrong, np.array(err), np.array(vec)


def test_aruco_finds_tags_at_true_corners(sim, linear_render):
    out, res = linear_render
    n_cand, n_found, n_wrong, err, _ = _score(out, res["truth_corners"], _detectable(sim))
    assert n_cand >= 40, n_cand
    assert n_found / n_cand >= 0.9, (n_found, n_cand)
    assert n_wrong == 0
    # corner order and geometry: a wrong order or lens would give errors of many pixels
    assert np.median(err) < 0.5, np.median(err)
    assert np.percentile(err, 95) < 2.0, np.percentile(err, 95)


def test_default_look_recall_and_no_common_offset(sim, default_render):
    out, res = default_render
    n_cand, n_found, n_wrong, err, vec = _score(out, res["truth_corners"], _detectable(sim))
    assert n_found / n_cand >= 0.8, (n_found, n_cand)
    assert n_wrong == 0
    assert np.median(err) < 1.2, np.median(err)          # the inward blur+gamma bias, bounded
    assert np.linalg.norm(vec.mean(axis=0)) < 0.15, vec.mean(axis=0)   # but no shift shared by all corners


def test_apriltag3_corners_within_a_tenth_of_a_pixel(linear_render):
    pytest.importorskip("pupil_apriltags")
    from stereobj_ba.detect import _apriltag_class
    out, res = linear_render
    # the library's own Detector, with its destructor's order fixed (pupil-apriltags 1.0.4 frees the family
    # first and then reads it: it segfaulted the suite at this test's teardown)
    det = _apriltag_class()(families="tag36h11", quad_decimate=1.0, refine_edges=True)
    err = []
    for key, tags in res["truth_corners"].items():
        img = cv2.imread(str(out / "images" / f"{key}.png"), cv2.IMREAD_GRAYSCALE)
        for d in det.detect(img):
            if str(d.tag_id) in tags:
                # AprilTag: pixel centres at +0.5 and corners listed TR, TL, BL, BR of the upright tag
                e = (d.corners[[1, 0, 3, 2]] - 0.5) - np.asarray(tags[str(d.tag_id)])
                err += list(np.linalg.norm(e, axis=1))
    assert len(err) >= 100
    assert np.median(err) < 0.2, np.median(err)


def test_corner_order_matches_the_contract_at_every_rotation():
    """Corner 0 reported by ArucoDetector is tag_corners_local's corner 0 (TL of the upright tag), whatever the yaw."""
    K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])
    cam = CameraModel("c", 640, 480, K, np.array([-0.2, 0.05, 0.001, -0.001, 0.0]))
    det = _aruco()
    rng = np.random.default_rng(0)
    for k, yaw in enumerate([0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi, 0.7, -2.2]):
        # a camera 0.5 m above a face-up tag, image x along world x (so yaw 0 shows the tag upright)
        world_T_cam = make_T(rodrigues(np.array([0.0, 0.0, 0.0])) @ np.diag([1.0, -1.0, -1.0]), [0.01, -0.02, 0.5])
        tag = (k + 3, 0.06, make_T(rodrigues(np.array([0.0, 0.1, yaw])), [0.03, 0.02, 0.0]))
        cam_T_world = inv_T(world_T_cam)
        img = render_tag_image(cam, cam_T_world, [tag], rng, background=np.full((480, 640), 120, np.uint8))
        corners, ids, _ = det.detectMarkers(img)
        assert ids is not None and ids.ravel().tolist() == [k + 3]
        truth = project_tag_corners(cam, cam_T_world, [tag])[k + 3]
        assert np.abs(corners[0].reshape(4, 2) - truth).max() < 1.5
        if yaw == 0.0:   # upright: corner 0 is the top-left in the image
            c = corners[0].reshape(4, 2)
            assert c[0, 0] < c[1, 0] and c[0, 1] < c[3, 1]


def test_tag_pattern_is_opencvs_marker_with_black_border():
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    p = tag_pattern(5)
    assert p.shape == (8, 8)
    assert np.array_equal(p, (cv2.aruco.generateImageMarker(d, 5, 8) > 127).astype(np.uint8))
    assert not p[0].any() and not p[-1].any() and not p[:, 0].any() and not p[:, -1].any()
    assert p[1:-1, 1:-1].any()


def _png_header(path: Path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    w, h, depth, color = struct.unpack(">IIBB", data[16:26])
    return w, h, depth, color


def test_images_land_where_the_contract_says(sim, default_render):
    out, res = default_render
    root = out / "images"
    expected = {f"rig/{v}/{f:06d}.png" for v in ("left", "right") for f in RIG}
    expected |= {f"{c}/{f:06d}.png" for c in ("static_1", "static_2") for f in SUBSET[c]}
    expected |= {"static_1/targets.json", "static_2/targets.json", "truth_corners.json"}
    written = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}
    assert written == expected
    assert res["images"] == len(expected) - 3
    assert set(res["truth_corners"]) == {e[:-4] for e in expected if e.endswith(".png")}
    assert json.loads((root / "truth_corners.json").read_text()) == res["truth_corners"]
    spec = sim.scene.spec
    for rel in expected:
        if not rel.endswith(".png"):
            continue
        cam = spec.cameras[rel.split("/")[1] if rel.startswith("rig/") else rel.split("/")[0]]
        w, h, depth, color = _png_header(root / rel)
        assert (w, h, depth, color) == (cam.width, cam.height, 8, 0)       # 8-bit greyscale
        img = cv2.imread(str(root / rel), cv2.IMREAD_UNCHANGED)
        assert img.shape == (cam.height, cam.width) and img.dtype == np.uint8
        assert 20 < img.std() and img.min() < 60 and img.max() > 170       # a photo, not a blank
    for c in ("static_1", "static_2"):
        det = sim.scene.static[c]
        board = det.frame_numbers[det.frame_targets == 0]
        markers = det.frame_numbers[det.frame_targets == 1]
        targets = json.loads((root / c / "targets.json").read_text())
        assert targets == {"board": [int(board.min()), int(board.max())],
                           "markers": [int(markers.min()), int(markers.max())]}
        assert targets == {"board": [0, 29], "markers": [30, 59]}


def test_truth_corners_are_the_projected_tags(sim, default_render):
    _, res = default_render
    truth, spec = sim.truth, sim.scene.spec
    left_T_right = spec.rig.left_T_right
    n_listed = 0
    for f in RIG:
        i = int(np.searchsorted(truth.rig_frames, f))
        for view, T in (("left", truth.world_T_left[i]), ("right", truth.world_T_left[i] @ left_T_right)):
            cam = spec.cameras[view]
            listed = res["truth_corners"][f"rig/{view}/{f:06d}"]
            for tag, corners_w in truth.marker_corners_world.items():
                cp = transform_points(inv_T(T), corners_w)
                uv = cam.project(cp)
                inside = (np.all(cp[:, 2] > 0.05) and np.all(uv >= 0) and np.all(uv[:, 0] <= cam.width - 1)
                          and np.all(uv[:, 1] <= cam.height - 1))
                assert (str(tag) in listed) == inside, (f, view, tag)
                if inside:
                    np.testing.assert_allclose(listed[str(tag)], uv, atol=1e-5)
                    n_listed += 1
    assert n_listed >= 20
    # static board frames list board tags (all 24 are in view), marker frames the markers
    board = res["truth_corners"]["static_1/000000"]
    assert set(board) == {str(i) for i in spec.board}
    world_c = transform_points(spec.board[7].world_T_tag, tag_corners_local(spec.board[7].size))
    uv = spec.cameras["static_1"].project(transform_points(inv_T(truth.world_T_static["static_1"]), world_c))
    np.testing.assert_allclose(board["7"], uv, atol=1e-5)
    assert set(res["truth_corners"]["static_1/000030"]) <= {str(i) for i in spec.markers}


def test_deterministic_whatever_the_workers(sim, default_render, tmp_path):
    out, _ = default_render
    subset = {"rig": [7, 19], "static_2": [45]}
    again = render_scene_images(sim, tmp_path / "again", frames=subset, seed=11, workers=1)
    assert again["images"] == 5
    for rel in ("rig/left/000007.png", "rig/right/000019.png", "static_2/000045.png"):
        assert (tmp_path / "again" / "images" / rel).read_bytes() == (out / "images" / rel).read_bytes(), rel
    other = render_scene_images(sim, tmp_path / "other", frames={"rig": [7]}, seed=12, workers=1)
    assert other["images"] == 2
    assert ((tmp_path / "other" / "images" / "rig/left/000007.png").read_bytes()
            != (out / "images" / "rig/left/000007.png").read_bytes())


def test_static_frames_differ_only_by_noise(default_render):
    """A tripod camera: two frames of one target differ by sensor noise only; board and marker frames by content."""
    out, _ = default_render

    def img(rel):
        return cv2.imread(str(out / "images" / rel), cv2.IMREAD_GRAYSCALE).astype(float)

    same = img("static_2/000045.png") - img("static_2/000046.png")
    other = img("static_2/000045.png") - img("static_2/000005.png")
    assert abs(same.mean()) < 4.0, same.mean()          # at most a 1 % flicker
    assert 2.0 < same.std() < 9.0, same.std()           # sensor noise (2-4 grey levels + shot), not a copy
    assert other.std() > 2 * same.std(), (other.std(), same.std())


def test_bad_requests_are_refused(sim, tmp_path):
    with pytest.raises(ValueError, match="unknown streams"):
        render_scene_images(sim, tmp_path, frames={"static_9": [0]}, workers=1)
    with pytest.raises(ValueError, match="not frames of the scene"):
        render_scene_images(sim, tmp_path, frames={"static_1": [999]}, workers=1)
    with pytest.raises(ValueError, match="no true pose"):
        render_scene_images(sim, tmp_path, frames={"rig": [20]}, workers=1)


def test_a_tag_seen_from_behind_is_neither_drawn_nor_listed_in_the_truth():
    """The truth lists the tags the renderer draws: one turned face-down under the camera is not drawn (the
    printed face is away), so it is not listed either (before: listed, and counted as missed by every detector)."""
    K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])
    cam = CameraModel("c", 640, 480, K, np.zeros(5))
    world_T_cam = make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.5])
    cam_T_world = inv_T(world_T_cam)
    up = (3, 0.06, make_T(np.eye(3), [-0.06, 0.0, 0.0]))
    down = (5, 0.06, make_T(rodrigues(np.array([np.pi, 0.0, 0.0])), [0.06, 0.0, 0.0]))
    truth = project_tag_corners(cam, cam_T_world, [up, down])
    assert sorted(truth) == [3]
    img = render_tag_image(cam, cam_T_world, [up, down], np.random.default_rng(0),
                           background=np.full((480, 640), 120, np.uint8))
    _, ids, _ = _aruco().detectMarkers(img)
    assert ids is not None and ids.ravel().tolist() == [3]


def test_a_failing_render_worker_is_one_line_naming_the_file(sim, tmp_path):
    """A worker that cannot write an image (here: a directory where the PNG goes) fails the render with one line
    naming the file, as the in-process render does (before: a RuntimeError with every worker's traceback)."""
    from stereobj_ba.errors import StereoObjBAError
    (tmp_path / "images" / "rig" / "left" / "000007.png").mkdir(parents=True)
    with pytest.raises(StereoObjBAError) as e:
        render_scene_images(sim, tmp_path, frames={"rig": [0, 7, 14, 19]}, seed=11, workers=2)
    msg = str(e.value)
    assert "\n" not in msg and "images/rig/left/000007.png" in msg and msg.startswith("rendering failed: "), msg
