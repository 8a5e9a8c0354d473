"""Frame conventions against OpenCV and GTSAM: a_T_b, tag corners, Kabsch, SE(3) Exp/Log, Rodrigues."""
from __future__ import annotations

import cv2
import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stereobj_ba.frames import (
    inv_T,
    is_rigid,
    kabsch,
    log_rotation,
    make_T,
    project_to_rotation,
    rodrigues,
    rotation_angle,
    se3_exp,
    se3_log,
    tag_corners_local,
    transform_points,
)

# ----------------------------------------------------------------------------- strategies
_unit = st.lists(st.floats(-1, 1), min_size=3, max_size=3).map(np.array).filter(lambda v: np.linalg.norm(v) > 0.1)
_angle = st.one_of(st.just(0.0), st.floats(1e-12, 1e-5), st.floats(0.0, np.pi - 1e-3))
rotvecs = st.builds(lambda a, th: a / np.linalg.norm(a) * th, _unit, _angle)
vecs = st.lists(st.floats(-5, 5), min_size=3, max_size=3).map(np.array)
tangents = st.builds(lambda w, v: np.r_[w, v], rotvecs, vecs)
poses = st.builds(lambda w, t: make_T(rodrigues(w), t), rotvecs, vecs)

K = np.array([[800.0, 0.0, 320.0], [0.0, 810.0, 240.0], [0.0, 0.0, 1.0]])


def pinhole(cam_p, K=K):
    return cam_p[:, :2] / cam_p[:, 2:] @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2]


# ----------------------------------------------------------------------------- a_T_b
def test_a_T_b_is_opencv_camera_from_world():
    """camera_T_world maps world points into the camera: it is OpenCV's (rvec, tvec) of solvePnP/projectPoints."""
    rng = np.random.default_rng(0)
    rvec, tvec = np.array([0.3, -0.2, 0.1]), np.array([0.05, -0.1, 1.5])
    camera_T_world = make_T(cv2.Rodrigues(rvec)[0], tvec)
    world_p = rng.uniform(-0.3, 0.3, (10, 3))
    expected, _ = cv2.projectPoints(world_p, rvec, tvec, K, None)
    got = pinhole(transform_points(camera_T_world, world_p))
    np.testing.assert_allclose(got, expected.reshape(-1, 2), atol=1e-9)
    # world_T_camera is the camera's pose in the world: its translation is the camera centre
    world_T_camera = inv_T(camera_T_world)
    centre = -cv2.Rodrigues(rvec)[0].T @ tvec
    np.testing.assert_allclose(world_T_camera[:3, 3], centre, atol=1e-12)
    np.testing.assert_allclose(transform_points(camera_T_world, centre[None]), 0, atol=1e-12)
    # and solvePnP on those pixels gives camera_T_world back
    ok, r, t = cv2.solvePnP(world_p, expected, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    np.testing.assert_allclose(make_T(cv2.Rodrigues(r)[0], t.ravel()), camera_T_world, atol=1e-6)


def test_composition_order():
    rng = np.random.default_rng(1)
    a_T_b, b_T_c = (make_T(rodrigues(rng.normal(size=3)), rng.normal(size=3)) for _ in range(2))
    c_p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(transform_points(a_T_b @ b_T_c, c_p),
                               transform_points(a_T_b, transform_points(b_T_c, c_p)), atol=1e-12)
    stack = np.stack([a_T_b, b_T_c])
    np.testing.assert_allclose(transform_points(stack, np.stack([c_p, c_p]))[1], transform_points(b_T_c, c_p))


# ----------------------------------------------------------------------------- tag corners
FACING = np.diag([1.0, -1.0, -1.0])      # camera_R_tag of an upright tag seen head-on: x right, y up, z to the viewer


def test_tag_corners_local_values():
    c = tag_corners_local(0.1)
    np.testing.assert_array_equal(c, [[-0.05, 0.05, 0], [0.05, 0.05, 0], [0.05, -0.05, 0], [-0.05, -0.05, 0]])


def test_tag_corners_image_order_upright_head_on():
    camera_T_tag = make_T(FACING, [0.02, -0.01, 0.8])
    obj = tag_corners_local(0.08)
    uv, _ = cv2.projectPoints(obj, cv2.Rodrigues(camera_T_tag[:3, :3])[0], camera_T_tag[:3, 3], K, None)
    tl, tr, br, bl = uv.reshape(-1, 2)
    assert tr[0] > tl[0] and abs(tr[1] - tl[1]) < 1e-9          # TL -> TR: u increases
    assert br[1] > tr[1] and abs(br[0] - tr[0]) < 1e-9          # TR -> BR: v increases (down the image)
    assert bl[0] < br[0] and bl[1] > tl[1]
    assert np.argmin(uv.reshape(-1, 2).sum(1)) == 0              # TL is the image's top-left
    # z out of the face towards the viewer: the tag normal points at the camera
    normal_in_cam = camera_T_tag[:3, :3] @ [0, 0, 1]
    assert normal_in_cam @ (-camera_T_tag[:3, 3]) > 0


@pytest.mark.parametrize("seed", range(5))
def test_ippe_square_recovers_camera_T_tag(seed):
    rng = np.random.default_rng(seed)
    tilt = rodrigues(rng.uniform(-0.5, 0.5, 3))
    camera_T_tag = make_T(FACING @ tilt, [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.5, 1.5)])
    s = rng.uniform(0.03, 0.1)
    obj = tag_corners_local(s)
    uv = pinhole(transform_points(camera_T_tag, obj))
    ok, r, t = cv2.solvePnP(obj, uv, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    assert ok
    est = make_T(cv2.Rodrigues(r)[0], t.ravel())
    np.testing.assert_allclose(est, camera_T_tag, atol=1e-6)


def _tag_image(tag_id=7, side=240, pad=80):
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    img = cv2.aruco.generateImageMarker(d, tag_id, side)
    return np.pad(img, pad, constant_values=255), d


def _detect(img, d):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(d, params).detectMarkers(img)
    ids = np.asarray(ids).ravel()            # (n, 1) in OpenCV 4, (n,) in OpenCV 5
    assert len(ids) == 1
    return int(ids[0]), np.asarray(corners[0], float).reshape(4, 2)


def test_aruco_detection_order_is_tag_corners_local_order():
    img, d = _tag_image()
    n = img.shape[0]                                      # 400: marker pixels 80..319, outer edge at 79.5 / 319.5
    tid, det = _detect(img, d)
    assert tid == 7
    # a camera that sees this image head-on: f = 1000 px, tag side 0.24 m at 1 m -> 240 px
    Kc = np.array([[1000.0, 0, (n - 1) / 2], [0, 1000.0, (n - 1) / 2], [0, 0, 1]])
    expected = pinhole(transform_points(make_T(FACING, [0, 0, 1.0]), tag_corners_local(0.24)), Kc)
    np.testing.assert_allclose(expected, [[79.5, 79.5], [319.5, 79.5], [319.5, 319.5], [79.5, 319.5]])
    np.testing.assert_allclose(det, expected, atol=1.5)            # TL first, clockwise in the image
    ok, r, t = cv2.solvePnP(tag_corners_local(0.24), det, Kc, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    np.testing.assert_allclose(make_T(cv2.Rodrigues(r)[0], t.ravel()), make_T(FACING, [0, 0, 1.0]), atol=0.01)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_aruco_order_follows_the_tag_not_the_image(k):
    """Rotate the printed tag in the image: the first detected corner is still the tag's own top-left."""
    img, d = _tag_image()
    n = img.shape[0]
    _, upright = _detect(img, d)
    _, det = _detect(np.ascontiguousarray(np.rot90(img, k)), d)
    rot = upright.copy()
    for _ in range(k):                                    # np.rot90 (CCW): pixel (u, v) -> (v, n - 1 - u)
        rot = np.c_[rot[:, 1], n - 1 - rot[:, 0]]
    np.testing.assert_allclose(det, rot, atol=0.5)
    # same thing from the model: the tag rotated CCW in the image is Rz(-k*90deg) in the (y-down) camera frame
    phi = -k * np.pi / 2
    Rz = np.array([[np.cos(phi), -np.sin(phi), 0], [np.sin(phi), np.cos(phi), 0], [0, 0, 1]])
    Kc = np.array([[1000.0, 0, (n - 1) / 2], [0, 1000.0, (n - 1) / 2], [0, 0, 1]])
    expected = pinhole(transform_points(make_T(Rz @ FACING, [0, 0, 1.0]), tag_corners_local(0.24)), Kc)
    np.testing.assert_allclose(det, expected, atol=1.5)


def test_aruco_detection_of_tilted_tag_matches_projection():
    img, d = _tag_image(tag_id=3, pad=0)
    side = img.shape[0]
    camera_T_tag = make_T(FACING @ rodrigues([0.4, -0.3, 0.2]), [0.01, -0.02, 0.6])
    Kc = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])
    expected = pinhole(transform_points(camera_T_tag, tag_corners_local(0.1)), Kc)
    src = np.array([[-0.5, -0.5], [side - 0.5, -0.5], [side - 0.5, side - 0.5], [-0.5, side - 0.5]], np.float32)
    Hm = cv2.getPerspectiveTransform(src + 0.5, expected.astype(np.float32) + 0.5)   # on pixel-edge coordinates
    view = cv2.warpPerspective(img, Hm, (640, 480), flags=cv2.INTER_LINEAR, borderValue=255)
    tid, det = _detect(view, d)
    assert tid == 3
    np.testing.assert_allclose(det, expected, atol=1.5)


# ----------------------------------------------------------------------------- rigid helpers
@settings(max_examples=60, deadline=None)
@given(T=poses, seed=st.integers(0, 2**32 - 1), n=st.integers(3, 30), weighted=st.booleans())
def test_kabsch_recovers_rigid_transform(T, seed, n, weighted):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * rng.uniform(0.05, 2.0)
    w = rng.uniform(0.1, 3.0, n) if weighted else None
    dst = transform_points(T, src)
    est = kabsch(src, dst, w)
    assert is_rigid(est)
    np.testing.assert_allclose(est, T, atol=1e-8)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(8, 3))
    dst = src * [1, 1, -1]              # mirrored: the best proper rotation, not the reflection
    est = kabsch(src, dst)
    assert np.linalg.det(est[:3, :3]) > 0 and is_rigid(est)


def test_kabsch_weights_matter():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(6, 3))
    T = make_T(rodrigues([0.1, 0.2, 0.3]), [1, 2, 3])
    dst = transform_points(T, src)
    dst[0] += 5.0                       # an outlier
    w = np.r_[1e-12, np.ones(5)]
    np.testing.assert_allclose(kabsch(src, dst, w), T, atol=1e-8)
    assert np.abs(kabsch(src, dst) - T).max() > 0.1


@settings(max_examples=80, deadline=None)
@given(T=poses)
def test_inv_T(T):
    Ti = inv_T(T)
    np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(Ti, gtsam.Pose3(T).inverse().matrix(), atol=1e-12)
    np.testing.assert_allclose(inv_T(np.stack([T, Ti]))[1], T, atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(xi=tangents)
def test_se3_exp_matches_gtsam(xi):
    # 1e-7 rather than ~1e-14: see test_se3_exp_small_angle_precision (error up to ~th*|v|/2 near th=1e-8)
    np.testing.assert_allclose(se3_exp(xi), gtsam.Pose3.Expmap(xi).matrix(), atol=1e-7, rtol=0)
    if np.linalg.norm(xi[:3]) > 1e-3 or np.linalg.norm(xi[:3]) == 0:
        np.testing.assert_allclose(se3_exp(xi), gtsam.Pose3.Expmap(xi).matrix(), atol=1e-12, rtol=0)


def test_se3_exp_small_angle_precision():
    for th in (1e-9, 1e-8, 3e-8, 1e-7, 1e-6):
        xi = np.r_[0.0, th, 0.0, 0.3, 0.2, 1.0]
        np.testing.assert_allclose(se3_exp(xi), gtsam.Pose3.Expmap(xi).matrix(), atol=1e-12, rtol=0)


@pytest.mark.parametrize("th", [1e-9, 3e-8, 1e-6, 1e-5])
def test_se3_log_small_angle(th):
    xi = np.r_[0.0, th, 0.0, 0.3, 0.2, 1.0]
    got = se3_log(gtsam.Pose3.Expmap(xi).matrix())
    np.testing.assert_allclose(got, xi, atol=1e-9, rtol=0)


_big_angle = st.one_of(st.just(0.0), st.floats(1e-3, np.pi - 1e-3))
_log_tangents = st.builds(lambda a, th, v: np.r_[a / np.linalg.norm(a) * th, v], _unit, _big_angle, vecs)


@settings(max_examples=150, deadline=None)
@given(xi=_log_tangents)                 # small non-zero angles: see test_se3_log_small_angle
def test_se3_log_matches_gtsam(xi):
    T = gtsam.Pose3.Expmap(xi).matrix()
    got = se3_log(T)
    # the exact answer is xi itself (angles below pi); near pi GTSAM's own Logmap loses ~1e-8,
    # so it is only a looser cross-check
    np.testing.assert_allclose(got, xi, atol=1e-8)
    np.testing.assert_allclose(got, gtsam.Pose3.Logmap(gtsam.Pose3(T)), atol=1e-6)
    np.testing.assert_allclose(got, xi, atol=1e-8)


def test_se3_exp_log_batched_and_tiny():
    xis = np.array([[0, 0, 0, 1, 2, 3], [1e-13, 0, 0, 0, 0, 1], [0.1, 0.2, -0.3, 0.4, -0.5, 0.6]], float)
    T = se3_exp(xis)
    assert T.shape == (3, 4, 4)
    for x, Ti in zip(xis, T):
        np.testing.assert_allclose(Ti, gtsam.Pose3.Expmap(x).matrix(), atol=1e-12)
    np.testing.assert_allclose(se3_log(T), xis, atol=1e-12)


def test_se3_log_near_pi():
    for th in (np.pi - 1e-3, np.pi - 1e-5, np.pi - 1e-7):
        xi = np.r_[np.array([0.6, 0.0, 0.8]) * th, 0.3, -0.2, 0.1]
        np.testing.assert_allclose(se3_log(gtsam.Pose3.Expmap(xi).matrix()), xi, atol=1e-6)


@settings(max_examples=100, deadline=None)
@given(w=rotvecs)
def test_rodrigues_matches_cv2(w):
    R = rodrigues(w)
    np.testing.assert_allclose(R, cv2.Rodrigues(w)[0], atol=1e-12)
    np.testing.assert_allclose(R, gtsam.Rot3.Expmap(w).matrix(), atol=1e-12)
    np.testing.assert_allclose(log_rotation(R), w, atol=1e-9)
    if np.linalg.norm(w) > 1e-4:                  # cv2.Rodrigues(R) rounds tiny rotations to zero
        np.testing.assert_allclose(log_rotation(R), cv2.Rodrigues(R)[0].ravel(), atol=1e-9)
    np.testing.assert_allclose(rotation_angle(R), np.linalg.norm(w), atol=1e-7)


def test_rodrigues_batched():
    ws = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi / 2], [1.0, 2.0, 3.0]])
    Rs = rodrigues(ws)
    assert Rs.shape == (3, 3, 3)
    np.testing.assert_allclose(Rs[1] @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    for w, R in zip(ws, Rs):
        np.testing.assert_allclose(R, cv2.Rodrigues(w)[0], atol=1e-12)


def test_is_rigid_and_projection():
    R = rodrigues([0.3, 0.1, -0.2])
    assert is_rigid(make_T(R, [1, 2, 3]))
    assert not is_rigid(make_T(R * 1.001, [1, 2, 3]), tol=1e-6)
    assert not is_rigid(make_T(R @ np.diag([1, 1, -1]), [0, 0, 0]))
    bad = make_T(R, [0, 0, 0])
    bad[3, 0] = 0.1
    assert not is_rigid(bad)
    assert not is_rigid(np.eye(3))
    np.testing.assert_allclose(project_to_rotation(R + 1e-4), R, atol=1e-3)
    assert abs(np.linalg.det(project_to_rotation(R * 2.0)) - 1) < 1e-12


def test_log_rotation_is_exact_near_pi():
    # the angle from arccos of the trace, divided by sin, lost 1e-7 just outside the eigenvector branch
    import gtsam

    from stereobj_ba.frames import log_rotation
    rng = np.random.default_rng(1)
    worst = 0.0
    for d in (1e-3, 1.2e-4, 1.0001e-4, 1e-5, 1e-7):
        for _ in range(100):
            a = rng.normal(size=3)
            a /= np.linalg.norm(a)
            R = rodrigues(a * (np.pi - d))
            worst = max(worst, np.abs(log_rotation(R) - gtsam.Rot3.Logmap(gtsam.Rot3(R))).max())
    assert worst < 1e-11
    np.testing.assert_allclose(log_rotation(rodrigues(np.array([1e-12, -2e-12, 3e-12]))), [1e-12, -2e-12, 3e-12],
                               rtol=1e-9, atol=0)


def test_a_marker_one_static_camera_sees_keeps_its_ippe_square():
    # refined as four free points from one view its corners slid along their rays: sides 0.1-0.5 mm off
    from dataclasses import replace

    import stereobj_ba as sb
    from stereobj_ba.initialize import init_markers, init_static_cameras
    from stereobj_ba.measurements import build_measurements
    from stereobj_ba.scene import MARKERS
    sc = sb.load_scene("data_samples/small")
    s2 = sc.static["static_2"]
    keep = s2.target != MARKERS
    s2 = replace(s2, frame=s2.frame[keep], target=s2.target[keep], tag=s2.tag[keep], corners=s2.corners[keep],
                 line=s2.line[keep])
    sc = replace(sc, static={**sc.static, "static_2": s2})
    meas = build_measurements(sc, sb.load_recipe("default"))
    corners, squares, unused = init_markers(sc, meas, init_static_cameras(sc, meas))
    assert corners and not unused
    for t, c in corners.items():
        side = sc.spec.markers[t]
        sides = np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)
        np.testing.assert_allclose(sides, side, atol=1e-9)
