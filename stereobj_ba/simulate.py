"""Synthetic StereOBJ-1M-style captures with exact ground truth.

:func:`simulate` builds one scene the way the StereOBJ-1M paper (ICCV 2021)
captured theirs, in the conventions of the scene contract
(``docs/scene-format.md``; ``a_T_b`` maps b into a, OpenCV camera frames,
raw distorted pixels):

1. The world is an AprilTag board (tag36h11, 6 x 4 tags of ~7 cm at 10 cm
   pitch, ids 0..23) lying printed face up on the table plane z = 0,
   centred on the world origin.
2. Two static cameras (1920x1080, fx ~1400, 5-coefficient OpenCV lens) on
   tripods 1.05-1.45 m from the table centre look down at it from two sides
   (45-65 deg between their viewing directions). Frames 0..N-1 (target
   "board") see the board; frames N..2N-1 (target "markers") see the small
   markers after the board was removed. The cameras do not move.
3. Eight small markers (3.5-5 cm, ids reused from the board's first 20) lie
   on the table around the objects, random yaw; two are tilted 3-6 deg and
   raised 0.5-2 cm.
4. Three (``small``) or five (``paperlike``) CAD objects built from boxes and
   cylinders rest on the table among the markers. Exactly one (``twinpost``)
   has a 2-fold symmetry S = 180 deg about its z axis, and its keypoints come
   in exact pairs ``S * kp[i] == kp[p[i]]``. ``continuous_object=True`` adds a
   body of revolution (``cup``, continuous symmetry about z).
5. A hand-held stereo rig (1280x720, fx ~1050, 12 cm baseline along +x,
   <1 deg relative rotation) circles the table at 15 fps, 0.45-0.9 m from
   the centre and 0.3-0.6 m above it, with hand-held jitter.
6. Tags are detected in a view when all four corners are in front
   (z > 5 cm), inside the image with a 2 px margin and not hidden by an
   object mesh, the printed face is turned toward the camera (< 75 deg), the
   shortest projected side is >= 12 px and a ``miss_rate`` draw keeps it.
7. Keypoints are clicked in annotated rig frames chosen by farthest-point
   sampling of the left camera's position (the paper's way), see
   :func:`simulate`.

Noise conventions: every ``*_px`` level of :class:`SimNoise` is the standard
deviation of each pixel coordinate (u and v independently). Pixels are
rounded to 1e-6 px (that is what is written; the in-memory scene equals the
written one).

Random streams: one :class:`numpy.random.SeedSequence` from ``seed`` is split
into independent streams (geometry, trajectory, static noise, rig noise,
misses, clicks, outliers, swaps), so the same seed gives the same geometry
and ground truth whatever the noise levels, and the same seed and noise give
byte-identical files.

Example:
    >>> sim = simulate("small", seed=0)                       # doctest: +SKIP
    >>> write_scene(sim, "data_samples/small")                # doctest: +SKIP
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import trimesh

from .camera import CameraModel
from .recipe import ValidFrames
from .visibility import KEYPOINT_HIT_TOL, ImageView, Occluder
from .frames import inv_T, make_T, rodrigues, tag_corners_local, transform_points
from .io.atomic import write_bytes_atomic
from .io.scene_io import quads_reversed, save_ground_truth, save_scene
from .scene import (
    Annotations,
    BoardTag,
    ObjectModel,
    Rig,
    RigDetections,
    Scene,
    SceneEstimate,
    SceneSpec,
    StaticDetections,
    Symmetry,
)

__all__ = ["SimNoise", "SimulatedScene", "simulate", "write_scene", "PRESETS", "FPS", "RIGHT_CLICK_P"]

FPS = 15.0                      # rig frame rate; stamp = frame / FPS
RIGHT_CLICK_P = 0.6             # probability the right view of an annotated frame is clicked too
PX_DECIMALS = 6                 # pixels are rounded to 1e-6 px
MAX_VIEW_ANGLE_DEG = 75.0       # tag normal vs direction to the camera
MIN_SIDE_PX = 12.0              # shortest projected tag side
WELL_IN_VIEW_FRACTION = 0.6     # of an object's keypoints visible in the left view
MIN_VALID_RIG_FRACTION = 0.85   # trajectories are redrawn until this many frames see >= 2 markers
CONTINUOUS_PHASE_STEPS = 64     # annotator phase of a body of revolution: a multiple of 2 pi / 64 (its mesh's sections)

BOARD_COLS, BOARD_ROWS, BOARD_PITCH, BOARD_TAG_SIZE = 6, 4, 0.10, 0.0703


@dataclass(frozen=True)
class _Preset:
    n_frames: int
    n_objects: int
    n_annotated: int
    n_static: int
    n_markers: int
    object_area_m: float        # radius of the disc the objects are placed in
    marker_area_m: float        # radius of the disc the markers are placed in


PRESETS: dict[str, _Preset] = {
    "small": _Preset(n_frames=150, n_objects=3, n_annotated=8, n_static=30, n_markers=8,
                     object_area_m=0.17, marker_area_m=0.25),
    "paperlike": _Preset(n_frames=2100, n_objects=5, n_annotated=20, n_static=150, n_markers=8,
                         object_area_m=0.22, marker_area_m=0.29),
}


# --------------------------------------------------------------------------- public types
@dataclass(frozen=True)
class SimNoise:
    """Noise of a simulated capture (pixel levels are per-coordinate standard deviations)."""

    static_bias_px: float = 0.25   # per (static camera, phase, tag, corner): constant across frames
    static_jitter_px: float = 0.05  # per frame, iid
    rig_corner_px: float = 0.3     # rig tag corners, iid per frame/view/corner
    click_px: float = 1.0          # annotator clicks, iid
    miss_rate: float = 0.03        # probability a visible tag is not detected in a frame
    outlier_click_fraction: float = 0.0   # fraction of clicks replaced by gross errors
    outlier_px: tuple[float, float] = (15.0, 60.0)  # their displacement magnitude range (uniform, random direction)
    swapped_symmetric_fraction: float = 0.0  # fraction of the discrete-symmetric object's annotated frames labelled with its symmetric permutation
    outlier_corner_fraction: float = 0.0  # fraction of rig tag detections with one corner detected far off
    outlier_corner_px: tuple[float, float] = (5.0, 40.0)  # that corner's displacement range (uniform, random direction)
    misread_id_fraction: float = 0.0  # fraction of rig tag detections reported with another marker's id

    def family_scaled(self, static: float, rig: float, click: float) -> "SimNoise":
        """Each measurement family's pixel noise times its own factor."""
        return replace(self, static_bias_px=self.static_bias_px * static, static_jitter_px=self.static_jitter_px * static,
                       rig_corner_px=self.rig_corner_px * rig, click_px=self.click_px * click)

    def scaled(self, factor: float) -> "SimNoise":
        """Every pixel noise level times ``factor`` (rates, outliers and swaps unchanged)."""
        f = float(factor)
        return replace(self, static_bias_px=self.static_bias_px * f, static_jitter_px=self.static_jitter_px * f,
                       rig_corner_px=self.rig_corner_px * f, click_px=self.click_px * f)

    @staticmethod
    def noiseless() -> "SimNoise":
        """No pixel noise, no misses, no outliers, no swaps."""
        return SimNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (15.0, 60.0), 0.0, 0.0, (5.0, 40.0), 0.0)


@dataclass(frozen=True)
class SimulatedScene:
    """A simulated scene: the inputs (``scene``), the truth and the meshes (object frame, metres)."""

    scene: Scene
    truth: SceneEstimate
    meshes: dict[str, trimesh.Trimesh]


# --------------------------------------------------------------------------- small geometry helpers
def _rz(yaw) -> np.ndarray:
    yaw = np.asarray(yaw, float)
    return rodrigues(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], -1))


def _look_at(eye: np.ndarray, target: np.ndarray, roll=0.0) -> np.ndarray:
    """world_T_cam (..., 4, 4) of OpenCV cameras at ``eye`` looking at ``target`` (world z up), rolled about their z."""
    eye = np.asarray(eye, float)
    f = np.asarray(target, float) - eye
    f = f / np.linalg.norm(f, axis=-1, keepdims=True)
    r = np.cross(f, np.array([0.0, 0.0, 1.0]))
    r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    d = np.cross(f, r)
    R = np.stack([r, d, f], -1) @ _rz(roll)
    return make_T(R, eye)


def _radial_monotonic(dist, r_max: float) -> bool:
    k1, k2, _, _, k3 = dist
    r = np.linspace(0.0, r_max, 400)
    return bool(np.all(1 + 3 * k1 * r**2 + 5 * k2 * r**4 + 7 * k3 * r**6 > 0.2))


_View = ImageView          # moved to visibility.py (shared with suggest-frames)
_Occluder = Occluder


# --------------------------------------------------------------------------- cameras, board, rig
def _make_cameras(rng: np.random.Generator) -> dict[str, CameraModel]:
    cams = {}
    specs = [("static_1", 1920, 1080, (1380, 1420)), ("static_2", 1920, 1080, (1380, 1420)),
             ("left", 1280, 720, (1040, 1060)), ("right", 1280, 720, (1040, 1060))]
    for name, w, h, (flo, fhi) in specs:
        for _ in range(100):
            f = rng.uniform(flo, fhi)
            K = np.array([[f, 0.0, w / 2 + rng.uniform(-8, 8)],
                          [0.0, f * (1 + rng.uniform(-0.002, 0.002)), h / 2 + rng.uniform(-6, 6)],
                          [0.0, 0.0, 1.0]])
            if w == 1920:   # tripod cameras: noticeable barrel distortion
                dist = [rng.uniform(-0.13, -0.11), rng.uniform(0.085, 0.10), rng.normal(0, 2e-4),
                        rng.normal(0, 2e-4), rng.uniform(-0.046, -0.038)]
            else:           # rig cameras: mild
                dist = [rng.uniform(0.03, 0.05), rng.uniform(-0.12, -0.08), rng.normal(0, 2e-4),
                        rng.normal(0, 2e-4), rng.uniform(0.02, 0.07)]
            K = np.round(K, 6)
            dist = np.round(np.array(dist), 8)
            r_corner = math.hypot(w / K[0, 0], h / K[1, 1]) / 2
            if _radial_monotonic(dist, 1.3 * r_corner):
                break
        cams[name] = CameraModel(name, w, h, K, dist)
    return cams


def _make_board() -> dict[int, BoardTag]:
    board = {}
    for i in range(BOARD_COLS * BOARD_ROWS):
        col, row = i % BOARD_COLS, i // BOARD_COLS
        x = (col - (BOARD_COLS - 1) / 2) * BOARD_PITCH
        y = ((BOARD_ROWS - 1) / 2 - row) * BOARD_PITCH
        board[i] = BoardTag(BOARD_TAG_SIZE, make_T(np.eye(3), [x, y, 0.0]))
    return board


def _make_left_T_right(rng: np.random.Generator) -> np.ndarray:
    rv = rng.normal(0, np.radians(0.3), 3)
    rv *= min(1.0, np.radians(0.9) / max(np.linalg.norm(rv), 1e-12))
    t = [rng.uniform(0.118, 0.122), rng.normal(0, 0.0008), rng.normal(0, 0.0008)]
    return make_T(rodrigues(rv), t)


# --------------------------------------------------------------------------- objects
@dataclass
class _Prim:
    mesh: trimesh.Trimesh
    salient: np.ndarray          # (k, 3) corner / rim vertices worth clicking


def _box(ext, centre) -> _Prim:
    m = trimesh.creation.box(extents=ext, transform=make_T(np.eye(3), centre))
    return _Prim(m, np.array(m.vertices))


def _cyl(r, h, centre, sections=32) -> _Prim:
    m = trimesh.creation.cylinder(radius=r, height=h, sections=sections, transform=make_T(np.eye(3), centre))
    v = np.array(m.vertices)
    rim = np.hypot(v[:, 0] - centre[0], v[:, 1] - centre[1]) > 1e-9
    return _Prim(m, v[rim])


def _inside_convex(mesh: trimesh.Trimesh, p: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """(n,) points inside or on a convex mesh."""
    n = mesh.face_normals
    v0 = mesh.triangles[:, 0]
    return np.all(np.einsum("fk,nfk->nf", n, p[:, None, :] - v0[None]) <= tol, axis=1)


def _fps(points: np.ndarray, k: int, start: int) -> list[int]:
    sel = [start]
    dmin = np.linalg.norm(points - points[start], axis=1)
    while len(sel) < min(k, len(points)):
        i = int(np.argmax(dmin))
        sel.append(i)
        dmin = np.minimum(dmin, np.linalg.norm(points - points[i], axis=1))
    return sel


def _object_templates(rng: np.random.Generator):
    """name -> (primitives, kind) with kind in {"none", "discrete", "continuous"}; dims jittered +-10%."""
    def j(x):
        return x * rng.uniform(0.9, 1.1)

    out = {}
    L, W, H, r, hp = j(0.15), j(0.085), j(0.014), j(0.011), j(0.04)
    a, b = 0.3 * L, 0.22 * W
    out["twinpost"] = ([_box([L, W, H], [0, 0, H / 2]), _cyl(r, hp, [a, b, H + hp / 2]),
                        _cyl(r, hp, [-a, -b, H + hp / 2])], "discrete")
    L, W, t, hu, rk, hk = j(0.16), j(0.05), j(0.012), j(0.075), j(0.009), j(0.018)
    out["bracket"] = ([_box([L, W, t], [0, 0, t / 2]), _box([t, W, hu], [L / 2 - t / 2, 0, hu / 2]),
                       _cyl(rk, hk, [-0.25 * L, 0.2 * W, t + hk / 2])], "none")
    L, W, hh, lh, wh, dh = j(0.2), j(0.024), j(0.02), j(0.032), j(0.10), j(0.03)
    out["hammer"] = ([_box([L, W, hh], [0, 0, hh / 2]),
                      _box([lh, wh, dh], [L / 2 - lh / 2, 0.15 * wh, dh / 2])], "none")
    th, arm1, arm2, sp = j(0.025), j(0.09), j(0.06), j(0.11)
    out["clamp"] = ([_box([0.02, sp, th], [-0.04, 0, th / 2]),
                     _box([arm1, 0.02, th], [-0.05 + arm1 / 2, sp / 2 - 0.01, th / 2]),
                     _box([arm2, 0.02, th], [-0.05 + arm2 / 2, -sp / 2 + 0.01, th / 2]),
                     _cyl(0.008, 0.02, [-0.05 + arm1 - 0.012, sp / 2 - 0.01, th + 0.01])], "none")
    r, h = j(0.04), j(0.095)
    out["mug"] = ([_cyl(r, h, [0, 0, h / 2]), _box([0.028, 0.012, 0.05], [r + 0.011, 0, 0.62 * h])], "none")
    L, W, H1, L2, H2 = j(0.11), j(0.07), j(0.03), j(0.05), j(0.035)
    out["block"] = ([_box([L, W, H1], [0, 0, H1 / 2]), _box([L2, W, H2], [L / 2 - L2 / 2, 0, H1 + H2 / 2]),
                     _cyl(0.012, 0.02, [-0.25 * L, 0.2 * W, H1 + 0.01])], "none")
    rf, hf, rb, hb = j(0.028), 0.012, j(0.038), j(0.09)
    out["cup"] = ([_cyl(rf, hf, [0, 0, hf / 2], 64), _cyl(rb, hb, [0, 0, hf + hb / 2], 64)], "continuous")
    return out


_NONSYM_ORDER = ("bracket", "hammer", "clamp", "mug", "block")


def _build_object(name: str, prims: list[_Prim], kind: str, rng: np.random.Generator):
    """Mesh (object frame), keypoints (n, 3), Symmetry; origin at the bounding-box centre (on the axis if symmetric)."""
    mesh = trimesh.util.concatenate([p.mesh for p in prims])
    centre = mesh.bounds.mean(0)
    if kind != "none":
        centre[:2] = 0.0
    mesh.apply_translation(-centre)
    if kind == "continuous":
        foot, body = prims
        kp = []
        zf0, zb0 = foot.mesh.bounds[0, 2], body.mesh.bounds[0, 2]
        zb1 = body.mesh.bounds[1, 2]
        rb = np.max(np.hypot(*body.salient[:, :2].T))
        rf = np.max(np.hypot(*foot.salient[:, :2].T))
        step = 2 * np.pi / 64
        for z, rr, angles in ((zb1, rb, [0, 16, 32, 48]), (zb0, rb, [8, 24, 40, 56]), (zf0, rf, [4, 36])):
            for k in angles:
                kp.append([rr * np.cos(k * step), rr * np.sin(k * step), z])
        kp.append([0.0, 0.0, zb1])        # the top's centre, on the axis (a bottle's cap): any phase fits it
        kp = np.array(kp) - centre
        # snap to the mesh's own vertices so the keypoints lie exactly on it
        v = np.asarray(mesh.vertices)
        kp = v[np.argmin(np.linalg.norm(v[None] - kp[:, None], axis=2), axis=1)]
        sym = Symmetry("continuous", np.zeros((0, len(kp)), np.int64), np.array([0.0, 0.0, 1.0]), np.zeros(3))
        return mesh, kp, sym
    cand = []
    for i, p in enumerate(prims):
        keep = np.ones(len(p.salient), bool)
        for k, q in enumerate(prims):
            if k != i:
                keep &= ~_inside_convex(q.mesh, p.salient)
        cand.append(p.salient[keep])
    cand = np.unique(np.round(np.concatenate(cand), 12), axis=0) - centre
    start = int(np.argmax(np.linalg.norm(cand - cand.mean(0), axis=1)))
    if kind == "discrete":
        S = np.diag([-1.0, -1.0, 1.0])              # 180 deg about the object z axis
        cand = cand[np.hypot(cand[:, 0], cand[:, 1]) > 0.01]
        m = int(rng.integers(4, 7))                  # 8..12 keypoints in exact pairs
        sel = [start]
        dmin = np.minimum(np.linalg.norm(cand - cand[start], axis=1),
                          np.linalg.norm(cand - cand[start] @ S.T, axis=1))
        while len(sel) < m:
            i = int(np.argmax(dmin))
            sel.append(i)
            dmin = np.minimum(dmin, np.minimum(np.linalg.norm(cand - cand[i], axis=1),
                                               np.linalg.norm(cand - cand[i] @ S.T, axis=1)))
        half = cand[sel]
        kp = np.concatenate([half, half @ S.T])
        perm = np.r_[np.arange(m, 2 * m), np.arange(0, m)]
        sym = Symmetry("discrete", perm[None].astype(np.int64))
        return mesh, kp, sym
    k = int(rng.integers(8, 13))
    kp = cand[_fps(cand, k, start)]
    return mesh, kp, Symmetry()


def symmetry_transform(sym: Symmetry) -> np.ndarray | None:
    """The (4, 4) object-frame transform S of a simulated discrete symmetry (180 deg about z), else None."""
    if sym.type != "discrete":
        return None
    return make_T(np.diag([-1.0, -1.0, 1.0]), np.zeros(3))


# --------------------------------------------------------------------------- placement
def _place(rng, preset: _Preset, meshes: dict[str, trimesh.Trimesh], n_markers: int):
    names = sorted(meshes, key=lambda n: -np.max(np.hypot(*meshes[n].vertices[:, :2].T)))
    scale = 1.0
    for _ in range(50):
        placed = []          # (xy, radius)
        poses = {}
        ok = True
        for n in names:
            v = meshes[n].vertices
            rho = float(np.max(np.hypot(v[:, 0], v[:, 1]))) + 0.003
            area = preset.object_area_m * scale
            for _ in range(500):
                xy = _disc(rng, max(area - 0.6 * rho, 0.02))
                if all(np.linalg.norm(xy - q) > rho + rq + 0.015 for q, rq in placed):
                    break
            else:
                ok = False
                break
            yaw = rng.uniform(-np.pi, np.pi)
            tilt_axis = rng.uniform(0, 2 * np.pi)
            tilt = np.radians(rng.uniform(0, 1.0)) * np.array([np.cos(tilt_axis), np.sin(tilt_axis), 0.0])
            R = rodrigues(tilt) @ _rz(yaw)
            z = -float(np.min(v @ R[2]))
            poses[n] = make_T(R, [xy[0], xy[1], z])
            placed.append((xy, rho))
        if not ok:
            scale *= 1.05
            continue
        markers = []
        ids = np.sort(rng.choice(20, n_markers, replace=False))
        sizes = np.round(rng.uniform(0.035, 0.05, n_markers), 4)
        tilted = set(rng.choice(n_markers, 2, replace=False).tolist())
        for k in range(n_markers):
            rho = sizes[k] / np.sqrt(2) + 0.004
            for _ in range(1000):
                xy = _disc(rng, preset.marker_area_m * scale)
                if all(np.linalg.norm(xy - q) > rho + rq + 0.01 for q, rq in placed):
                    break
            else:
                ok = False
                break
            yaw = rng.uniform(-np.pi, np.pi)
            R, z = _rz(yaw), 0.0
            if k in tilted:
                ax = rng.uniform(0, 2 * np.pi)
                R = rodrigues(np.radians(rng.uniform(3, 6)) * np.array([np.cos(ax), np.sin(ax), 0.0])) @ R
                z = rng.uniform(0.005, 0.02)
            markers.append((int(ids[k]), float(sizes[k]), make_T(R, [xy[0], xy[1], z])))
            placed.append((xy, rho))
        if ok:
            return poses, markers
        scale *= 1.05
    raise RuntimeError("could not place the objects and markers without overlap")


def _disc(rng, radius: float) -> np.ndarray:
    r = radius * np.sqrt(rng.uniform())
    a = rng.uniform(0, 2 * np.pi)
    return np.array([r * np.cos(a), r * np.sin(a)])


def _static_poses(rng, views: dict[str, _View], check_pts: np.ndarray) -> dict[str, np.ndarray]:
    for _ in range(200):
        theta = np.radians(rng.uniform(45, 65))          # angle between the two viewing directions
        e = np.radians(rng.uniform(38, 55, 2))           # elevations
        cos_d = (np.cos(theta) - np.sin(e[0]) * np.sin(e[1])) / (np.cos(e[0]) * np.cos(e[1]))
        dphi = np.arccos(np.clip(cos_d, -1, 1)) * rng.choice([-1, 1])
        az = rng.uniform(-np.pi, np.pi)
        out = {}
        ok = True
        for k, name in enumerate(views):
            a = az + k * dphi
            dist = rng.uniform(1.05, 1.45)
            target = np.r_[rng.uniform(-0.03, 0.03, 2), 0.0]
            eye = target + dist * np.array([np.cos(e[k]) * np.cos(a), np.cos(e[k]) * np.sin(a), np.sin(e[k])])
            T = _look_at(eye, target, np.radians(rng.uniform(-3, 3)))
            uv, inside = views[name].project(transform_points(inv_T(T), check_pts))
            m = 40
            if not (inside.all() and np.all(uv >= m) and np.all(uv[:, 0] <= views[name].cam.width - m)
                    and np.all(uv[:, 1] <= views[name].cam.height - m)):
                ok = False
                break
            out[name] = T
        if ok:
            return out
    raise RuntimeError("could not place the static cameras")


def _trajectory(rng, n: int) -> np.ndarray:
    """world_T_left (n, 4, 4): a hand-held loop around the table with jitter."""
    t = np.arange(n) / FPS
    s = np.arange(n) / max(n - 1, 1)
    tau = 2 * np.pi

    def slow(amp, cycles_lo=0.6, cycles_hi=2.5):
        return amp * np.sin(tau * rng.uniform(cycles_lo, cycles_hi) * s + rng.uniform(0, tau))

    def shake(amp, n_terms=3):
        out = np.zeros(n)
        for _ in range(n_terms):
            out += amp * rng.uniform(0.5, 1.0) * np.sin(tau * rng.uniform(0.3, 2.5) * t + rng.uniform(0, tau))
        return out

    sweep = rng.uniform(1.7, 2.3) * np.pi * rng.choice([-1, 1])
    phi = rng.uniform(-np.pi, np.pi) + sweep * s + slow(0.12)
    radius = np.clip(rng.uniform(0.56, 0.72) + slow(0.12) + slow(0.04), 0.46, 0.9)
    height = np.clip(rng.uniform(0.38, 0.5) + slow(0.08) + slow(0.03), 0.31, 0.6)
    eye = np.stack([radius * np.cos(phi), radius * np.sin(phi), height], -1)
    eye += np.stack([shake(0.003) for _ in range(3)], -1) + rng.normal(0, 0.0002, (n, 3))
    target = np.stack([slow(0.04), slow(0.04), 0.02 + slow(0.02)], -1)
    roll = np.radians(rng.uniform(-5, 5)) + slow(np.radians(4))
    T = _look_at(eye, target, roll)
    jitter = np.stack([shake(np.radians(0.3)) for _ in range(3)], -1) + rng.normal(0, np.radians(0.02), (n, 3))
    T[:, :3, :3] = T[:, :3, :3] @ rodrigues(jitter)
    return T


# --------------------------------------------------------------------------- detections
def _detect_tags(view: _View, world_T_cam: np.ndarray, corners_w: np.ndarray, world_T_tags: np.ndarray,
                 occluder: _Occluder | None):
    """True raw corners (n, m, 4, 2) of m tags seen from n poses, and the detectable mask (n, m)."""
    n, m = len(world_T_cam), len(corners_w)
    cam_p = transform_points(inv_T(world_T_cam), corners_w.reshape(-1, 3))          # (n, 4m, 3)
    uv, inside = view.project(cam_p)
    uv = uv.reshape(n, m, 4, 2)
    ok = inside.reshape(n, m, 4).all(axis=2)
    centres = world_T_tags[:, :3, 3]
    normals = world_T_tags[:, :3, 2]
    to_cam = world_T_cam[:, None, :3, 3] - centres[None]
    cosang = np.einsum("nmk,mk->nm", to_cam, normals) / np.linalg.norm(to_cam, axis=2)
    ok &= cosang > np.cos(np.radians(MAX_VIEW_ANGLE_DEG))
    with np.errstate(invalid="ignore"):
        sides = np.linalg.norm(uv - np.roll(uv, -1, axis=2), axis=3).min(axis=2)
        ok &= sides >= MIN_SIDE_PX
    if occluder is not None and ok.any():
        fi, ti = np.nonzero(ok)
        origins = np.repeat(world_T_cam[fi, :3, 3], 4, axis=0)
        targets = corners_w[ti].reshape(-1, 3)
        vis = occluder.visible(origins, targets, tol=1e-4).reshape(-1, 4).all(axis=1)
        ok[fi[~vis], ti[~vis]] = False
    return uv, ok


def _round_px(a: np.ndarray) -> np.ndarray:
    return np.round(a, PX_DECIMALS) + 0.0


# --------------------------------------------------------------------------- the simulation
def simulate(preset: str = "small", seed: int = 0, noise: SimNoise | None = None, *,
             n_frames: int | None = None, continuous_object: bool = False,
             noise_seed: int | None = None) -> SimulatedScene:
    """Simulate one capture (see the module docstring for the set-up).

    Args:
        preset: "small" (150 rig frames, 3 objects, 8 annotated frames each,
            30 + 30 static frames) or "paperlike" (2,100 rig frames at 15 fps,
            5 objects, 20 annotated frames each, 150 + 150 static frames).
        seed: the only source of randomness; same seed -> identical output.
        noise: :class:`SimNoise` (default ``SimNoise()``).
        n_frames: overrides the preset's rig frame count.
        continuous_object: add a body of revolution ("cup") with a continuous
            symmetry about its z axis.
        noise_seed: if given, the static and rig corner noise are drawn from
            ``SeedSequence([seed, noise_seed])`` instead: the same geometry,
            detections, misses and clicks with another draw of the camera
            side's errors (for calibration runs; the ground truth is
            unchanged).

    Detections: static cameras add a bias per (camera, phase, tag, corner)
    drawn once (``static_bias_px``) plus per-frame jitter
    (``static_jitter_px``); rig corners get iid ``rig_corner_px``. Every rig
    frame is listed (possibly with empty views); every static frame too.

    Clicks: for each object, the candidate frames are rig frames with >= 2
    markers detected in the left or the right view (stricter than the default
    valid-frame rule, which ``noise["valid_rig_frames"]`` counts) in which
    the object is well in view of the left camera (its bounding-box centre
    projects inside the image and >= 60% of its keypoints are visible). The
    annotated frames are picked by farthest-point sampling of the left
    camera's world position, starting from a random candidate. In each, every
    keypoint visible in the left view is clicked, and with probability
    ``RIGHT_CLICK_P`` every keypoint visible in the right view. Visible:
    in front, inside the image (2 px margin), and the first hit of the ray
    from the camera centre through any object mesh is within 2 mm of the
    keypoint. uv = CameraModel.project + N(0, click_px) per coordinate.

    Outliers: round(outlier_click_fraction * n_clicks) clicks (chosen
    uniformly) are moved by a magnitude uniform in ``outlier_px`` in a
    random direction (redrawn so that they stay inside the image). Their
    1-based annotations.jsonl lines are ``noise["outlier_lines"]``.

    Symmetric swaps: round(swapped_symmetric_fraction * n) of the n annotated
    frames of the discrete-symmetric object are labelled as the annotator
    would for the twin pose ``world_T_object @ S``, with ``S * kp[i] =
    kp[p[i]]``: under the twin pose keypoint i sits where true keypoint p[i]
    is, so the click labelled i is at the pixel of true keypoint p[i] (it is
    clicked iff true keypoint p[i] is visible). Both views of a swapped frame
    are swapped. They are listed in ``noise["swapped_sets"]`` as
    ``{"object", "frame", "permutation": p}`` (the scene.json row; p is an
    involution, so p == p^-1 and the direction of the relabelling is not
    ambiguous; it is what a solver should report in flags.json "relabels").

    Continuous symmetry: an annotator cannot tell one rim point of a body of
    revolution from another, so each annotated frame of the ``cup`` (both
    views) is labelled by ``world_T_object @ R_axis(phi_f)`` with phi_f a
    random multiple of 2 pi / 64 (which keeps the points on the 64-gon mesh);
    ``noise["continuous_phase"] = {object: {"frame": phi_f}}``.

    Clicks are written sorted by object (scene order), frame, view, keypoint.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r} (known: {sorted(PRESETS)})")
    P = PRESETS[preset]
    noise = SimNoise() if noise is None else noise
    n_rig = P.n_frames if n_frames is None else int(n_frames)
    if n_rig < 1:
        raise ValueError(f"n_frames must be positive, got {n_rig}")
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(8)]
    g_geo, g_traj, g_static, g_rig, g_miss, g_click, g_out, g_swap = streams
    if noise_seed is not None:
        g_static, g_rig = (np.random.default_rng(s)
                           for s in np.random.SeedSequence([int(seed), int(noise_seed)]).spawn(2))

    # ---- geometry
    cams = _make_cameras(g_geo)
    views = {n: _View(c) for n, c in cams.items()}
    left_T_right = _make_left_T_right(g_geo)
    board = _make_board()
    templates = _object_templates(g_geo)
    names = ["twinpost", *_NONSYM_ORDER[:P.n_objects - 1]]
    if continuous_object:
        names.append("cup")
    meshes, keypoints, symmetries = {}, {}, {}
    for n in names:
        prims, kind = templates[n]
        meshes[n], keypoints[n], symmetries[n] = _build_object(n, prims, kind, g_geo)
    world_T_object, marker_list = _place(g_geo, P, meshes, P.n_markers)
    marker_ids = np.array([m[0] for m in marker_list], np.int64)
    marker_sizes = {m[0]: m[1] for m in marker_list}
    world_T_marker = np.array([m[2] for m in marker_list])
    marker_corners = np.array([transform_points(T, tag_corners_local(s)) for _, s, T in marker_list])
    board_ids = np.array(sorted(board), np.int64)
    world_T_board = np.array([board[i].world_T_tag for i in board_ids])
    board_corners = np.array([transform_points(board[i].world_T_tag, tag_corners_local(board[i].size))
                              for i in board_ids])
    world_meshes = []
    for n in names:
        wm = meshes[n].copy()
        wm.apply_transform(world_T_object[n])
        world_meshes.append(wm)
    occluder = _Occluder(world_meshes)
    ring = np.array([[P.marker_area_m * 1.1 * np.cos(a), P.marker_area_m * 1.1 * np.sin(a), z]
                     for a in np.linspace(0, 2 * np.pi, 12, endpoint=False) for z in (0.0, 0.15)])
    check = np.concatenate([board_corners.reshape(-1, 3), ring])
    statics = ("static_1", "static_2")
    world_T_static = _static_poses(g_geo, {n: views[n] for n in statics}, check)

    # ---- rig trajectory (redrawn until most frames see >= 2 markers)
    for attempt in range(20):
        world_T_left = _trajectory(g_traj, n_rig)
        world_T_right = world_T_left @ left_T_right
        rig_uv, rig_ok = [], []
        for vname, T in (("left", world_T_left), ("right", world_T_right)):
            uv, ok = _detect_tags(views[vname], T, marker_corners, world_T_marker, occluder)
            rig_uv.append(uv)
            rig_ok.append(ok)
        seen = np.maximum(rig_ok[0].sum(1), rig_ok[1].sum(1))
        if np.mean(seen >= 2) >= MIN_VALID_RIG_FRACTION:
            break
    rig_uv = np.stack(rig_uv, 1)      # (n, 2, m, 4, 2)
    rig_ok = np.stack(rig_ok, 1)      # (n, 2, m)
    rig_ok &= g_miss.uniform(size=rig_ok.shape) >= noise.miss_rate
    rig_meas = _round_px(rig_uv + noise.rig_corner_px * g_rig.standard_normal(rig_uv.shape))
    rig_ok &= ~quads_reversed(rig_meas)        # noise turned round (a detector reports no such quad)
    fi, vi, ti = np.nonzero(rig_ok)
    frames = np.arange(n_rig, dtype=np.int64)
    det_corners, det_ids, bad_corner, misread = _corrupt_rig(noise, int(seed), rig_meas[fi, vi, ti], fi, vi, ti,
                                                             marker_ids)
    keep = ~quads_reversed(det_corners)        # a corner moved across its tag: no detector reports that quad
    fi, vi, det_ids, det_corners = fi[keep], vi[keep], det_ids[keep], det_corners[keep]
    bad_corner, misread = bad_corner[keep], misread[keep]
    rig_det = RigDetections(frames, np.round(frames / FPS, 6), fi.astype(np.int64), vi.astype(np.int8),
                            det_ids, det_corners, fi.astype(np.int64) + 1)
    # the clicks go to frames with >= 2 tags in one view (the rig pose well fixed); `valid_rig_frames` counts
    # the default recipe's rule, as the solver applies it: distinct markers or corners over both views
    n_seen = np.maximum(rig_ok[:, 0].sum(1), rig_ok[:, 1].sum(1))
    annotatable = n_seen >= 2
    valid = ValidFrames().passes((rig_ok[:, 0] | rig_ok[:, 1]).sum(1), 4 * rig_ok.sum((1, 2)))

    # ---- static cameras
    n_st = P.n_static
    static_det = {}
    for cname in statics:
        T = world_T_static[cname][None]
        parts = []
        for phase, (corners, Ts, ids, occ) in enumerate(((board_corners, world_T_board, board_ids, None),
                                                         (marker_corners, world_T_marker, marker_ids, occluder))):
            uv, ok = _detect_tags(views[cname], T, corners, Ts, occ)          # (1, m, 4, 2), (1, m)
            m = len(ids)
            bias = noise.static_bias_px * g_static.standard_normal((m, 4, 2))
            jit = noise.static_jitter_px * g_static.standard_normal((n_st, m, 4, 2))
            det = np.broadcast_to(ok, (n_st, m)) & (g_miss.uniform(size=(n_st, m)) >= noise.miss_rate)
            meas = _round_px(uv + bias[None] + jit)
            det &= ~quads_reversed(meas)
            f, t = np.nonzero(det)
            parts.append((f + phase * n_st, np.full(len(f), phase, np.int8), ids[t], meas[f, t]))
        fr = np.concatenate([p[0] for p in parts]).astype(np.int64)
        static_det[cname] = StaticDetections(
            cname, np.arange(2 * n_st, dtype=np.int64), np.repeat(np.array([0, 1], np.int8), n_st), fr,
            np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]).astype(np.int64),
            np.concatenate([p[3] for p in parts]).reshape(-1, 4, 2), fr + 1)

    # ---- clicks
    rig_views = {"left": (views["left"], world_T_left), "right": (views["right"], world_T_right)}

    def kp_visible(obj: str, vname: str, f: int, world_T_obj: np.ndarray):
        """Raw pixels and visibility of the object's keypoints under pose world_T_obj in one rig view."""
        view, Ts = rig_views[vname]
        kw = transform_points(world_T_obj, keypoints[obj])
        uv, inside = view.project(transform_points(inv_T(Ts[f]), kw))
        vis = inside.copy()
        if vis.any():
            vis[vis] = occluder.visible(Ts[f, :3, 3][None], kw[vis], KEYPOINT_HIT_TOL)
        return uv, vis

    click_rows = []          # (object, frame, view, label, uv_true)
    annotated, swapped_sets, continuous_phase = {}, [], {}
    positions = world_T_left[:, :3, 3]
    for obj in names:
        n_kp = len(keypoints[obj])
        T_true = world_T_object[obj]
        sym = symmetries[obj]
        centre_w = transform_points(T_true, meshes[obj].bounds.mean(0)[None])[0]
        kw = transform_points(T_true, keypoints[obj])
        _, c_in = views["left"].project(transform_points(inv_T(world_T_left), centre_w[None]))
        _, k_in = views["left"].project(transform_points(inv_T(world_T_left), kw))
        cand = np.flatnonzero(annotatable & c_in[:, 0] & (k_in.sum(1) >= WELL_IN_VIEW_FRACTION * n_kp))
        cache = {}

        def well_in_view(i, obj=obj, n_kp=n_kp, cache=cache, cand=cand, T_true=T_true):
            f = int(cand[i])
            cache[f] = kp_visible(obj, "left", f, T_true)
            return cache[f][1].sum() >= WELL_IN_VIEW_FRACTION * n_kp

        picked = _lazy_fps(g_click, positions[cand], P.n_annotated, well_in_view)
        chosen = sorted(int(cand[i]) for i in picked)
        annotated[obj] = chosen
        right_draw = g_click.uniform(size=len(chosen)) < RIGHT_CLICK_P
        # the pose the annotator labels by, per frame: the truth, its symmetric twin, or a turn about the axis
        annot_T = {f: T_true for f in chosen}
        if sym.type == "discrete" and chosen:
            k = int(round(noise.swapped_symmetric_fraction * len(chosen)))
            for f in sorted(int(f) for f in g_swap.choice(chosen, size=k, replace=False)) if k else []:
                annot_T[f] = T_true @ symmetry_transform(sym)
                swapped_sets.append({"object": obj, "frame": f,
                                     "permutation": [int(x) for x in sym.keypoint_permutations[0]]})
        if sym.type == "continuous" and chosen:
            steps = g_click.integers(0, CONTINUOUS_PHASE_STEPS, size=len(chosen))
            continuous_phase[obj] = {}
            for f, st in zip(chosen, steps):
                phi = 2 * np.pi * int(st) / CONTINUOUS_PHASE_STEPS
                R = rodrigues(sym.axis * phi)
                annot_T[f] = T_true @ make_T(R, sym.point - R @ sym.point)
                continuous_phase[obj][str(f)] = float(phi)
        for f, do_right in zip(chosen, right_draw):
            for vname in ("left", "right") if do_right else ("left",):
                if vname == "left" and annot_T[f] is T_true:
                    uv, vis = cache[f]
                else:
                    uv, vis = kp_visible(obj, vname, f, annot_T[f])
                for j in np.flatnonzero(vis):
                    click_rows.append((obj, f, 0 if vname == "left" else 1, int(j), uv[j]))

    n_clicks = len(click_rows)
    if n_clicks:
        uv = np.array([r[4] for r in click_rows]) + noise.click_px * g_click.standard_normal((n_clicks, 2))
        n_out = int(round(noise.outlier_click_fraction * n_clicks))
        out_idx = np.sort(g_out.choice(n_clicks, size=n_out, replace=False)) if n_out else np.zeros(0, int)
        for i in out_idx:
            cam = cams[("left", "right")[click_rows[i][2]]]
            mag = g_out.uniform(*noise.outlier_px)
            for _ in range(50):
                a = g_out.uniform(0, 2 * np.pi)
                q = uv[i] + mag * np.array([np.cos(a), np.sin(a)])
                if 0 <= q[0] <= cam.width - 1 and 0 <= q[1] <= cam.height - 1:
                    break
            uv[i] = np.clip(q, 0, [cam.width - 1, cam.height - 1])
        ann = Annotations(np.array([r[0] for r in click_rows], dtype=str),
                          np.array([r[1] for r in click_rows], np.int64),
                          np.array([r[2] for r in click_rows], np.int8),
                          np.array([r[3] for r in click_rows], np.int64), _round_px(uv),
                          np.full(n_clicks, np.nan), np.arange(1, n_clicks + 1, dtype=np.int64))
    else:
        out_idx = np.zeros(0, int)
        ann = Annotations.empty()

    # ---- assemble
    objects = {n: ObjectModel(n, f"models/{n}.ply", keypoints[n], symmetries[n]) for n in names}
    spec = SceneSpec(f"sim_{preset}_{int(seed)}", "tag36h11", cams, statics, Rig("left", "right", left_T_right),
                     board, {int(i): marker_sizes[int(i)] for i in marker_ids}, objects)
    scene = Scene(Path("."), spec, static_det, rig_det, ann)
    noise_dict = {
        "preset": preset, "seed": int(seed),
        "static_bias_px": float(noise.static_bias_px), "static_jitter_px": float(noise.static_jitter_px),
        "rig_corner_px": float(noise.rig_corner_px), "click_px": float(noise.click_px),
        "miss_rate": float(noise.miss_rate), "right_click_p": RIGHT_CLICK_P,
        "outlier_clicks": float(noise.outlier_click_fraction), "outlier_px": [float(x) for x in noise.outlier_px],
        "outlier_lines": [int(i) + 1 for i in out_idx],
        "outlier_corner_fraction": float(noise.outlier_corner_fraction),
        "outlier_corner_px": [float(x) for x in noise.outlier_corner_px],
        "outlier_corner_detections": [[int(rig_det.frame[i]), int(rig_det.view[i]), int(rig_det.tag[i])]
                                      for i in np.flatnonzero(bad_corner)],
        "misread_id_fraction": float(noise.misread_id_fraction),
        "misread_id_detections": [[int(rig_det.frame[i]), int(rig_det.view[i]), int(marker_ids[ti[keep][i]]),
                                   int(rig_det.tag[i])] for i in np.flatnonzero(misread)],
        "swapped_symmetric": float(noise.swapped_symmetric_fraction), "swapped_sets": swapped_sets,
        "continuous_phase": continuous_phase,
        "annotated_frames": annotated,
        "n_rig_frames": int(n_rig), "valid_rig_frames": int(valid.sum()),
        "continuous_object": bool(continuous_object),
        "symmetric_objects": {n: ("rotation 180 deg about object z" if symmetries[n].type == "discrete" else
                                  "continuous about object z") for n in names if symmetries[n].type != "none"},
    }
    truth = SceneEstimate(
        {n: world_T_static[n] for n in statics},
        {int(i): marker_corners[k] for k, i in enumerate(marker_ids)},
        {n: world_T_object[n] for n in names},
        frames.copy(), world_T_left, {"noise": noise_dict})
    return SimulatedScene(scene, truth, meshes)


def _corrupt_rig(noise: SimNoise, seed: int, corners: np.ndarray, fi: np.ndarray, vi: np.ndarray, ti: np.ndarray,
                 marker_ids: np.ndarray):
    """The rig detections' gross errors, from a stream of their own (the rest of the scene is the same
    with and without): round(outlier_corner_fraction * n) detections (chosen uniformly) get one corner moved
    by a magnitude uniform in outlier_corner_px in a random direction; round(misread_id_fraction * n)
    others are reported with the id of a marker that view of that frame does not otherwise report (the
    file holds one quad per id and view: an id seen twice had lost one of the two when written; where
    there is none, that detection is read right). Returns (corners, ids, moved, misread)."""
    n = len(corners)
    g = np.random.default_rng([seed, 0xC0 + 0xDE])
    corners, ids = corners.copy(), marker_ids[ti].copy()
    n_bad = int(round(noise.outlier_corner_fraction * n))
    n_mis = int(round(noise.misread_id_fraction * n)) if len(marker_ids) > 1 else 0
    pick = g.permutation(n)
    bad, mis = np.zeros(n, bool), np.zeros(n, bool)
    bad[pick[:n_bad]] = True
    mis[pick[n_bad:n_bad + n_mis]] = True
    for i in np.flatnonzero(bad):
        a, m = g.uniform(0, 2 * np.pi), g.uniform(*noise.outlier_corner_px)
        corners[i, g.integers(4)] += _round_px(m * np.array([np.cos(a), np.sin(a)]))
    key = fi.astype(np.int64) * 2 + vi
    for i in np.flatnonzero(mis):
        others = np.setdiff1d(marker_ids, ids[key == key[i]])
        if len(others) == 0:
            mis[i] = False
            continue
        ids[i] = others[g.integers(len(others))]
    return corners, ids, bad, mis


def _lazy_fps(rng, positions: np.ndarray, k: int, accept) -> list[int]:
    """Farthest-point sampling over the candidates ``accept(i)`` says yes to, testing lazily.

    Starts from a uniformly random accepted candidate. Equivalent to FPS over
    the accepted set, but ``accept`` (a ray test) runs only where needed.
    """
    n = len(positions)
    if n == 0 or k <= 0:
        return []
    alive = np.ones(n, bool)
    start = None
    for i in rng.permutation(n):
        alive[i] = False
        if accept(int(i)):
            start = int(i)
            break
    if start is None:
        return []
    sel = [start]
    dmin = np.linalg.norm(positions - positions[start], axis=1)
    while len(sel) < k and alive.any():
        i = int(np.argmax(np.where(alive, dmin, -np.inf)))
        alive[i] = False
        if accept(i):
            sel.append(i)
            dmin = np.minimum(dmin, np.linalg.norm(positions - positions[i], axis=1))
    return sel


# --------------------------------------------------------------------------- writing
def write_scene(sim: SimulatedScene, out_dir) -> Path:
    """Write scene.json, detections/*.jsonl, annotations.jsonl, ground_truth.json and models/*.ply.

    Every file is written atomically (scene_io savers; binary PLY for meshes).
    Returns ``out_dir`` as a Path.
    """
    out = Path(out_dir)
    save_scene(sim.scene, out)
    save_ground_truth(sim.truth, out / "ground_truth.json")
    for name, obj in sim.scene.spec.objects.items():
        write_bytes_atomic(out / obj.model, sim.meshes[name].export(file_type="ply"))
    return out


def annotate(sim: SimulatedScene, obj: str, frames, rng: np.random.Generator, click_px: float | None = None,
             right_p: float = RIGHT_CLICK_P) -> Annotations:
    """A simulated annotator: clicks every visible keypoint of ``obj`` in the left view of each frame
    (and the right view with probability ``right_p``), true projection + N(0, click_px).

    Used to measure frame-suggestion methods (bench/bench_suggest.py). Line numbers are 0 (unset).
    """
    spec = sim.scene.spec
    truth = sim.truth
    click_px = sim.truth.extra.get("noise", {}).get("click_px", 1.0) if click_px is None else click_px
    views = {"left": ImageView(spec.cameras[spec.rig.left]), "right": ImageView(spec.cameras[spec.rig.right])}
    occ = Occluder([m.copy().apply_transform(truth.world_T_object[n]) for n, m in sim.meshes.items()])
    kp = spec.objects[obj].keypoints
    kw = transform_points(truth.world_T_object[obj], kp)
    rows = []
    for f in frames:
        i = int(np.searchsorted(truth.rig_frames, f))
        Tl = truth.world_T_left[i]
        for v, vname in enumerate(("left", "right")):
            if v == 1 and rng.uniform() >= right_p:
                continue
            Tc = Tl if v == 0 else Tl @ spec.rig.left_T_right
            uv, inside = views[vname].project(transform_points(inv_T(Tc), kw))
            vis = inside.copy()
            if vis.any():
                vis[vis] = occ.visible(Tc[:3, 3][None], kw[vis], KEYPOINT_HIT_TOL)
            for k in np.flatnonzero(vis):
                rows.append((int(f), v, int(k), uv[k] + click_px * rng.standard_normal(2)))
    n = len(rows)
    return Annotations(np.full(n, obj, dtype=f"U{max(len(obj), 1)}"), np.array([r[0] for r in rows], np.int64),
                       np.array([r[1] for r in rows], np.int8), np.array([r[2] for r in rows], np.int64),
                       _round_px(np.array([r[3] for r in rows]).reshape(-1, 2)), np.full(n, np.nan),
                       np.zeros(n, np.int64))
