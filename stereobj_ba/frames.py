"""Rigid-transform helpers in numpy (no gtsam).

Conventions (docs/CONVENTIONS.md): ``a_T_b`` is a (4, 4) homogeneous matrix
mapping points from frame b into frame a; a stack of them is (n, 4, 4).
"""
from __future__ import annotations

import numpy as np


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotation(s) (..., 3, 3) and translation(s) (..., 3) into (..., 4, 4)."""
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inv_T(a_T_b: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) (..., 4, 4): returns b_T_a."""
    R = a_T_b[..., :3, :3]
    t = a_T_b[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(a_T_b: np.ndarray, b_p: np.ndarray) -> np.ndarray:
    """Map points (..., n, 3) from frame b into frame a; a_T_b is (..., 4, 4)."""
    R = a_T_b[..., :3, :3]
    t = a_T_b[..., :3, 3]
    return np.einsum("...ij,...nj->...ni", R, b_p) + t[..., None, :]


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True if T is a (4, 4) proper rigid transform within tol."""
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(T[3], [0, 0, 0, 1], atol=tol)
        and np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
    )


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius) to M (..., 3, 3)."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(M.shape[:-2] + (3,))
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation vector(s) (..., 3) to rotation matrices (..., 3, 3) (SO(3) Exp)."""
    rvec = np.asarray(rvec, float)
    theta = np.linalg.norm(rvec, axis=-1, keepdims=True)
    small = theta < 1e-12
    k = np.where(small, 0.0, rvec / np.where(small, 1.0, theta))
    K = np.zeros(rvec.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    th = theta[..., None]
    R = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)
    return R


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (rad) of rotation matrices (..., 3, 3)."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def log_rotation(R: np.ndarray) -> np.ndarray:
    """SO(3) Log of (..., 3, 3) rotations to rotation vectors (..., 3)."""
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    # the angle from atan2(sin, cos) with |w| = 2 sin(theta): arccos of the trace alone, divided by sin,
    # lost 1e-7 near pi (1 / (pi - theta)^2 times the rounding)
    nw = np.linalg.norm(w, axis=-1)
    theta = np.arctan2(nw / 2, (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2)
    small = nw < 2e-9
    scale = np.where(small, 0.5, theta / np.where(small, 1.0, nw))
    out = w * scale[..., None]
    # near pi: use the symmetric part
    near_pi = (theta > np.pi - 1e-4)
    if np.any(near_pi):
        Rn = R[near_pi]
        B = (Rn + np.swapaxes(Rn, -1, -2)) / 2 - np.eye(3) * 0.0
        axes = []
        for Bi, th, wi in zip(B, theta[near_pi], w[near_pi]):
            vals, vecs = np.linalg.eigh(Bi)
            a = vecs[:, np.argmax(vals)]
            if a @ wi < 0:
                a = -a
            axes.append(a * th)
        out[near_pi] = np.array(axes)
    return out


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rigid dst_T_src (4, 4) minimising sum w ||dst - T src||^2 (no scale).

    Args:
        src: (n, 3) points in the source frame (e.g. CAD keypoints, object frame).
        dst: (n, 3) the same points in the destination frame (e.g. world).
        weights: (n,) non-negative, or None for equal weights.
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    cs = w @ src
    cd = w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return make_T(R, cd - R @ cs)


def tag_corners_local(size: float) -> np.ndarray:
    """(4, 3) corners of a tag of side `size` in its own frame, contract order.

    Top-left, top-right, bottom-right, bottom-left of the upright tag; x right,
    y up, z out of the printed face (as SOLVEPNP_IPPE_SQUARE expects).
    """
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    v = np.asarray(v, float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(..., 6) tangent [rx, ry, rz, tx, ty, tz] -> (..., 4, 4), GTSAM's Pose3 Expmap."""
    xi = np.asarray(xi, float)
    w, v = xi[..., :3], xi[..., 3:]
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = skew(w)
    small = th < 1e-3          # Taylor series there: the closed forms cancel catastrophically
    ths = np.where(small, 1.0, th)
    A = np.where(small, 0.5 - th**2 / 24.0, 0.5 * (np.sin(ths / 2) / (ths / 2)) ** 2)
    Bc = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ths - np.sin(ths)) / ths**3)
    V = np.eye(3) + A * W + Bc * (W @ W)
    return make_T(rodrigues(w), np.einsum("...ij,...j->...i", V, v))


def se3_log(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 6) tangent [r, t] (inverse of se3_exp)."""
    w = log_rotation(T[..., :3, :3])
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = skew(w)
    small = th < 1e-3          # Taylor series there: the closed form cancels catastrophically
    ths = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0 + th**2 / 720.0, (1 - ths * np.sin(ths) / (2 * (1 - np.cos(ths)))) / ths**2)
    Vinv = np.eye(3) - 0.5 * W + c * (W @ W)
    return np.concatenate([w, np.einsum("...ij,...j->...i", Vinv, T[..., :3, 3])], -1)


def corner_points(corners: dict, tag: np.ndarray, corner: np.ndarray) -> np.ndarray:
    """(n, 3) points ``corners[tag[i]][corner[i]]`` of a tag -> (4, 3) table (every tag must be in it)."""
    tag = np.asarray(tag, np.int64)
    if len(tag) == 0:
        return np.zeros((0, 3))
    ids = np.array(sorted(corners), np.int64)
    table = np.array([corners[int(t)] for t in ids], float).reshape(-1, 4, 3)
    i = np.searchsorted(ids, tag)
    if np.any(i >= len(ids)) or np.any(ids[np.minimum(i, len(ids) - 1)] != tag):
        missing = tag[(i >= len(ids)) | (ids[np.minimum(i, len(ids) - 1)] != tag)][0]
        raise KeyError(int(missing))
    return table[i, np.asarray(corner, np.int64)]
