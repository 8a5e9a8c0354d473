"""Photo-like synthetic images of a simulated capture, with exact tag corners.

:func:`render_scene_images` turns a :class:`~stereobj_ba.simulate.SimulatedScene`
into the contract's ``images/`` directory (``images/<static camera>/<frame:06d>.png``,
``images/rig/left|right/<frame:06d>.png``, ``images/<static camera>/targets.json``)
plus ``images/truth_corners.json``, the true raw-pixel corners of every tag
drawn in every image, so that a detector (``detect``) can be scored on it.
:func:`render_tag_image` renders one image of any set of tags.

Geometry is exact through the true lens (every OpenCV distortion model):
each output pixel is *inverse-mapped*. A per-camera ray map holds the
normalised ray of every pixel centre (exact :meth:`CameraModel.normalize` on a
4 px grid, bilinearly interpolated: < 1e-3 px off). For every planar layer
(table, white paper, tag) the rays of an ss x ss supersample grid inside the
layer's projected bounding box are intersected with the layer's plane (one
homography from normalised coordinates to texture coordinates), the texture
is point-sampled (exact cell lookup) and the samples are box-averaged: an
anti-aliased, distortion-exact render whose black-border corners project to
``CameraModel.project(world corners)`` with no approximation but the
supersampling.

The printed tag is OpenCV's ``cv2.aruco.generateImageMarker`` for the family
(tag36h11: 8 x 8 cells, the 6 x 6 data bits inside a 1-cell black border;
the scene's tag ``size`` is the outer edge of that black border), on white
paper with a quiet zone. Texture row 0 / column 0 (the generated image's
top-left) is the tag's top-left in its own frame (x right, y up, z out of the
face), i.e. corner 0 of :func:`stereobj_ba.frames.tag_corners_local`, which is
the corner OpenCV's ArucoDetector reports first (checked by tests/test_render.py).

Realism (what a detector must cope with): a textured table in the world
(low-frequency albedo noise, wood-like grain, papers with text, pens, cables,
dark boxes, tag-like dark squares) seen in perspective, a floor beyond it;
object meshes drawn over the tags (painter's algorithm, Lambert shading) with
soft shadows; a smooth illumination gain field and vignette; Gaussian optical
blur and, for the hand-held rig, sometimes motion blur; gamma; signal-dependent
sensor noise; optional JPEG round trip. Draw order: table -> papers and tags ->
shadows -> meshes.

What detectors make of it (measured, see tests/test_render.py): the render is exact (the area inside a
rendered black square matches the true distorted outline to < 0.01 px of edge offset; AprilTag 3 corners
on a gamma-1 render are within ~0.08 px median). But blur in linear light followed by the camera's gamma
moves every detected corner of a black-bordered tag *inward*, as on real photos: with the default look
(gamma 2.0-2.4, blur sigma 0.5-1.2 px) OpenCV's SUBPIX corners sit ~0.8 px and AprilTag 3's ~0.55 px
inside the true corners (gamma 1: ~0.3 px and ~0.08 px). ``gamma=1.0`` gives a linear camera.

Speed (one core, OpenCV single-threaded): ~29 ms per 1280x720 rig image, ~52 ms per 1920x1080 image
rendered from scratch, ~10 ms per further frame of a tripod camera (its clean image is cached per target);
PNG encoding adds ~20 / ~44 ms. ``render_tag_image(background=None)`` also draws an image-space table
each call: pass a :func:`make_table` Table to reuse one.

Randomness: everything is drawn from ``numpy.random.SeedSequence`` streams
keyed by (seed, stream, frame), so an image depends only on the seed, its
camera and its frame, not on which other frames are rendered or on the
number of workers.
"""
from __future__ import annotations

import os
import pickle
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from .camera import CameraModel
from .errors import StereoObjBAError
from .frames import inv_T, kabsch, make_T, rodrigues, tag_corners_local, transform_points
from .io.atomic import write_bytes_atomic, write_json_atomic

__all__ = ["FAMILIES", "Table", "tag_pattern", "make_table", "clutter_texture", "project_tag_corners",
           "render_tag_image", "render_scene_images", "image_relpath"]

FAMILIES = {
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag36h10": cv2.aruco.DICT_APRILTAG_36h10,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
}

RAY_GRID_PX = 4            # exact normalize() every 4 px, bilinear in between (< 1e-3 px)
COARSE_PX = 8              # grid of the smooth full-image fields (table texture coordinates, illumination)
NEAR_M = 0.01              # planes / faces closer than this to the camera plane are not drawn
TAG_SS = 3                 # supersampling of papers and tags (per axis)
MESH_SS = 2                # supersampling of meshes (per axis)
TEXELS_PER_CELL = 2        # tag texture resolution (exact: point sampled)
PAPER_WHITE = (0.80, 0.90)  # albedo ranges
INK_BLACK = (0.03, 0.07)
RIG_STREAMS = {"left": 100, "right": 101}


# --------------------------------------------------------------------------- tag patterns
@lru_cache(maxsize=4096)
def _pattern_cached(family: str, tag_id: int) -> np.ndarray:
    if family not in FAMILIES:
        raise ValueError(f"unknown tag family {family!r} (known: {sorted(FAMILIES)})")
    d = cv2.aruco.getPredefinedDictionary(FAMILIES[family])
    n = d.markerSize + 2
    if not 0 <= tag_id < len(d.bytesList):
        raise ValueError(f"{family} has no tag id {tag_id}")
    img = cv2.aruco.generateImageMarker(d, int(tag_id), n, borderBits=1)
    out = (img > 127).astype(np.uint8)
    out.setflags(write=False)
    return out


def tag_pattern(tag_id: int, family: str = "tag36h11") -> np.ndarray:
    """(n, n) uint8 cells of the printed tag, 1 = white, 0 = black; row 0 is the tag's top.

    n = data bits + 2 (tag36h11: 8): the 1-cell black border included, no
    white margin. Exactly ``cv2.aruco.generateImageMarker(dict, id, n)``.
    """
    return _pattern_cached(family, int(tag_id))


# --------------------------------------------------------------------------- textures
def clutter_texture(shape: tuple[int, int], rng: np.random.Generator, px_per_cm: float = 10.0) -> np.ndarray:
    """(h, w) float32 albedo of a cluttered table top: noise, grain, papers with text, pens, cables, boxes.

    ``px_per_cm`` sets the scale of the items (texels or pixels per cm).
    """
    h, w = int(shape[0]), int(shape[1])
    u = float(px_per_cm)

    def noise_field(cell_px: float, amp: float, aniso: float = 1.0) -> np.ndarray:
        gh = max(2, int(round(h / (cell_px / aniso))) + 2)
        gw = max(2, int(round(w / (cell_px * aniso))) + 2)
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        return amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)

    base = rng.uniform(0.28, 0.55)
    tex = np.full((h, w), base, np.float32)
    tex += noise_field(40 * u, 0.06) + noise_field(10 * u, 0.04) + noise_field(2.0 * u, 0.025)
    if rng.uniform() < 0.7:          # wood-like grain along one axis
        tex += noise_field(1.2 * u, 0.03, aniso=8.0)
    img = np.clip(tex * 255, 0, 255).astype(np.uint8)
    area_cm2 = h * w / u**2
    n_items = int(np.clip(area_cm2 / 900 * rng.uniform(0.6, 1.4), 3, 60))
    fonts = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX)
    letters = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789 .,-"))
    for _ in range(n_items):
        c = np.array([rng.uniform(0, w), rng.uniform(0, h)])
        kind = rng.choice(["paper", "paper", "note", "box", "square", "pen", "cable", "text"])
        ang = rng.uniform(0, 180)
        if kind in ("paper", "note", "box", "square"):
            if kind == "paper":
                sz = rng.uniform(10, 30, 2) * u
                val = rng.uniform(0.72, 0.92)
            elif kind == "note":
                sz = np.full(2, rng.uniform(4, 8)) * u
                val = rng.uniform(0.45, 0.8)
            elif kind == "box":
                sz = rng.uniform(3, 14, 2) * u
                val = rng.uniform(0.04, 0.3)
            else:                     # a dark square: tag-like, a detector's false-positive bait
                sz = np.full(2, rng.uniform(2, 6)) * u
                val = rng.uniform(0.03, 0.12)
            box = cv2.boxPoints(((float(c[0]), float(c[1])), (float(sz[0]), float(sz[1])), float(ang)))
            cv2.fillConvexPoly(img, np.round(box * 16).astype(np.int32), int(val * 255), cv2.LINE_AA, 4)
            if kind == "square" and rng.uniform() < 0.6:
                inner = cv2.boxPoints(((float(c[0]), float(c[1])), (float(sz[0] * 0.6), float(sz[1] * 0.6)),
                                       float(ang)))
                cv2.fillConvexPoly(img, np.round(inner * 16).astype(np.int32), int(rng.uniform(0.6, 0.9) * 255),
                                   cv2.LINE_AA, 4)
            if kind == "paper":       # lines of text, drawn on an upright patch warped with the sheet
                pw, ph = int(np.ceil(sz[0])) + 2, int(np.ceil(sz[1])) + 2
                if pw * ph > 4e6:
                    continue
                patch = np.zeros((ph, pw), np.uint8)
                fs = rng.uniform(0.25, 0.6) * u / 10
                line_h = max(3.0, 30 * fs)
                for k in range(int(max(1, (ph - 2 * line_h) // line_h))):
                    s = "".join(rng.choice(letters, int(rng.integers(8, 40))))
                    cv2.putText(patch, s, (int(0.08 * pw), int((k + 1.5) * line_h)), int(rng.choice(fonts)), fs,
                                255, max(1, int(round(fs * 1.5))), cv2.LINE_AA)
                patch[:, int(0.92 * pw):] = 0
                # boxPoints' corner 1 is the box's top-left of the upright patch (OpenCV >= 4.5.1 convention):
                # map patch corners to the box corners with an affine fit (any consistent choice will do)
                src = np.array([[0, ph], [0, 0], [pw, 0]], np.float32)
                M = cv2.getAffineTransform(src, box[:3].astype(np.float32))
                x_lo, y_lo = np.floor(box.min(0)).astype(int) - 1
                x_hi, y_hi = np.ceil(box.max(0)).astype(int) + 2
                x_lo, y_lo = max(x_lo, 0), max(y_lo, 0)
                x_hi, y_hi = min(x_hi, w), min(y_hi, h)
                if x_hi <= x_lo or y_hi <= y_lo:
                    continue
                M[:, 2] -= [x_lo, y_lo]
                warped = cv2.warpAffine(patch, M, (x_hi - x_lo, y_hi - y_lo), flags=cv2.INTER_LINEAR)
                ink = rng.uniform(0.05, 0.3) * 255
                a = warped.astype(np.float32) / 255.0
                roi = img[y_lo:y_hi, x_lo:x_hi]
                roi[:] = np.clip(roi * (1 - a) + ink * a, 0, 255).astype(np.uint8)
        elif kind in ("pen", "cable"):
            L = rng.uniform(5, 40) * u
            th = max(1, int(rng.uniform(0.3, 1.2) * u))
            val = int(rng.uniform(0.03, 0.9) * 255)
            if kind == "pen":
                d = L / 2 * np.array([np.cos(np.radians(ang)), np.sin(np.radians(ang))])
                pts = np.array([c - d, c + d])
            else:
                dirs = np.cumsum(rng.normal(0, 0.35, 20)) + np.radians(ang)
                pts = c + np.cumsum(np.stack([np.cos(dirs), np.sin(dirs)], 1) * L / 20, 0)
            cv2.polylines(img, [np.round(pts * 16).astype(np.int32)], False, val, th, cv2.LINE_AA, 4)
        else:                          # loose text
            fs = rng.uniform(0.4, 1.5) * u / 10
            s = "".join(rng.choice(letters, int(rng.integers(3, 15))))
            cv2.putText(img, s, (int(c[0]), int(c[1])), int(rng.choice(fonts)), fs,
                        int(rng.uniform(0.02, 0.95) * 255), max(1, int(round(fs * 2))), cv2.LINE_AA)
    return img.astype(np.float32) / 255.0


@dataclass(frozen=True, eq=False)
class Table:
    """A textured table top: the plane z = 0 of ``world_T_table``, texture centred on its origin.

    texture: (h, w) float32 albedo; texel_m: metres per texel; outside: albedo beyond the table (floor).
    """

    texture: np.ndarray
    texel_m: float
    world_T_table: np.ndarray
    outside: float = 0.2
    horizon: float = 0.35          # albedo of rays that never meet the table plane (walls)


def make_table(rng: np.random.Generator, size_m: float = 1.8, texel_m: float = 0.001) -> Table:
    """A random cluttered table of ``size_m`` x ``size_m`` in the world plane z = 0, random yaw."""
    n = int(round(size_m / texel_m))
    tex = clutter_texture((n, n), rng, px_per_cm=0.01 / texel_m)
    yaw = rng.uniform(-np.pi, np.pi)
    T = make_T(rodrigues(np.array([0.0, 0.0, yaw])), [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0])
    return Table(tex, float(texel_m), T, float(rng.uniform(0.12, 0.3)), float(rng.uniform(0.25, 0.5)))


# --------------------------------------------------------------------------- cameras
class _Cam:
    """Per-camera cache: the normalised ray of every pixel centre, a projection guard, the vignette shape."""

    def __init__(self, cam: CameraModel):
        self.cam = cam
        W, H = cam.width, cam.height
        self.W, self.H = W, H
        s, pad = RAY_GRID_PX, 2
        c0 = -1 - s * pad - 0.5 + s / 2           # coarse sample i sits at pixel s*i + c0 (cv2.resize alignment)
        nx = int(np.ceil((W + 2) / s)) + 2 * pad + 1
        ny = int(np.ceil((H + 2) / s)) + 2 * pad + 1
        U, V = np.meshgrid(s * np.arange(nx) + c0, s * np.arange(ny) + c0)
        xy = cam.normalize(np.stack([U.ravel(), V.ravel()], 1)).reshape(ny, nx, 2).astype(np.float32)
        big = cv2.resize(xy, (nx * s, ny * s), interpolation=cv2.INTER_LINEAR)
        # rays[j, i] is the ray of pixel (i - 1, j - 1): a 1-pixel ring around the image for crops
        self.rays = np.ascontiguousarray(big[s * pad:s * pad + H + 2, s * pad:s * pad + W + 2])
        self.r_lim = cam.ray_limit()
        # a coarse grid for smooth full-image fields (table coordinates, illumination): sample i sits at
        # pixel COARSE * (i - 1) + COARSE / 2 - 0.5, so cv2.resize by COARSE and a crop of COARSE
        # gives pixel centres
        c = COARSE_PX
        self.cw, self.ch = int(np.ceil(W / c)) + 2, int(np.ceil(H / c)) + 2
        cu = c * (np.arange(self.cw) - 1) + c / 2 - 0.5
        cv = c * (np.arange(self.ch) - 1) + c / 2 - 0.5
        CU, CV = np.meshgrid(cu, cv)
        self.coarse_rays = cam.normalize(np.stack([CU.ravel(), CV.ravel()], 1)).astype(np.float32).reshape(-1, 1, 2)
        r2 = ((CU - cam.K[0, 2]) ** 2 + (CV - cam.K[1, 2]) ** 2) / float((W / 2) ** 2 + (H / 2) ** 2)
        self.coarse_r2 = r2.astype(np.float32)

    def upsample(self, coarse: np.ndarray) -> np.ndarray:
        """A field on the coarse grid (ch, cw[, k]) -> (H, W[, k]) at pixel centres (bilinear)."""
        c = COARSE_PX
        big = cv2.resize(coarse, (self.cw * c, self.ch * c), interpolation=cv2.INTER_LINEAR)
        return big[c:c + self.H, c:c + self.W]

    def project(self, cam_p: np.ndarray):
        """Camera-frame points (n, 3) -> raw pixels (n, 2), ok (n,) (in front and inside the lens guard)."""
        cam_p = np.asarray(cam_p, float).reshape(-1, 3)
        z = cam_p[:, 2]
        ok = z > NEAR_M
        zs = np.where(ok, z, 1.0)
        xy = cam_p[:, :2] / zs[:, None]
        ok &= np.hypot(xy[:, 0], xy[:, 1]) <= self.r_lim
        uv = np.full((len(cam_p), 2), np.nan)
        if ok.any():
            uv[ok] = self.cam.project_normalized(xy[ok])
        return uv, ok


_CAM_CACHE: dict = {}


def _cam_ctx(cam: CameraModel) -> _Cam:
    key = (cam.name, cam.width, cam.height, cam.K.tobytes(), np.asarray(cam.dist, float).tobytes())
    ctx = _CAM_CACHE.get(key)
    if ctx is None:
        if len(_CAM_CACHE) >= 8:
            _CAM_CACHE.pop(next(iter(_CAM_CACHE)))
        ctx = _CAM_CACHE[key] = _Cam(cam)
    return ctx


def project_tag_corners(camera: CameraModel, cam_T_world: np.ndarray,
                        tags: list[tuple[int, float, np.ndarray]]) -> dict[int, np.ndarray]:
    """Raw-pixel corners (4, 2), contract order, of every tag whose printed face is towards the camera and whose
    4 corners are in front and inside the image (the tags the renderer draws; occlusion is not tested).

    Inside: 0 <= u <= width - 1 and 0 <= v <= height - 1.
    """
    ctx = _cam_ctx(camera)
    out = {}
    for tag_id, size, world_T_tag in tags:
        cam_T_tag = np.asarray(cam_T_world) @ np.asarray(world_T_tag)
        if float(cam_T_tag[:3, 2] @ (-cam_T_tag[:3, 3])) <= 1e-9:    # seen from behind: not drawn (_draw_layer)
            continue
        cp = transform_points(cam_T_tag, tag_corners_local(size))
        uv, ok = ctx.project(cp)
        if ok.all() and np.all(uv >= 0) and np.all(uv[:, 0] <= ctx.W - 1) and np.all(uv[:, 1] <= ctx.H - 1):
            out[int(tag_id)] = uv
    return out


# --------------------------------------------------------------------------- planar layers
@dataclass(frozen=True, eq=False)
class _Layer:
    """A textured rectangle in the plane z = 0 of ``world_T_plane``.

    tex: (h + 2, w + 2, 2) float32 (albedo * alpha, alpha) with a 1-texel transparent ring;
    texel (i, j) of the inner (h, w) covers x in x0 + [j, j + 1] * tx, y in y1 - [i + 1, i] * ty.
    """

    world_T_plane: np.ndarray
    tex: np.ndarray
    x0: float
    y1: float
    tx: float
    ty: float
    ss: int = TAG_SS                   # supersampling (plain sheets need none: their edges are not measured)

    @property
    def extent(self):
        h, w = self.tex.shape[0] - 2, self.tex.shape[1] - 2
        return self.x0, self.x0 + w * self.tx, self.y1 - h * self.ty, self.y1


def _with_ring(albedo: np.ndarray) -> np.ndarray:
    h, w = albedo.shape
    tex = np.zeros((h + 2, w + 2, 2), np.float32)
    tex[1:-1, 1:-1, 0] = albedo
    tex[1:-1, 1:-1, 1] = 1.0
    return tex


def _tag_layer(tag_id: int, size: float, world_T_tag: np.ndarray, family: str, margin_cells: float,
               white: float, black: float) -> _Layer:
    pat = tag_pattern(tag_id, family)
    n = pat.shape[0]
    k = TEXELS_PER_CELL
    m = int(round(margin_cells * k))
    cells = np.kron(pat, np.ones((k, k), np.uint8))
    if m > 0:
        cells = np.pad(cells, m, constant_values=1)
    albedo = np.where(cells > 0, white, black).astype(np.float32)
    texel = size / (n * k)
    half = size / 2 + m * texel
    return _Layer(np.asarray(world_T_tag, float), _with_ring(albedo), -half, half, texel, texel)


def _sheet_layer(world_T_sheet: np.ndarray, rect, white: float) -> _Layer:
    x_min, x_max, y_min, y_max = rect
    return _Layer(np.asarray(world_T_sheet, float), _with_ring(np.full((1, 1), white, np.float32)),
                  x_min, y_max, x_max - x_min, y_max - y_min, ss=1)


def _plane_homography(cam_T_plane: np.ndarray, layer_x0, layer_y1, tx, ty) -> np.ndarray:
    """3x3: normalised camera coords (x, y, 1) -> homogeneous texture sample coords of the ringed texture."""
    A = np.column_stack([cam_T_plane[:3, 0], cam_T_plane[:3, 1], cam_T_plane[:3, 3]])
    T = np.array([[1.0 / tx, 0.0, -layer_x0 / tx + 0.5],         # +1 ring texel, -0.5 pixel-centre sampling
                  [0.0, -1.0 / ty, layer_y1 / ty + 0.5],
                  [0.0, 0.0, 1.0]])
    return T @ np.linalg.inv(A)


def _projected_bbox(ctx: _Cam, cam_T_plane: np.ndarray, rect, n: int = 12):
    """Pixel bbox (u0, u1, v0, v1), clipped to the image, of a plane rectangle, or None if it misses the image.

    The boundary is sampled (n per edge); if part of it leaves the lens guard (where OpenCV's distortion
    is not invertible) a dense grid of the rectangle is sampled instead and the bbox of its guarded
    samples is grown by their spacing.
    """
    x0, x1, y0, y1 = rect
    t = np.linspace(0.0, 1.0, n + 1)[:-1, None]
    c4 = np.array([[x0, y1], [x1, y1], [x1, y0], [x0, y0]])
    ring = np.concatenate([c4[i] + t * (c4[(i + 1) % 4] - c4[i]) for i in range(4)])
    uv, ok = ctx.project(transform_points(cam_T_plane, np.column_stack([ring, np.zeros(len(ring))])))
    grow = 2.0
    if not ok.all():
        m = 48
        gx, gy = np.meshgrid(np.linspace(x0, x1, m), np.linspace(y0, y1, m))
        grid = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(m * m)])
        uv, ok = ctx.project(transform_points(cam_T_plane, grid))
        if not ok.any():
            return None
        g = uv.reshape(m, m, 2)
        step = np.nanmax(np.concatenate([np.linalg.norm(np.diff(g, axis=0), axis=2).ravel(),
                                         np.linalg.norm(np.diff(g, axis=1), axis=2).ravel()]))
        grow = 2.0 + (float(step) if np.isfinite(step) else 0.0)
        uv = uv[ok]
    u0 = max(int(np.floor(uv[:, 0].min() - grow)), 0)
    u1 = min(int(np.ceil(uv[:, 0].max() + grow)), ctx.W - 1)
    v0 = max(int(np.floor(uv[:, 1].min() - grow)), 0)
    v1 = min(int(np.ceil(uv[:, 1].max() + grow)), ctx.H - 1)
    if u1 < u0 or v1 < v0:
        return None
    return u0, u1, v0, v1


def _draw_layer(canvas: np.ndarray, ctx: _Cam, cam_T_world: np.ndarray, layer: _Layer):
    """Composite one textured rectangle over ``canvas`` (inverse mapping, ss x ss box-filtered point samples)."""
    ss = layer.ss
    cam_T_plane = cam_T_world @ layer.world_T_plane
    n, p0 = cam_T_plane[:3, 2], cam_T_plane[:3, 3]
    if float(n @ (-p0)) <= 1e-9:            # camera behind the printed face (or in its plane)
        return
    x0, x1, y0, y1 = layer.extent
    c4 = np.array([[x0, y1, 0.0], [x1, y1, 0.0], [x1, y0, 0.0], [x0, y0, 0.0]])
    if np.any(transform_points(cam_T_plane, c4)[:, 2] <= NEAR_M):   # a corner (nearly) behind the camera
        return
    box = _projected_bbox(ctx, cam_T_plane, (x0, x1, y0, y1))
    if box is None:
        return
    u0, u1, v0, v1 = box
    if u1 < u0 or v1 < v0:
        return
    w, h = u1 - u0 + 1, v1 - v0 + 1
    crop = ctx.rays[v0:v1 + 3, u0:u1 + 3]    # pixels v0-1 .. v1+1
    rs = cv2.resize(crop, ((w + 2) * ss, (h + 2) * ss), interpolation=cv2.INTER_LINEAR)[ss:-ss, ss:-ss]
    Hm = _plane_homography(cam_T_plane, layer.x0, layer.y1, layer.tx, layer.ty)
    tc = cv2.perspectiveTransform(np.ascontiguousarray(rs).reshape(-1, 1, 2), Hm).reshape(h * ss, w * ss, 2)
    samp = cv2.remap(layer.tex, tc, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=(0.0, 0.0, 0.0, 0.0))
    down = cv2.resize(samp, (w, h), interpolation=cv2.INTER_AREA) if ss > 1 else samp
    roi = canvas[v0:v1 + 1, u0:u1 + 1]
    roi *= 1.0 - down[..., 1]
    roi += down[..., 0]


def _draw_table(ctx: _Cam, cam_T_world: np.ndarray, table: Table) -> np.ndarray:
    """(H, W) float32 albedo of the table plane (and the floor / walls beyond) seen by the camera.

    Texture coordinates are computed on the coarse grid and interpolated (the background needs no
    sub-pixel geometry); rays that meet the plane behind the camera see the walls.
    """
    cam_T_plane = cam_T_world @ table.world_T_table
    if float(cam_T_plane[:3, 2] @ (-cam_T_plane[:3, 3])) <= 0:        # camera under the table
        return np.full((ctx.H, ctx.W), table.horizon, np.float32)
    n_tex = table.texture.shape
    tx = table.texel_m
    x0, y1 = -n_tex[1] * tx / 2, n_tex[0] * tx / 2
    A = np.column_stack([cam_T_plane[:3, 0], cam_T_plane[:3, 1], cam_T_plane[:3, 3]])
    T = np.array([[1.0 / tx, 0.0, -x0 / tx - 0.5], [0.0, -1.0 / tx, y1 / tx - 0.5], [0.0, 0.0, 1.0]])
    Hm = T @ np.linalg.inv(A)
    r = ctx.coarse_rays.reshape(-1, 2)
    w = r @ Hm[2, :2].astype(np.float32) + np.float32(Hm[2, 2])
    tc = cv2.perspectiveTransform(ctx.coarse_rays, Hm).reshape(ctx.ch, ctx.cw, 2)
    behind = (w <= 0).reshape(ctx.ch, ctx.cw)
    far = np.float32(-4.0 * max(n_tex))
    if behind.any():
        tc[behind] = far
    tc = np.clip(tc, far, -far)
    img = cv2.remap(table.texture, ctx.upsample(tc), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=float(table.outside))
    if behind.any():
        wall = ctx.upsample(behind.astype(np.float32))
        img += (np.float32(table.horizon) - img) * wall
    return img


# --------------------------------------------------------------------------- meshes
def _convex_polygons(V: np.ndarray, F: np.ndarray, facets) -> tuple[list[np.ndarray], np.ndarray]:
    """Faces merged into convex planar polygons (vertex index arrays, in order) and their unit normals."""
    tri_n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    area2 = np.linalg.norm(tri_n, axis=1)
    used = np.zeros(len(F), bool)
    polys, normals = [], []
    for fac in facets:
        fac = np.asarray(fac, np.int64)
        if len(fac) < 2 or area2[fac].sum() <= 0:
            continue
        n = tri_n[fac].sum(0)
        n /= np.linalg.norm(n)
        idx = np.unique(F[fac])
        e1 = V[idx[1]] - V[idx[0]] if len(idx) > 1 else np.array([1.0, 0.0, 0.0])
        e1 = e1 - n * (e1 @ n)
        if np.linalg.norm(e1) < 1e-12:
            continue
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        q = np.column_stack([(V[idx] - V[idx[0]]) @ e1, (V[idx] - V[idx[0]]) @ e2])
        hull = cv2.convexHull(q.astype(np.float32), returnPoints=False).ravel()
        if abs(cv2.contourArea(q[hull].astype(np.float32))) > 1.02 * 0.5 * area2[fac].sum() + 1e-12:
            continue                           # not convex: keep its triangles
        ring = idx[hull]
        # counter-clockwise about n, like the mesh's winding
        if np.cross(V[ring[1]] - V[ring[0]], V[ring[2]] - V[ring[0]]) @ n < 0:
            ring = ring[::-1]
        polys.append(ring)
        normals.append(n)
        used[fac] = True
    for f in np.flatnonzero(~used & (area2 > 0)):
        polys.append(F[f])
        normals.append(tri_n[f] / area2[f])
    return polys, np.array(normals).reshape(-1, 3)


def _mesh_arrays(meshes) -> list[tuple[np.ndarray, list, np.ndarray, float]]:
    """Normalise the ``meshes`` argument to [(world vertices (n, 3), convex polygons, normals (k, 3), albedo)]."""
    out = []
    for i, item in enumerate(meshes or []):
        if isinstance(item, _MeshData):
            out.append(item)
            continue
        albedo = None
        if isinstance(item, tuple):
            mesh, T = item[0], item[1]
            if len(item) > 2:
                albedo = float(item[2])
        else:
            mesh, T = item, None
        if hasattr(mesh, "vertices"):
            V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
            facets = list(mesh.facets)
        else:
            V, F = np.asarray(mesh[0], float), np.asarray(mesh[1], np.int64)
            facets = []
        if T is not None:
            V = transform_points(np.asarray(T, float), V)
        polys, normals = _convex_polygons(V, F, facets)
        out.append(_MeshData(V, polys, normals, 0.2 + 0.5 * ((i * 0.618034) % 1.0) if albedo is None else albedo))
    return out


@dataclass(frozen=True, eq=False)
class _MeshData:
    """A mesh ready to draw: world vertices (n, 3), convex polygons (index arrays), world normals (k, 3)."""

    V: np.ndarray
    polys: list
    normals: np.ndarray
    albedo: float


def _draw_meshes(canvas: np.ndarray, ctx: _Cam, cam_T_world: np.ndarray, meshes: list[_MeshData],
                 light_world: np.ndarray, ss: int = MESH_SS):
    """Painter's algorithm over convex polygons, back faces culled, flat Lambert shading, ss x ss anti-aliasing."""
    l_cam = cam_T_world[:3, :3] @ light_world
    items = []                                     # (depth, uv polygon, shade)
    for m in meshes:
        Vc = transform_points(cam_T_world, m.V)
        uv, ok = ctx.project(Vc)
        nc = m.normals @ cam_T_world[:3, :3].T
        lam = np.clip(nc @ l_cam, 0.0, None)
        for k, poly in enumerate(m.polys):
            if not ok[poly].all() or float(nc[k] @ Vc[poly[0]]) >= 0:
                continue
            c = Vc[poly[0]] + Vc[poly[len(poly) // 2]]
            items.append((float(c @ c), uv[poly], m.albedo * (0.35 + 0.75 * lam[k])))
    if not items:
        return
    allpts = np.concatenate([it[1] for it in items])
    u0 = max(int(np.floor(allpts[:, 0].min())) - 1, 0)
    u1 = min(int(np.ceil(allpts[:, 0].max())) + 1, ctx.W - 1)
    v0 = max(int(np.floor(allpts[:, 1].min())) - 1, 0)
    v1 = min(int(np.ceil(allpts[:, 1].max())) + 1, ctx.H - 1)
    if u1 < u0 or v1 < v0:
        return
    w, h = u1 - u0 + 1, v1 - v0 + 1
    buf = np.zeros((h * ss, w * ss), np.uint8)         # shade in 1..255 (0 = no mesh)
    off = np.array([u0, v0], float)
    items.sort(key=lambda it: -it[0])
    for _, puv, shade in items:
        sub = np.clip(np.round(((puv - off) * ss + (ss - 1) / 2) * 16), -(1 << 20), 1 << 20).astype(np.int32)
        cv2.fillConvexPoly(buf, sub, int(np.clip(round(shade * 255), 1, 255)), cv2.LINE_8, 4)
    cover = (buf > 0).astype(np.float32)
    img = buf.astype(np.float32) * np.float32(1.0 / 255.0)
    if ss > 1:
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        cover = cv2.resize(cover, (w, h), interpolation=cv2.INTER_AREA)
    roi = canvas[v0:v1 + 1, u0:u1 + 1]
    roi *= 1.0 - cover
    roi += img


def _shadow_factor(ctx: _Cam, cam_T_world: np.ndarray, meshes, light_world: np.ndarray, strength: float):
    """(H, W) float32 multiplier < 1 in the soft shadows the meshes cast on the table plane z = 0 (or None)."""
    if not meshes or strength <= 0 or light_world[2] <= 0.05:
        return None
    f = 4
    hs, ws = (ctx.H + f - 1) // f, (ctx.W + f - 1) // f
    mask = np.zeros((hs, ws), np.uint8)
    drawn = False
    for m in meshes:
        V = m.V
        S = V - (V[:, 2:3] / light_world[2]) * light_world[None]
        hull = cv2.convexHull(S[:, :2].astype(np.float32)).reshape(-1, 2).astype(float)
        t = np.linspace(0, 1, 9)[:-1, None]
        poly = np.concatenate([hull[i] + t * (hull[(i + 1) % len(hull)] - hull[i]) for i in range(len(hull))])
        uv, ok = ctx.project(transform_points(cam_T_world, np.column_stack([poly, np.zeros(len(poly))])))
        if not ok.all():
            continue
        cv2.fillPoly(mask, [np.round(((uv + 0.5) / f - 0.5) * 16).astype(np.int32)], 255, cv2.LINE_AA, 4)
        drawn = True
    if not drawn:
        return None
    m = cv2.GaussianBlur(mask.astype(np.float32) / 255.0, (0, 0), 2.5)
    m = cv2.resize(m, (ctx.W, ctx.H), interpolation=cv2.INTER_LINEAR)
    return 1.0 - strength * m


# --------------------------------------------------------------------------- photometry
@dataclass(frozen=True)
class _Look:
    blur_px: float
    motion_px: float
    motion_angle: float
    read_sigma: float
    shot_k: float
    exposure: float
    gamma: float
    gain_lo: float
    gain_hi: float
    vignette: float


def _draw_look(rng: np.random.Generator, blur_px=None, motion_blur_px=None, noise_sigma=None, gamma=None,
               gain_range=(0.6, 1.2)) -> _Look:
    lo, hi = gain_range
    g_lo = rng.uniform(lo, lo + 0.5 * (1.0 - lo)) if lo < 1 else lo
    g_hi = rng.uniform(1.0 + 0.3 * (hi - 1.0), hi) if hi > 1 else hi
    return _Look(
        blur_px=float(rng.uniform(0.5, 1.2) if blur_px is None else blur_px),
        motion_px=float(0.0 if motion_blur_px is None else motion_blur_px),
        motion_angle=float(rng.uniform(0, np.pi)),
        read_sigma=float(rng.uniform(2.0, 4.0) if noise_sigma is None else noise_sigma),
        shot_k=float(rng.uniform(0.01, 0.04)),
        exposure=float(rng.uniform(0.78, 0.95)),
        gamma=float(rng.uniform(2.0, 2.4) if gamma is None else gamma),
        gain_lo=float(g_lo), gain_hi=float(g_hi),
        vignette=float(rng.uniform(0.1, 0.3)),
    )


def _gain_field(ctx: _Cam, rng: np.random.Generator, look: _Look) -> np.ndarray:
    """(H, W) float32 illumination: a smooth random field in [gain_lo, gain_hi], a vignette, the exposure."""
    gh, gw = int(rng.integers(2, 5)), int(rng.integers(3, 6))
    g = rng.uniform(size=(gh, gw)).astype(np.float32)
    field = cv2.resize(g, (ctx.cw, ctx.ch), interpolation=cv2.INTER_CUBIC)
    lo, hi = float(field.min()), float(field.max())
    field = (field - lo) * ((look.gain_hi - look.gain_lo) / max(hi - lo, 1e-6)) + look.gain_lo
    field *= (1.0 - look.vignette * ctx.coarse_r2) * look.exposure
    return ctx.upsample(field.astype(np.float32))


def _motion_kernel(length: float, angle: float) -> np.ndarray:
    """A centred, anti-aliased line kernel of ``length`` px along ``angle``."""
    r = int(np.ceil(length / 2)) + 1
    n = 2 * r + 1
    s = 8
    k = np.zeros((n * s, n * s), np.uint8)
    d = np.array([np.cos(angle), np.sin(angle)]) * length / 2
    c = np.array([n * s / 2 - 0.5] * 2)
    p0, p1 = (c - d * s) * 16, (c + d * s) * 16
    cv2.line(k, tuple(int(x) for x in np.round(p0)), tuple(int(x) for x in np.round(p1)), 255, s, cv2.LINE_AA, 4)
    k = cv2.resize(k.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)
    return k / k.sum()


def _optics(lin: np.ndarray, look: _Look) -> np.ndarray:
    if look.motion_px > 0.5:
        lin = cv2.filter2D(lin, -1, _motion_kernel(look.motion_px, look.motion_angle), borderType=cv2.BORDER_REFLECT)
    if look.blur_px > 0:
        lin = cv2.GaussianBlur(lin, (0, 0), look.blur_px, borderType=cv2.BORDER_REFLECT)
    return lin


def _to_display(lin: np.ndarray, look: _Look) -> np.ndarray:
    """Linear radiance -> grey levels 0..255 (float32), through the camera's gamma."""
    np.clip(lin, 0.0, 1.0, out=lin)
    return cv2.pow(lin, 1.0 / look.gamma) * np.float32(255.0)


def _sensor(display: np.ndarray, look: _Look, rng: np.random.Generator, jpeg_quality: int | None = None):
    """Add signal-dependent noise (read sigma^2 + shot_k * level), quantise to uint8, optional JPEG round trip."""
    noise = np.empty(display.shape, np.float32)
    cv2.setRNGSeed(int(rng.integers(1, 2**31 - 1)))
    cv2.randn(noise, 0.0, 1.0)
    sd = cv2.sqrt(display * np.float32(look.shot_k) + np.float32(look.read_sigma ** 2))
    out = display + noise * sd
    np.clip(out, 0.0, 255.0, out=out)
    img = np.rint(out).astype(np.uint8)
    if jpeg_quality:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if ok:
            img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return img


def _random_light(rng: np.random.Generator) -> np.ndarray:
    el, az = np.radians(rng.uniform(50, 78)), rng.uniform(-np.pi, np.pi)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


# --------------------------------------------------------------------------- one image
def _albedo_image(ctx: _Cam, cam_T_world: np.ndarray, layers: list[_Layer], meshes, light_world: np.ndarray,
                  background, rng: np.random.Generator, shadow_strength: float) -> np.ndarray:
    """(H, W) float32 albedo * local shading: table, layers, shadows, meshes."""
    if isinstance(background, Table):
        canvas = _draw_table(ctx, cam_T_world, background)
    elif background is None:
        canvas = clutter_texture((ctx.H, ctx.W), rng, px_per_cm=8.0)
    else:
        bg = np.asarray(background)
        if bg.shape != (ctx.H, ctx.W):
            raise ValueError(f"background must be ({ctx.H}, {ctx.W}), got {bg.shape}")
        canvas = (bg.astype(np.float32) / 255.0) if bg.dtype == np.uint8 else bg.astype(np.float32, copy=True)
    for layer in layers:
        _draw_layer(canvas, ctx, cam_T_world, layer)
    sh = _shadow_factor(ctx, cam_T_world, meshes, light_world, shadow_strength)
    if sh is not None:
        canvas *= sh
    if meshes:
        _draw_meshes(canvas, ctx, cam_T_world, meshes, light_world)
    return canvas


def render_tag_image(camera: CameraModel, cam_T_world: np.ndarray, tags: list[tuple[int, float, np.ndarray]],
                     rng: np.random.Generator, *, family: str = "tag36h11", meshes=None, background=None,
                     sheets=None, margin_cells: float = 1.5, blur_px: float | None = None,
                     motion_blur_px: float | None = None, noise_sigma: float | None = None,
                     gamma: float | None = None, gain_range: tuple[float, float] = (0.6, 1.2),
                     light_dir: np.ndarray | None = None, shadow_strength: float | None = None,
                     paper_white: float | None = None, ink_black: float | None = None,
                     jpeg_quality: int | None = None) -> np.ndarray:
    """Render one grey photo (H, W) uint8 of printed tags seen by ``camera``.

    Args:
        camera: intrinsics; the image is ``camera.height`` x ``camera.width``, raw (distorted) pixels.
        cam_T_world: (4, 4) maps world points into the camera frame (OpenCV axes).
        tags: [(tag id, side s (m, outer edge of the black border), world_T_tag (4, 4))]; the tag frame
            is the contract's (centre, x right, y up, z out of the printed face). Drawn in list order.
        rng: the only source of randomness (look parameters left as None, clutter).
        family: "tag36h11" (default), "tag36h10", "tag25h9" or "tag16h5" (OpenCV dictionaries).
        meshes: occluders drawn over the tags: trimesh meshes in world coordinates, or
            (mesh, world_T_object) or (mesh, world_T_object, albedo) tuples; a mesh may be a
            (vertices, faces) pair.
        background: None (an image-space cluttered table made from ``rng``), a :class:`Table`
            (a world plane seen in perspective, see :func:`make_table`), or an (H, W) image
            (uint8 grey levels or float albedo 0..1).
        sheets: [(world_T_sheet, (x_min, x_max, y_min, y_max))]: white paper rectangles in the
            z = 0 plane of world_T_sheet, drawn before the tags (e.g. an AprilTag board).
        margin_cells: white quiet zone printed around each tag, in cells.
        blur_px: Gaussian optical blur sigma (px); None draws U(0.5, 1.2).
        motion_blur_px: length of a centred line blur (px, random direction); None = none.
        noise_sigma: read noise (grey levels); None draws U(2, 4). Shot noise (variance
            proportional to the level, 0.01-0.04 per grey level) is always added.
        gamma: display gamma; None draws U(2.0, 2.4).
        gain_range: the smooth illumination gain field spans within this range (a vignette on top).
        light_dir: world direction towards the light (3,), for mesh shading and shadows; None: random.
        shadow_strength: darkening in the meshes' soft shadows (0 = none); None draws U(0.25, 0.5).
        paper_white, ink_black: albedos of the paper and the ink; None draws them.
        jpeg_quality: if set, a JPEG encode/decode round trip at this quality.
    """
    ctx = _cam_ctx(camera)
    cam_T_world = np.asarray(cam_T_world, float)
    white = float(rng.uniform(*PAPER_WHITE) if paper_white is None else paper_white)
    black = float(rng.uniform(*INK_BLACK) if ink_black is None else ink_black)
    light = _random_light(rng) if light_dir is None else np.asarray(light_dir, float) / np.linalg.norm(light_dir)
    shadow = float(rng.uniform(0.25, 0.5) if shadow_strength is None else shadow_strength)
    layers = [_sheet_layer(T, rect, white) for T, rect in (sheets or [])]
    layers += [_tag_layer(i, s, T, family, margin_cells, white, black) for i, s, T in tags]
    look = _draw_look(rng, blur_px, motion_blur_px, noise_sigma, gamma, gain_range)
    alb = _albedo_image(ctx, cam_T_world, layers, _mesh_arrays(meshes), light, background, rng, shadow)
    lin = alb * _gain_field(ctx, rng, look)
    return _sensor(_to_display(_optics(lin, look), look), look, rng, jpeg_quality)


# --------------------------------------------------------------------------- a whole scene
def image_relpath(camera: str, frame: int, rig_view: str | None = None, ext: str = "png") -> str:
    """Path under images/: ``<camera>/<frame:06d>.<ext>`` or ``rig/<left|right>/<frame:06d>.<ext>``."""
    if rig_view is not None:
        return f"rig/{rig_view}/{int(frame):06d}.{ext}"
    return f"{camera}/{int(frame):06d}.{ext}"


@dataclass(frozen=True, eq=False)
class _Job:
    """Everything a worker needs to render any image of one scene (picklable, no trimesh)."""

    out: str
    seed: int
    ext: str
    png_compression: int
    jpeg_quality: int | None
    family: str
    cameras: dict                      # name -> CameraModel
    static_T: dict                     # static camera -> cam_T_world
    static_index: dict                 # static camera -> stream number
    static_targets: dict               # static camera -> {frame: 0 board / 1 markers}
    rig_names: dict                    # "left"/"right" -> camera name
    rig_T: dict                        # "left"/"right" -> {frame: cam_T_world}
    board: list                        # [(id, size, world_T_tag)]
    board_sheets: list                 # [(world_T_sheet, rect)]
    markers: list                      # [(id, size, world_T_marker, margin_cells)]
    meshes: list                       # [_MeshData]
    light: np.ndarray
    white: float
    black: float
    shadow: float
    look: dict                         # overrides of the drawn look: gamma, blur_px, noise_sigma, motion_blur


_JOB: _Job | None = None
_TABLE: Table | None = None
_STATIC_CACHE: dict = {}


def _rng(job: _Job, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(job.seed) & 0xFFFFFFFF, *[int(k) for k in key]]))


def _table(job: _Job) -> Table:
    global _TABLE
    if _TABLE is None:
        _TABLE = make_table(_rng(job, 7, 7))
    return _TABLE


def _init_worker(job: _Job, threads: int = 1):
    global _JOB, _TABLE, _STATIC_CACHE
    _JOB, _TABLE, _STATIC_CACHE = job, None, {}
    cv2.setNumThreads(threads)


def _layers_for(job: _Job, target: int) -> list[_Layer]:
    if target == 0:
        return ([_sheet_layer(T, rect, job.white) for T, rect in job.board_sheets]
                + [_tag_layer(i, s, T, job.family, 0.0 if job.board_sheets else 1.5, job.white, job.black)
                   for i, s, T in job.board])
    return [_tag_layer(i, s, T, job.family, m, job.white, job.black) for i, s, T, m in job.markers]


def _encode(job: _Job, img: np.ndarray) -> bytes:
    if job.ext == "png":
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, job.png_compression])
    else:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, job.jpeg_quality or 95])
    if not ok:
        raise RuntimeError("image encoding failed")
    return buf.tobytes()


def _render_static(job: _Job, cam: str, frame: int) -> np.ndarray:
    """A tripod camera: the clean image of each target is made once; each frame adds flicker and noise."""
    target = job.static_targets[cam][frame]
    key = (cam, target)
    if key not in _STATIC_CACHE:
        ctx = _cam_ctx(job.cameras[cam])
        g = _rng(job, job.static_index[cam], 1_000_000 + target)
        look = _draw_look(_rng(job, job.static_index[cam], 2_000_000), gamma=job.look.get("gamma"),
                          noise_sigma=job.look.get("noise_sigma"))
        blur = job.look.get("blur_px")
        look = replace(look, blur_px=min(look.blur_px, 1.0) if blur is None else float(blur))
        meshes = job.meshes if target == 1 else []
        alb = _albedo_image(ctx, job.static_T[cam], _layers_for(job, target), meshes, job.light, _table(job), g,
                            job.shadow)
        lin = alb * _gain_field(ctx, _rng(job, job.static_index[cam], 3_000_000), look)
        _STATIC_CACHE[key] = (_to_display(_optics(lin, look), look), look)
    disp, look = _STATIC_CACHE[key]
    g = _rng(job, job.static_index[cam], frame)
    flicker = np.float32(1.0 + g.uniform(-0.01, 0.01))        # mains / exposure flicker
    return _sensor(disp * flicker, look, g, job.jpeg_quality)


def _render_rig(job: _Job, view: str, frame: int) -> np.ndarray:
    shared = _rng(job, 100, 10_000_000 + frame)            # the two views share exposure time and motion
    moving = shared.uniform() < 0.3
    motion = float(shared.uniform(1.5, 5.0)) if moving and job.look.get("motion_blur", True) else 0.0
    angle = float(shared.uniform(0, np.pi))
    g = _rng(job, RIG_STREAMS[view], frame)
    look = _draw_look(g, blur_px=job.look.get("blur_px"), motion_blur_px=motion,
                      noise_sigma=job.look.get("noise_sigma"), gamma=job.look.get("gamma"))
    look = replace(look, motion_angle=angle)
    ctx = _cam_ctx(job.cameras[job.rig_names[view]])
    T = job.rig_T[view][frame]
    alb = _albedo_image(ctx, T, _layers_for(job, 1), job.meshes, job.light, _table(job), g, job.shadow)
    lin = alb * _gain_field(ctx, g, look)
    return _sensor(_to_display(_optics(lin, look), look), look, g, job.jpeg_quality)


def _render_task(task) -> int:
    stream, frames = task
    job = _JOB
    root = Path(job.out) / "images"
    for f in frames:
        if stream in ("rig/left", "rig/right"):
            view = stream.split("/")[1]
            img = _render_rig(job, view, f)
            rel = image_relpath("rig", f, view, job.ext)
        else:
            img = _render_static(job, stream, f)
            rel = image_relpath(stream, f, None, job.ext)
        write_bytes_atomic(root / rel, _encode(job, img))
    return len(frames)


def _run_workers(job: _Job, tasks: list, workers: int) -> int:
    """Render ``tasks`` in ``workers`` fresh interpreters (``python -m stereobj_ba.render``), round robin.

    Subprocesses rather than multiprocessing: forking a process whose OpenCV thread pool is alive can
    deadlock the children, and "spawn" re-runs the caller's unguarded script in every child.
    """
    workers = max(1, min(workers, len(tasks)))
    from .io.atomic import sweep_stale, temp_prefix
    sweep_stale(tempfile.gettempdir(), "stereobj-render")        # a job file a killed run left
    with tempfile.TemporaryDirectory(prefix=temp_prefix("stereobj-render"), suffix=".tmp") as tmp:
        jobfile = Path(tmp) / "job.pkl"
        with open(jobfile, "wb") as f:
            pickle.dump((job, tasks), f, protocol=pickle.HIGHEST_PROTOCOL)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        env["STEREOBJ_BA_PARENT"] = str(os.getpid())
        procs = [subprocess.Popen([sys.executable, "-m", "stereobj_ba.render", "--worker", str(jobfile), str(k),
                                   str(workers)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
                 for k in range(workers)]
        total, errors = 0, []
        try:
            for k, p in enumerate(procs):
                out, err = p.communicate()
                if p.returncode != 0:
                    errors.append(f"worker {k} (exit {p.returncode}): {err.decode(errors='replace')[-3000:]}")
                    continue
                total += int(out.decode().strip().splitlines()[-1])
        except BaseException:              # Ctrl-C, SIGTERM: the workers stop with this process
            for p in procs:
                p.kill()
            for p in procs:
                p.wait()
            raise
        if errors:       # one line: the first worker's last message, with the staging paths as the user knows them
            raise StereoObjBAError("rendering failed: " + _worker_error(errors[0]))
    return total


def _worker_error(entry: str) -> str:
    """'worker K (exit N): <stderr>' -> its last line (the exception), staging directories taken out of paths,
    an OSError as 'path: reason'."""
    head, _, err = entry.partition(": ")
    lines = [x.strip() for x in err.splitlines() if x.strip()]
    line = re.sub(r"/\.[^/\s]*\.tmp(?=/)", "", lines[-1] if lines else "no message")   # OUT/.stage.*.tmp/x -> OUT/x
    m = re.match(r"^\w*Error: \[Errno \d+\] (.*?): '(.*)'$", line)
    return f"{m.group(2)}: {m.group(1)} ({head})" if m else f"{line} ({head})"


def _worker_main(argv: list[str]) -> int:
    """Entry of one worker process: ``--worker JOBFILE K N`` renders tasks K, K+N, K+2N, ... and prints the count."""
    if len(argv) != 4 or argv[0] != "--worker":
        print("usage: python -m stereobj_ba.render --worker JOBFILE K N", file=sys.stderr)
        return 2
    from .procs import die_with_parent
    parent = os.environ.get("STEREOBJ_BA_PARENT", "")
    die_with_parent(int(parent) if parent.isdigit() else None)      # it dies with the command
    with open(argv[1], "rb") as f:
        job, tasks = pickle.load(f)
    k, n = int(argv[2]), int(argv[3])
    _init_worker(job, 1)
    count = sum(_render_task(t) for t in tasks[k::n])
    print(count, flush=True)
    return 0


def _marker_poses(sim) -> list[tuple[int, float, np.ndarray]]:
    out = []
    for tag, size in sorted(sim.scene.spec.markers.items()):
        corners = sim.truth.marker_corners_world.get(tag)
        if corners is None:
            continue
        out.append((int(tag), float(size), kabsch(tag_corners_local(size), np.asarray(corners, float))))
    return out


def _board_sheets(board: list[tuple[int, float, np.ndarray]]):
    """One white sheet under the board if every board tag lies face up in the world plane z = 0, else none."""
    if not board:
        return []
    for _, _, T in board:
        if abs(T[2, 3]) > 1e-6 or not np.allclose(T[:3, 2], [0, 0, 1], atol=1e-6):
            return []
    pts = np.concatenate([transform_points(T, tag_corners_local(s))[:, :2] for _, s, T in board])
    sizes = [s for _, s, _ in board]
    m = 0.5 * max(sizes) + 0.01
    return [(np.eye(4), (pts[:, 0].min() - m, pts[:, 0].max() + m, pts[:, 1].min() - m, pts[:, 1].max() + m))]


def _contiguous_range(frames: np.ndarray, what: str) -> list[int]:
    frames = np.sort(np.asarray(frames, np.int64))
    if len(frames) and frames[-1] - frames[0] + 1 != len(frames):
        raise ValueError(f"{what} frames are not one contiguous range; targets.json cannot describe them")
    return [int(frames[0]), int(frames[-1])] if len(frames) else []


def render_scene_images(sim, out_dir, *, frames: dict | None = None, seed: int = 0, workers: int = 2,
                        ext: str = "png", png_compression: int = 1, jpeg_quality: int | None = None,
                        gamma: float | None = None, blur_px: float | None = None,
                        noise_sigma: float | None = None, motion_blur: bool = True, chunk: int = 24) -> dict:
    """Render the images/ directory of a simulated scene (the contract's ``images/`` section).

    Writes, under ``out_dir/images/``: ``<static camera>/<frame:06d>.png`` for every static frame
    (board frames: the board on the bare table; marker frames: the markers and the objects),
    ``rig/left/<frame:06d>.png`` and ``rig/right/<frame:06d>.png`` for every rig frame (markers and
    objects), ``<static camera>/targets.json`` = ``{"board": [first, last], "markers": [first, last]}``
    (inclusive, from the scene, whatever subset is rendered) and ``truth_corners.json``:
    ``{"<camera>/<frame:06d>": {"<tag id>": [[u, v] x 4]}}`` keyed by the image's path under
    images/ without extension (``static_1/000012``, ``rig/left/000120``), listing every drawn tag
    (static: board tags in board frames, markers in marker frames; rig: markers) whose 4 corners are
    in front of the camera and inside the image (0..W-1, 0..H-1), raw pixels, contract corner order,
    occluded or not. ``truth_corners.json`` holds the images of this call only.

    Args:
        sim: a :class:`~stereobj_ba.simulate.SimulatedScene` (its scene, truth and meshes).
        out_dir: the scene directory (images/ is created inside).
        frames: None for every frame, or a subset ``{"rig": [..], "static_1": [..]}``; streams not
            named are not rendered.
        seed: rendering seed (independent of the simulation's seed).
        workers: processes; <= 1 renders in this process.
        ext: "png" (the contract) or "jpg".
        png_compression: zlib level of the PNGs (1: fast; the noisy images barely compress more).
        jpeg_quality: JPEG round trip inside every image (lossy-camera look), or None.
        gamma, blur_px, noise_sigma: fix these look parameters for every image (None: drawn per
            camera / frame: gamma U(2.0, 2.4), blur sigma U(0.5, 1.2) px (static <= 1.0), read
            noise U(2, 4) grey levels). Note: blur then gamma (as in a real camera) moves every
            detector's corners inward, see the module docstring.
        motion_blur: False: no motion blur in rig frames (else 30% of frames, 1.5-5 px).
        chunk: frames per task handed to a worker.

    Returns:
        {"images": number of files written, "truth_corners": the dict written to truth_corners.json}.
    """
    if ext not in ("png", "jpg"):
        raise ValueError(f"ext must be 'png' or 'jpg', got {ext!r}")
    scene, truth = sim.scene, sim.truth
    spec = scene.spec
    out = Path(out_dir)
    statics = list(spec.static_cameras)
    requested = {"rig": None, **{c: None for c in statics}} if frames is None else dict(frames)
    unknown = set(requested) - {"rig", *statics}
    if unknown:
        raise ValueError(f"unknown streams in frames: {sorted(unknown)} (known: rig, {', '.join(statics)})")

    # ---- geometry of the job
    board = [(int(i), float(t.size), np.asarray(t.world_T_tag, float)) for i, t in sorted(spec.board.items())]
    sheets = _board_sheets(board)
    look_rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 5, 5]))
    markers = [(i, s, T, float(look_rng.uniform(1.0, 2.0))) for i, s, T in _marker_poses(sim)]
    meshes = []
    for k, name in enumerate(spec.objects):
        if name in sim.meshes and name in truth.world_T_object:
            m = sim.meshes[name]
            meshes += _mesh_arrays([(m, truth.world_T_object[name], float(look_rng.uniform(0.15, 0.75)))])
    static_T = {c: inv_T(np.asarray(truth.world_T_static[c], float)) for c in statics if c in truth.world_T_static}
    static_targets = {}
    for c in statics:
        det = scene.static.get(c)
        if det is None:
            static_targets[c] = {}
            continue
        static_targets[c] = {int(f): int(t) for f, t in zip(det.frame_numbers, det.frame_targets)}
    rig_frames = np.asarray(truth.rig_frames, np.int64)
    left_T_right = np.asarray(spec.rig.left_T_right, float)
    left_T_world = inv_T(np.asarray(truth.world_T_left, float))
    rig_T = {"left": {int(f): left_T_world[i] for i, f in enumerate(rig_frames)},
             "right": {int(f): inv_T(left_T_right) @ left_T_world[i] for i, f in enumerate(rig_frames)}}
    job = _Job(str(out), int(seed), ext, int(png_compression), jpeg_quality, spec.tag_family, dict(spec.cameras),
               static_T, {c: k for k, c in enumerate(statics)}, static_targets,
               {"left": spec.rig.left, "right": spec.rig.right}, rig_T, board, sheets, markers, meshes,
               _random_light(look_rng), float(look_rng.uniform(*PAPER_WHITE)), float(look_rng.uniform(*INK_BLACK)),
               float(look_rng.uniform(0.25, 0.5)),
               {"gamma": gamma, "blur_px": blur_px, "noise_sigma": noise_sigma, "motion_blur": bool(motion_blur)})

    # ---- what to render
    tasks: list[tuple[str, list[int]]] = []
    truth_corners: dict[str, dict[str, list]] = {}
    board_tags = [(i, s, T) for i, s, T in board]
    marker_tags = [(i, s, T) for i, s, T, _ in markers]

    def add(stream: str, fl: list[int]):
        for a in range(0, len(fl), chunk):
            tasks.append((stream, fl[a:a + chunk]))

    for c in statics:
        if c not in requested:
            continue
        avail = sorted(static_targets[c])
        fl = avail if requested[c] is None else sorted({int(f) for f in requested[c]})
        missing = sorted(set(fl) - set(avail))
        if missing:
            raise ValueError(f"{c}: frames {missing[:5]} are not frames of the scene")
        if c not in static_T:
            raise ValueError(f"{c}: no true pose in sim.truth")
        cam = spec.cameras[c]
        corners_by_target = {t: project_tag_corners(cam, static_T[c], board_tags if t == 0 else marker_tags)
                             for t in (0, 1)}
        for f in fl:
            truth_corners[_truth_key(c, f, None)] = _jsonable(corners_by_target[static_targets[c][f]])
        add(c, fl)
    if "rig" in requested:
        avail = [int(f) for f in rig_frames]
        fl = avail if requested["rig"] is None else sorted({int(f) for f in requested["rig"]})
        missing = sorted(set(fl) - set(avail))
        if missing:
            raise ValueError(f"rig: frames {missing[:5]} have no true pose")
        for view in ("left", "right"):
            cam = spec.cameras[job.rig_names[view]]
            for f in fl:
                truth_corners[_truth_key("rig", f, view)] = _jsonable(
                    project_tag_corners(cam, rig_T[view][f], marker_tags))
            add(f"rig/{view}", fl)

    # ---- render
    n = 0
    if workers <= 1 or len(tasks) <= 1:
        global _JOB, _TABLE, _STATIC_CACHE
        saved = (_JOB, _TABLE, _STATIC_CACHE)
        _JOB, _TABLE, _STATIC_CACHE = job, None, {}
        try:
            n = sum(_render_task(t) for t in tasks)
        finally:
            _JOB, _TABLE, _STATIC_CACHE = saved
    else:
        n = _run_workers(job, tasks, int(workers))

    # ---- targets.json and truth
    for c in statics:
        by_target = {0: [], 1: []}
        for f, t in static_targets[c].items():
            by_target[t].append(f)
        targets = {}
        if by_target[0]:
            targets["board"] = _contiguous_range(np.array(by_target[0]), f"{c} board")
        if by_target[1]:
            targets["markers"] = _contiguous_range(np.array(by_target[1]), f"{c} markers")
        write_json_atomic(out / "images" / c / "targets.json", targets, indent=None)
    write_json_atomic(out / "images" / "truth_corners.json", truth_corners, indent=None)
    return {"images": n, "truth_corners": truth_corners}


def _truth_key(camera: str, frame: int, rig_view: str | None) -> str:
    return image_relpath(camera, frame, rig_view, "x")[:-2]


def _jsonable(corners: dict[int, np.ndarray]) -> dict[str, list]:
    return {str(i): [[round(float(u), 6), round(float(v), 6)] for u, v in uv] for i, uv in sorted(corners.items())}


if __name__ == "__main__":
    # run inside the importable module (not __main__), so pickled classes and globals are one and the same
    from stereobj_ba.render import _worker_main as _main
    sys.exit(_main(sys.argv[1:]))
