"""What a camera can see: image bounds (with a guard against OpenCV's distortion folding far-off
points back into the image) and occlusion by object meshes (ray casting). numpy, and trimesh's meshes and ray casts.

Shared by the simulator (which clicks only visible keypoints) and suggest-frames (which predicts
which keypoints an annotator could click in a frame).
"""
from __future__ import annotations

import numpy as np
import trimesh

from .camera import CameraModel

MIN_Z = 0.05                    # m, in front of the camera
IMAGE_MARGIN_PX = 2.0
KEYPOINT_HIT_TOL = 0.002        # m: a keypoint is visible if the first mesh hit is this close to it


class ImageView:
    """A camera with a guard against OpenCV's distortion folding far-off points back into the image."""

    def __init__(self, cam: CameraModel):
        self.cam = cam
        self.r_lim = cam.ray_limit()

    def project(self, cam_p: np.ndarray):
        """Camera-frame points (..., 3) -> raw pixels (..., 2) (nan where not projectable), inside mask (...)."""
        shape = cam_p.shape[:-1]
        flat = cam_p.reshape(-1, 3)
        uv = np.full((len(flat), 2), np.nan)
        z = flat[:, 2]
        ok = z > MIN_Z
        zs = np.where(ok, z, 1.0)
        ok &= np.hypot(flat[:, 0] / zs, flat[:, 1] / zs) <= self.r_lim
        if ok.any():
            uv[ok] = self.cam.project(flat[ok])
        m = IMAGE_MARGIN_PX
        with np.errstate(invalid="ignore"):
            inside = ok & (uv[:, 0] >= m) & (uv[:, 0] <= self.cam.width - 1 - m) \
                & (uv[:, 1] >= m) & (uv[:, 1] <= self.cam.height - 1 - m)
        return uv.reshape(shape + (2,)), inside.reshape(shape)


class Occluder:
    """Ray casts against every object mesh placed in the world (Moller-Trumbore, sphere-culled)."""

    def __init__(self, world_meshes: list[trimesh.Trimesh]):
        self.tris = [np.asarray(m.triangles, float) for m in world_meshes]
        self.centres = [m.bounds.mean(0) for m in world_meshes]
        self.radii = [float(np.max(np.linalg.norm(m.vertices - c, axis=1))) + 1e-3
                      for m, c in zip(world_meshes, self.centres)]

    def first_hit(self, origins: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the first mesh hit along origin->target (inf if none) and |target - origin|."""
        origins = np.broadcast_to(origins, targets.shape)
        d = targets - origins
        L = np.linalg.norm(d, axis=1)
        u = d / L[:, None]
        tmin = np.full(len(L), np.inf)
        for tri, c, rho in zip(self.tris, self.centres, self.radii):
            w = c - origins
            s = np.clip(np.einsum("ij,ij->i", w, u), 0.0, L)
            cand = np.flatnonzero(np.sum((w - s[:, None] * u) ** 2, axis=1) < rho**2)
            if len(cand) == 0:
                continue
            v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            step = max(1, 400_000 // len(tri))
            for a in range(0, len(cand), step):
                idx = cand[a:a + step]
                tmin[idx] = np.minimum(tmin[idx], _ray_triangles(origins[idx], u[idx], v0, e1, e2))
        return tmin, L

    def visible(self, origins: np.ndarray, targets: np.ndarray, tol: float) -> np.ndarray:
        """(n,) True where nothing is hit before |target - origin| - tol."""
        if len(targets) == 0:
            return np.zeros(0, bool)
        tmin, L = self.first_hit(origins, targets)
        return tmin >= L - tol


def _ray_triangles(o, u, v0, e1, e2) -> np.ndarray:
    """Nearest positive hit distance of rays (r, 3) with triangles (f, 3) each; inf if none."""
    p = np.cross(u[:, None, :], e2[None])
    det = np.einsum("fk,rfk->rf", e1, p)
    good = np.abs(det) > 1e-14
    inv = np.where(good, 1.0 / np.where(good, det, 1.0), 0.0)
    s = o[:, None, :] - v0[None]
    bu = np.einsum("rfk,rfk->rf", s, p) * inv
    q = np.cross(s, e1[None])
    bv = np.einsum("rk,rfk->rf", u, q) * inv
    t = np.einsum("fk,rfk->rf", e2, q) * inv
    hit = good & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 1e-9)
    return np.where(hit, t, np.inf).min(axis=1)
