"""Pinhole + OpenCV lens distortion, every coefficient count the contract allows.

GTSAM's Cal3DS2 knows only (k1, k2, p1, p2). The contract allows 0, 4, 5, 8,
12 or 14 OpenCV coefficients (k3, the rational k4-k6, thin prism s1-s4,
tilt tauX tauY), so we never approximate the lens: every raw pixel is mapped
once, exactly, to the *ideal pinhole pixel* of the same K (OpenCV's own
``projectPoints`` is the forward model; the inverse is its iterative
undistortion polished by Newton steps to ~1e-10 px). The graph then uses
Cal3_S2 factors on ideal pixels, and each factor's noise is carried through
the local Jacobian of the lens (see :func:`ideal_sqrt_information`), so the
whitened residual equals the raw-pixel residual divided by sigma to first
order.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

VALID_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)
FOLD_TOL_PX = 1e-6        # a raw pixel whose undistortion reprojects further off than this has no ray (nan)
FOLD_DIRECTIONS = 180     # directions from the optical axis in which the lens's fold radius is found


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One camera's intrinsics.

    Attributes:
        name: camera name as in scene.json.
        width, height: image size (px).
        K: (3, 3) camera matrix, zero skew (OpenCV has none).
        dist: (n,) OpenCV distortion coefficients, n in {0, 4, 5, 8, 12, 14}.
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray

    def __eq__(self, other):
        return (
            isinstance(other, CameraModel)
            and (self.name, self.width, self.height) == (other.name, other.width, other.height)
            and np.array_equal(self.K, other.K)
            and np.array_equal(self.dist, other.dist)
        )

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def project_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Normalised image coords (n, 2) (x/z, y/z) -> raw pixels (n, 2)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        if len(xy) == 0:
            return np.zeros((0, 2))
        if not self.has_distortion:
            return xy * self.K[[0, 1], [0, 1]] + self.K[:2, 2]
        pts = np.concatenate([xy, np.ones((len(xy), 1))], 1).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def project(self, cam_p: np.ndarray) -> np.ndarray:
        """Points in the camera frame (n, 3) -> raw pixels (n, 2) (no cheirality check)."""
        cam_p = np.asarray(cam_p, float).reshape(-1, 3)
        return self.project_normalized(cam_p[:, :2] / cam_p[:, 2:3])

    def normalize(self, uv: np.ndarray, newton_steps: int = 12) -> np.ndarray:
        """Raw pixels (n, 2) -> normalised image coords (n, 2), exact inverse of project (Newton on the
        points not yet within 1e-11 px: near a strong barrel lens's fold 4 steps left 0.0017 px).

        A raw pixel the lens model cannot produce gives nan: one beyond its fold, where the distortion
        turns back so that no ray projects there (Newton then ends off by pixels, or on the far side of
        the fold where d raw / d xy flips its sign; a fitted lens can fold inside its own image)."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        if not self.has_distortion:
            return (uv - self.K[:2, 2]) / self.K[[0, 1], [0, 1]]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)   # Newton polishes the rest
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist, None, None, None, crit).reshape(-1, 2)
        err = np.full(len(uv), np.inf)     # each point's round-trip error (px) and det(d raw / d xy) at its xy
        det = np.ones(len(uv))
        todo = np.arange(len(uv))
        for _ in range(newton_steps):
            f, J = self._forward_and_jacobian(xy[todo])
            r = f - uv[todo]
            err[todo], det[todo] = np.max(np.abs(r), axis=1), np.linalg.det(J)
            going = err[todo] >= 1e-11
            todo, r, J = todo[going], r[going], J[going]
            if not len(todo):
                break
            xy[todo] -= np.linalg.solve(J, r[..., None])[..., 0]
        if len(todo):                      # stepped after their last check
            f, J = self._forward_and_jacobian(xy[todo])
            err[todo], det[todo] = np.max(np.abs(f - uv[todo]), axis=1), np.linalg.det(J)
        bad = (err > FOLD_TOL_PX) | ~(det > 0)
        # a lens whose distortion turns back up again has a far branch where Newton can also land: only
        # the branch inside the first fold along the point's direction is a ray's
        theta, r_fold, _ = self._fold_radius
        if np.isfinite(r_fold).any():
            n = len(theta) - 1                 # the last direction is the first again (-pi and pi)
            a = np.arctan2(xy[:, 1], xy[:, 0])
            j = np.rint((a + np.pi) / (2 * np.pi) * n).astype(int) % n
            lim = np.minimum(r_fold[j], np.minimum(r_fold[(j + 1) % n], r_fold[(j - 1) % n]))
            bad |= ~(np.linalg.norm(xy, axis=1) <= lim)
        xy[bad] = np.nan
        return xy

    @property
    def _fold_radius(self):
        """(angles (m,), radii (m,), projected radii (m,)): along each direction from the optical axis, the
        normalised radius at which the projected pixel stops moving outward (the lens's fold; inf if it
        never does by 5), and how far out (in focal lengths) the projection gets there (inf likewise).
        Cached by (K, dist) outside the instance, whose pickle (spec_digest) must not change."""
        return _fold_radius(tuple(self.K.ravel().tolist()), tuple(np.asarray(self.dist, float).tolist()))

    def beyond_fold(self, uv) -> str:
        """Why a raw pixel the lens model cannot produce (normalize gives nan) cannot be used, in words."""
        return (f"{np.asarray(uv, float).tolist()} lies beyond the fold of camera {self.name!r}'s lens model (no "
                f"ray projects there: its calibration does not hold at that pixel)")

    def max_image_radius(self) -> float:
        """The largest normalised radius of a pixel of the image (its border sampled every 8 px; pixels
        beyond the lens's fold left out), at most the lens's fold radius."""
        w, h = self.width, self.height
        u, v = np.linspace(-0.5, w - 0.5, max(2, w // 8)), np.linspace(-0.5, h - 0.5, max(2, h // 8))
        border = np.concatenate([np.c_[u, np.full_like(u, -0.5)], np.c_[u, np.full_like(u, h - 0.5)],
                                 np.c_[np.full_like(v, -0.5), v], np.c_[np.full_like(v, w - 0.5), v]])
        r = np.linalg.norm(self.normalize(border), axis=1)
        fold = float(np.min(self._fold_radius[1]))
        return float(np.nanmax(r)) if np.isfinite(r).any() else fold     # folded inside every border pixel

    def ray_limit(self) -> float:
        """The guard against points far outside the view whose distortion folds them back into it: a
        normalised radius beyond which no point is taken as seen, 1.1 x the image's largest, but never past
        the lens's fold (where the projection turns back into the image)."""
        return min(1.1 * self.max_image_radius(), float(np.min(self._fold_radius[1])))

    @property
    def folds_in_image(self) -> bool:
        """Whether some pixel of the image lies beyond the lens's fold (has no ray)."""
        _, _, raw = self._fold_radius
        c = self.K[:2, 2]
        corners = np.array([[-0.5, -0.5], [self.width - 0.5, -0.5], [-0.5, self.height - 0.5],
                            [self.width - 0.5, self.height - 0.5]])
        return bool(np.min(raw) * min(self.K[0, 0], self.K[1, 1]) <= np.max(np.linalg.norm(corners - c, axis=1)))

    def _forward_and_jacobian(self, xy: np.ndarray, h: float = 1e-7):
        f = self.project_normalized(xy)
        fx = self.project_normalized(xy + [h, 0.0])
        fy = self.project_normalized(xy + [0.0, h])
        bx = self.project_normalized(xy - [h, 0.0])
        by = self.project_normalized(xy - [0.0, h])
        J = np.stack([(fx - bx) / (2 * h), (fy - by) / (2 * h)], -1)  # (n, 2, 2) d raw / d xy
        return f, J

    def to_ideal(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (n, 2) -> ideal pinhole pixels of the same K (n, 2)."""
        xy = self.normalize(uv)
        return xy * self.K[[0, 1], [0, 1]] + self.K[:2, 2]

    def raw_from_ideal_jacobian(self, ideal_uv: np.ndarray) -> np.ndarray:
        """(n, 2, 2) d raw pixel / d ideal pixel at the given ideal pixels."""
        ideal_uv = np.asarray(ideal_uv, float).reshape(-1, 2)
        if not self.has_distortion:
            return np.broadcast_to(np.eye(2), (len(ideal_uv), 2, 2)).copy()
        f = self.K[[0, 1], [0, 1]]
        xy = (ideal_uv - self.K[:2, 2]) / f
        _, J = self._forward_and_jacobian(xy)
        return J / f[None, None, :]


def ideal_sqrt_information(camera: CameraModel, ideal_uv: np.ndarray, sigma_px: np.ndarray) -> np.ndarray:
    """(n, 2, 2) square-root information of ideal-pixel measurements.

    A raw-pixel measurement with isotropic std ``sigma_px`` (n,) becomes, in
    ideal pixels, Gaussian with sqrt-information ``J / sigma`` where J is
    d raw / d ideal at that pixel.
    """
    J = camera.raw_from_ideal_jacobian(ideal_uv)
    return J / np.asarray(sigma_px, float).reshape(-1, 1, 1)


@lru_cache(maxsize=64)
def _fold_radius(K: tuple, dist: tuple):
    """CameraModel._fold_radius: per direction a coarse search along the ray (geometric steps), then a
    fine one (1e-3 relative) between the last samples before the projected radius turns back."""
    cam = CameraModel("fold", 1, 1, np.array(K).reshape(3, 3), np.array(dist))
    theta = np.linspace(-np.pi, np.pi, FOLD_DIRECTIONS + 1)
    d = np.stack([np.cos(theta), np.sin(theta)], 1)

    def radii(r):                                   # (m, n) projected normalised radius at radii r (m, n)
        uv = cam.project_normalized((r[..., None] * d[:, None, :]).reshape(-1, 2)).reshape(*r.shape, 2)
        return np.linalg.norm((uv - cam.K[:2, 2]) / cam.K[[0, 1], [0, 1]], axis=2)
    r = np.broadcast_to(np.geomspace(1e-3, 5.0, 160), (len(theta), 160))
    back = np.diff(radii(r), axis=1) <= 0
    first = np.where(back.any(1), np.argmax(back, 1), -1)
    lo, hi = r[0, np.maximum(first - 1, 0)], r[0, np.minimum(first + 1, 159)]
    fine = lo[:, None] + (hi - lo)[:, None] * np.linspace(0, 1, 60)[None]
    d_fine = radii(fine)
    back = np.diff(d_fine, axis=1) <= 0
    i = np.argmax(back, 1)
    rows = np.arange(len(theta))
    found = first >= 0
    return theta, np.where(found, fine[rows, i], np.inf), np.where(found, d_fine[rows, i], np.inf)
