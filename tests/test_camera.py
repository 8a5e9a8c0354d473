"""CameraModel against OpenCV: every coefficient count, exact inverse, lens Jacobian, whitening."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereobj_ba.camera import VALID_DIST_LENGTHS, CameraModel, ideal_sqrt_information

K = np.array([[1400.0, 0.0, 960.3], [0.0, 1402.5, 540.7], [0.0, 0.0, 1.0]])
W, H = 1920, 1080


def realistic_dist(n: int, rng) -> np.ndarray:
    """Coefficients in OpenCV order k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tauX tauY, plausible magnitudes."""
    d = np.concatenate([
        [rng.uniform(-0.3, 0.1), rng.uniform(-0.1, 0.15), rng.uniform(-2e-3, 2e-3), rng.uniform(-2e-3, 2e-3),
         rng.uniform(-0.05, 0.05)],
        rng.uniform(-0.05, 0.05, 3),          # rational k4 k5 k6
        rng.uniform(-2e-3, 2e-3, 4),          # thin prism
        rng.uniform(-0.02, 0.02, 2),          # tilt (rad)
    ])
    return d[:n]


def camera(n, seed):
    rng = np.random.default_rng(seed)
    return CameraModel("c", W, H, K, realistic_dist(n, rng)), rng


def in_view_normalized(rng, n=300):
    """Normalised coordinates covering the whole image (corners included)."""
    return rng.uniform([-0.68, -0.385], [0.68, 0.385], (n, 2))


CASES = [(n, seed) for n in VALID_DIST_LENGTHS for seed in range(3)]


def test_valid_lengths_are_the_contracts():
    assert tuple(VALID_DIST_LENGTHS) == (0, 4, 5, 8, 12, 14)


@pytest.mark.parametrize("n,seed", CASES)
def test_project_matches_cv2(n, seed):
    cam, rng = camera(n, seed)
    world = np.c_[in_view_normalized(rng) * 3.0, np.full(300, 3.0)] + rng.normal(0, 0.05, (300, 3))
    rvec, tvec = rng.normal(0, 0.05, 3), rng.normal(0, 0.05, 3)
    R, _ = cv2.Rodrigues(rvec)
    cam_p = world @ R.T + tvec
    expected, _ = cv2.projectPoints(world, rvec, tvec, K, cam.dist if n else None)
    got = cam.project(cam_p)
    assert got.shape == (300, 2)
    np.testing.assert_allclose(got, expected.reshape(-1, 2), atol=1e-8, rtol=0)


def test_distortion_actually_matters():
    """Guard for the test above: the coefficient sets are not negligible, and each block changes pixels."""
    rng = np.random.default_rng(0)
    d14 = realistic_dist(14, rng)
    xy = in_view_normalized(rng)
    base = CameraModel("c", W, H, K, np.zeros(0)).project_normalized(xy)
    prev = base
    for n in (4, 5, 8, 12, 14):
        uv = CameraModel("c", W, H, K, d14[:n]).project_normalized(xy)
        assert np.abs(uv - prev).max() > 0.05, n       # every extra block moves some pixel
        prev = uv
    assert np.abs(prev - base).max() > 10


def test_zero_coefficients_are_pinhole():
    rng = np.random.default_rng(5)
    p = np.c_[rng.uniform(-1, 1, (20, 2)), rng.uniform(1, 4, 20)]
    pin = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    for d in (np.zeros(0), np.zeros(5), np.zeros(14)):
        cam = CameraModel("c", W, H, K, d)
        assert not cam.has_distortion
        np.testing.assert_allclose(cam.project(p), pin, atol=1e-9)
        np.testing.assert_allclose(cam.to_ideal(pin), pin, atol=1e-9)


@pytest.mark.parametrize("n,seed", CASES)
def test_normalize_is_exact_inverse(n, seed):
    cam, rng = camera(n, seed)
    xy = in_view_normalized(rng)
    uv = cam.project_normalized(xy)
    back = cam.normalize(uv)
    # in pixels: re-projecting the normalised point gives the raw pixel back, and the point itself is right
    assert np.abs(cam.project_normalized(back) - uv).max() < 1e-9
    assert np.abs((back - xy) * [K[0, 0], K[1, 1]]).max() < 1e-9


def test_normalize_is_exact_near_a_strong_barrel_lenss_fold():
    # 4 Newton steps left points near the fold (where the radial map flattens) 0.6 ideal px off
    K = np.array([[600.0, 0, 640], [0, 600, 360], [0, 0, 1]])
    cam = CameraModel("c", 1280, 720, K, np.array([-0.38, 0.16, 0, 0, -0.035]))
    rng = np.random.default_rng(0)
    xy = np.c_[rng.uniform(-1.6, 1.6, 20000), rng.uniform(-1.0, 1.0, 20000)]
    uv = cam.project_normalized(xy)
    grows = np.linalg.norm(cam.project_normalized(xy * 1.001) - K[:2, 2], axis=1) > np.linalg.norm(uv - K[:2, 2], axis=1)
    sel = grows & np.all((uv >= 0) & (uv < [1280, 720]), axis=1)           # in the image, before the fold
    back = cam.normalize(uv[sel])
    assert np.abs(back - xy[sel]).max() * 600 < 1e-6 and np.abs(cam.project_normalized(back) - uv[sel]).max() < 1e-9


@pytest.mark.parametrize("n,seed", CASES)
def test_to_ideal_is_pinhole_of_same_K(n, seed):
    cam, rng = camera(n, seed)
    p = np.c_[in_view_normalized(rng, 50) * 2.0, np.full(50, 2.0)]
    ideal = p[:, :2] / p[:, 2:] @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2]
    np.testing.assert_allclose(cam.to_ideal(cam.project(p)), ideal, atol=1e-9, rtol=0)


def test_empty_inputs():
    cam, _ = camera(5, 0)
    assert cam.project(np.zeros((0, 3))).shape == (0, 2)
    assert cam.normalize(np.zeros((0, 2))).shape == (0, 2)


def _raw_of_ideal(cam, ideal):
    return cam.project_normalized((ideal - K[:2, 2]) / [K[0, 0], K[1, 1]])


@pytest.mark.parametrize("n,seed", CASES)
def test_raw_from_ideal_jacobian_vs_finite_differences(n, seed):
    cam, rng = camera(n, seed)
    ideal = in_view_normalized(rng, 40) * [K[0, 0], K[1, 1]] + K[:2, 2]
    J = cam.raw_from_ideal_jacobian(ideal)
    assert J.shape == (40, 2, 2)
    h = 1e-3     # px
    fd = np.stack([(_raw_of_ideal(cam, ideal + e) - _raw_of_ideal(cam, ideal - e)) / (2 * h)
                   for e in (np.array([h, 0.0]), np.array([0.0, h]))], -1)
    np.testing.assert_allclose(J, fd, atol=1e-6, rtol=0)
    if n:
        assert np.abs(J - np.eye(2)).max() > 1e-3     # the lens is not the identity here


@pytest.mark.parametrize("n,seed", [(5, 0), (8, 1), (14, 2), (14, 7)])
def test_whitened_ideal_residual_equals_raw_residual_over_sigma(n, seed):
    cam, rng = camera(n, seed)
    m = 200
    ideal_true = in_view_normalized(rng, m) * [K[0, 0], K[1, 1]] + K[:2, 2]
    raw_true = _raw_of_ideal(cam, ideal_true)
    sigma = rng.uniform(0.2, 2.0, m)
    noise = rng.normal(size=(m, 2)) * sigma[:, None] * 0.05          # small pixel noise
    raw_meas = raw_true + noise
    ideal_meas = cam.to_ideal(raw_meas)
    L = ideal_sqrt_information(cam, ideal_true, sigma)
    assert L.shape == (m, 2, 2)
    whitened = np.einsum("nij,nj->ni", L, ideal_meas - ideal_true)
    expected = noise / sigma[:, None]
    np.testing.assert_allclose(whitened, expected, atol=2e-4 * np.abs(expected).max(), rtol=0)
    # and it is not trivially so: the unwhitened ideal residual differs from the raw one
    assert np.abs((ideal_meas - ideal_true) - noise).max() > 1e-3 * np.abs(noise).max()
    # information form: L^T L = J^T J / sigma^2 is the inverse covariance of the ideal measurement
    J = cam.raw_from_ideal_jacobian(ideal_true)
    np.testing.assert_allclose(np.einsum("nki,nkj->nij", L, L),
                               np.einsum("nki,nkj->nij", J, J) / sigma[:, None, None] ** 2, rtol=1e-12)


def test_sqrt_information_without_distortion_is_isotropic():
    cam = CameraModel("c", W, H, K, np.zeros(0))
    L = ideal_sqrt_information(cam, np.array([[10.0, 20.0], [500.0, 500.0]]), np.array([0.5, 2.0]))
    np.testing.assert_allclose(L, [np.eye(2) / 0.5, np.eye(2) / 2.0])


def test_camera_equality():
    a = CameraModel("c", W, H, K, np.array([0.1, 0.0, 0.0, 0.0]))
    assert a == CameraModel("c", W, H, K.copy(), np.array([0.1, 0.0, 0.0, 0.0]))
    assert a != CameraModel("c", W, H, K, np.array([0.1, 0.0, 0.0, 0.0, 0.0]))
    assert a != CameraModel("d", W, H, K, a.dist)


def _folding(f=1000.0, w=1920, h=1080, dist=(-0.25, 0.1, 0.0, 0.0, -0.03)):
    """A radial lens that folds inside its own image: its projected radius peaks at r_fold and turns back."""
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    cam = CameraModel("fold", w, h, K, np.array(dist, float))
    r = np.linspace(0, 3, 300001)
    k1, k2, _, _, k3 = dist
    rd = r * (1 + k1 * r ** 2 + k2 * r ** 4 + k3 * r ** 6)
    i = int(np.argmax(np.diff(rd) <= 0))
    return cam, r[i], rd[i]


def test_a_pixel_beyond_the_lenss_fold_has_no_ray():
    # such a pixel came back as a non-inverse: 205 px off at the image corner, with d raw / d xy's sign flipped
    cam, r_fold, rd_max = _folding()
    assert rd_max * 1000 < np.hypot(960, 540)               # the fold is inside the image
    u, v = np.meshgrid(np.linspace(-0.5, 1919.5, 97), np.linspace(-0.5, 1079.5, 55))
    uv = np.c_[u.ravel(), v.ravel()]
    xy = cam.normalize(uv)
    beyond = np.linalg.norm((uv - cam.K[:2, 2]) / 1000.0, axis=1) > rd_max
    ok = np.all(np.isfinite(xy), 1)
    near = np.abs(np.linalg.norm((uv - cam.K[:2, 2]) / 1000.0, axis=1) / rd_max - 1) < 1e-3
    assert np.array_equal(ok[~near], ~beyond[~near])          # nan exactly where no ray projects
    assert np.abs(cam.project_normalized(xy[ok]) - uv[ok]).max() < 1e-6
    assert np.linalg.norm(xy[ok], axis=1).max() <= r_fold * (1 + 1e-3)    # the near branch, never the far one
    assert cam.max_image_radius() == pytest.approx(r_fold, rel=1e-2)       # the border sampled every 8 px


def test_measurements_leave_out_what_lies_beyond_a_lenss_fold_and_say_so():
    from dataclasses import replace

    import stereobj_ba as sb
    from stereobj_ba.errors import StereoObjBAError
    from stereobj_ba.measurements import build_measurements
    sc = sb.load_scene("data_samples/small")
    left = sc.camera(sc.spec.rig.left)
    f = float(left.K[0, 0])
    # a lens on the left view that folds at 0.6x the half-diagonal
    k1 = -1.0 / (3 * (0.6 * np.hypot(left.width, left.height) / 2 / f / (2 / 3)) ** 2)
    fold = CameraModel(left.name, left.width, left.height, left.K, np.array([k1, 0.0, 0.0, 0.0]))
    r_max = (2 / 3) * np.sqrt(-1 / (3 * k1))                  # r (1 + k1 r^2) peaks at r = sqrt(-1 / 3 k1)
    spec = replace(sc.spec, cameras={**sc.spec.cameras, left.name: fold})
    rec = sb.load_recipe("default")
    a = sc.annotations
    with pytest.raises(StereoObjBAError, match=r"annotations.jsonl:\d+: key 'uv': .* beyond the fold"):
        build_measurements(replace(sc, spec=spec, annotations=replace(a, uv=np.where((a.view == 0)[:, None],
                                                                                      [[2.0, 2.0]], a.uv))), rec)
    m = build_measurements(replace(sc, spec=spec, annotations=a.select(a.view == 1)), rec)
    rig = sc.rig
    valid = np.isin(rig.frame, m.valid_frames) & np.isin(rig.tag, list(sc.spec.markers))
    far = np.any(np.linalg.norm((rig.corners - left.K[:2, 2]) / f, axis=2) > r_max, 1) & (rig.view == 0)
    assert (far & valid).sum() > 0
    key = "rig left: tags with a corner beyond the fold of its lens model (no ray projects there)"
    assert m.ignored[key] == int((far & valid).sum())
    assert len(m.rig.frame) == 4 * int((valid & ~far).sum()) and np.all(np.isfinite(m.rig.uv))


def test_the_view_guard_stops_at_the_lenss_fold():
    # 1.1 x the image's largest valid radius let points past the fold fold back into the image (1.02 and
    # 1.09 x the fold radius counted as seen, at the wrong pixels); a lens folding inside every border pixel
    # made nothing visible, the optical axis included
    from stereobj_ba.visibility import ImageView
    cam, r_fold, _ = _folding()
    view = ImageView(cam)
    for f, seen in ((0.5, True), (0.97, True), (1.02, False), (1.09, False)):
        p = np.array([[f * r_fold, 0.0, 1.0]])            # along +x the fold (936 px out) is inside the image
        uv, inside = view.project(p)
        assert 0 <= cam.project(p)[0, 0] < cam.width
        assert bool(inside[0]) == seen, f
    tiny, r2, _ = _folding(dist=(-3.7, 0.0, 0.0, 0.0, 0.0))
    assert not np.isfinite(tiny.normalize([[-0.5, -0.5], [959.5, -0.5]])).any()       # every border pixel folded
    _, inside = ImageView(tiny).project(np.array([[0.0, 0.0, 1.0], [0.5 * r2, 0.0, 1.0]]))
    assert inside.all()
