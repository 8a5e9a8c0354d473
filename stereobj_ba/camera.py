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

import cv2
import numpy as np

VALID_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)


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
        points not yet within 1e-11 px: near a strong barrel lens's fold 4 steps left 0.0017 px)."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        if not self.has_distortion:
            return (uv - self.K[:2, 2]) / self.K[[0, 1], [0, 1]]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)   # Newton polishes the rest
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist, None, None, None, crit).reshape(-1, 2)
        todo = np.arange(len(uv))
        for _ in range(newton_steps):
            f, J = self._forward_and_jacobian(xy[todo])
            r = f - uv[todo]
            going = np.max(np.abs(r), axis=1) >= 1e-11
            if not going.any():
                break
            todo, r, J = todo[going], r[going], J[going]
            xy[todo] -= np.linalg.solve(J, r[..., None])[..., 0]
        return xy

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
