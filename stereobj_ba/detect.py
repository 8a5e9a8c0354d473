"""Tag detection: images (or videos) -> detections/ (the `detect` step).

Three backends, all returning corners in the contract's order (TL, TR, BR, BL
of the upright tag, as ``cv2.aruco.ArucoDetector`` reports them) and in the
contract's pixel convention (the centre of the top-left pixel is (0, 0)):

- ``"apriltag3"``: the AprilTag 3 reference library (``pupil_apriltags``) at
  full resolution (``quad_decimate=1``, ``refine_edges=1``). Best recall on
  small tags and sub-0.1 px corners on linear-light images (its own edge refit; ~0.5 px inward on
  sRGB camera images, which the default's linear-light re-fit undoes).
- ``"opencv"``: ``cv2.aruco.ArucoDetector`` with ``DICT_APRILTAG_*`` and the
  parameters in :data:`OPENCV_TUNED` (documented there, tuned for small,
  distant, blurred tags). Fast, less recall on tags under ~15 px, corners
  ~0.3 px.
- ``"hybrid"`` (:data:`DEFAULT`): every tag it reports was decoded by the
  reference library at full resolution; the candidates come from three places
  (:data:`HYBRID_PARAMS`):

  1. AprilTag 3 on the whole image decimated by 2 (``full_image_quad_decimate``):
     on cluttered, noisy 1280x720 frames the library's quad fitting at full
     resolution is ~75 of its ~95 ms; decimated it takes ~22 ms and finds the
     tags over ~25 px;
  2. OpenCV's decoded tags (:data:`HYBRID_OPENCV`) that pass 1 did not find:
     re-detected by AprilTag 3 on a 2x (then 3x) upsampled crop, kept if its
     decoder confirms the id;
  3. OpenCV's *rejected* candidate quads (found, not decoded; 8-32 px): tried
     by AprilTag 3 on crops at 1x, then 2x. A blurred, foreshortened tag that a
     cheaper whole-image pass loses is nearly always one of them (32 of 33 on
     the rendered rig frames). All crops of one scale go on one canvas: one
     library call.

  Pass 1 and OpenCV's candidate search (2, 3) see a low-contrast image (its
  unclipped grey levels span under ``stretch_contrast_below``) contrast-stretched,
  since both libraries threshold on absolute grey-level differences; the crops
  and the re-fit below use the original pixels. Then every tag's corners are
  re-fitted by AprilTag 3 at full resolution on a crop, in linear light for
  sRGB images (:func:`_refine_in_linear_light`).
  ``full_image_quad_decimate=1`` (``detect --thorough``) runs pass 1 at full
  resolution: a superset of AprilTag 3 alone by construction (the very same
  corners for linear images), 2.3x slower on the rendered scan. Keeping the
  unconfirmed OpenCV tags (``keep_unverified=True``) added 4 true tags and no
  false one on the small-tag set below.

Why this default (``python bench/bench_detect.py --rendered
bench/out/frontend/1_pixels --scan bench/out/frontend/1_pixels``, this 2-core
machine, 2026-12-22; recall = found / total):

==================================  ===========  ============  ==============  ============
set                                 opencv def   opencv tuned  apriltag3 qd=1  hybrid
==================================  ===========  ============  ==============  ============
26 real photos: tags                68           68            71              71
  median px vs apriltag3            0.81         0.48          0               0.24
synthetic 11-80 px: found           189/240      191/240       200/240         226/240
  median / p90 corner px            0.93/1.42    0.56/0.95     0.25/0.66       0.09/0.24
synthetic 9-25 px: found            234/600      238/600       283/600         400/600
synthetic, 4-7 px motion blur       60/240       60/240        99/240          92/240
  median corner px                  1.42         1.40          1.09            0.17
rendered scene, tags >= 20 px       0.927        0.927         0.958           0.965
  median corner px vs truth         1.06         0.69          0.49            0.12
ms per synthetic 1280x720 image     12           14            69              46
rig scan (1,200 PNGs), images/s     -            -             16.6            31.5
==================================  ===========  ============  ==============  ============

Under motion blur the decimated pass loses tags whose only OpenCV quad is the
quiet zone's outline, over ``rejected_max_side_px``; ``--thorough`` finds all
99 (1.8-2.6x the time), a 48 px cap 98 (1.4-1.9x here, 1.4-1.6x on the real
photographs).
On the 26 real photographs degraded 15 ways (darker, noisier, JPEG, blurred,
smaller, unevenly lit: ``bench_detect.py``'s "degraded" table) the default
finds at least as many tags as AprilTag 3 in every one.

(The synthetic and rendered images are camera-like: blurred in linear light,
then sRGB-encoded, which pulls every edge detector's corners inward; the
hybrid's linear-light re-fit removes it.) quad_decimate 1.5 / 2 alone found
164 / 132 of the 240 tags (3 / 0 of the 46 under 15 px). cv2.cornerSubPix on
AprilTag 3's corners (a window of half a cell) made them worse (0.25 -> 0.52
px). No backend reported anything on 30 tag-free clutter images. Throughput
with 2 worker processes at 1280x720, images in memory: hybrid 44.6 images/s
on the synthetic clutter set, 26.9 on 2x2 mosaics of the real photographs
(AprilTag 3 alone: 28.8 and 50.9); ``detect_scene`` on PNG files 37.7 (grey)
and 30.6 (colour) images/s, worker start-up (~1 s) included.

Two conversions make AprilTag 3's output contract-valid (found by rendering
``cv2.aruco.generateImageMarker`` tags with a known homography, rotated by
0/90/180/270 degrees and warped; see tests/test_detect.py):

- corner order: contract corner i is the library's corner
  ``_APRILTAG_TO_CONTRACT[i] = (1, 0, 3, 2)[i]``. The library lists the
  corners counter-clockwise in its y-up tag frame, starting bottom-left, which
  on a y-down image is TR, TL, BL, BR of the upright tag. The same holds for
  tag25h9 and tag16h5.
- pixel origin: the library puts the top-left pixel's *corner* at (0, 0), so
  its corners are +0.5 px in u and v against OpenCV's; we subtract 0.5. On the
  26 real photographs, raw library corners minus OpenCV SUBPIX corners have a
  median of (+0.53, +0.52) px, which confirms it on real pixels.

The pipeline :func:`detect_scene` reads ``images/`` (and optional videos) as
docs/scene-format.md says and writes ``detections/<static camera>.jsonl`` and
``detections/rig.jsonl``. Every frame whose image was read is listed, even
with no tags (``"tags": {}``, or ``"left": {}``), so a re-run knows it was
done; a rig view whose image was missing or unreadable is left out of its
line (the key is absent), so a re-run tries it again. Frames run in parallel
over all cores, one detector per process.

Example:
    >>> import cv2                                                   # doctest: +SKIP
    >>> # grey pixels as stored, as detect reads them (a plain imread turns a JPEG by its EXIF orientation)
    >>> tags = detect_tags(cv2.imread("frame.png", cv2.IMREAD_IGNORE_ORIENTATION))   # doctest: +SKIP
    >>> tags[0].id, tags[0].corners.shape                           # doctest: +SKIP
    (3, (4, 2))
    >>> detect_scene("data_samples/rendered")["rig_valid_frames"]   # doctest: +SKIP
    20
"""
from __future__ import annotations

import itertools
import json
import math
import multiprocessing
import os
import re
import stat
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path

import cv2
import numpy as np

from .errors import SceneFormatError, StereoObjBAError
from .io.scene_io import MAX_FRAME

BACKENDS = ("hybrid", "apriltag3", "opencv")
DEFAULT = "hybrid"

# tag families both libraries know: name -> cv2.aruco dictionary
FAMILIES = {
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
}

_APRILTAG_TO_CONTRACT = (1, 0, 3, 2)   # contract corner i = AprilTag-library corner [i]
_APRILTAG_PIXEL_OFFSET = 0.5           # library (0, 0) = top-left corner of the top-left pixel

# AprilTag 3 at full resolution: the reference the hybrid must match.
# quad_decimate=1: at 1.5 recall on tags under 15 px fell from 32/46 to 17/46, at 2 to 0/46.
# nthreads=1: frames run in parallel in processes instead (pa nthreads=2 gave only 1.46x).
APRILTAG3_PARAMS = {"quad_decimate": 1.0, "quad_sigma": 0.0, "refine_edges": 1, "decode_sharpening": 0.25,
                    "nthreads": 1}

# cv2.aruco.DetectorParameters for small (~11 px), distant, blurred tags; values measured with
# bench/bench_detect.py and its sweeps (26 real photographs, 240-tag synthetic set; corner error
# is the median against the exact corners):
OPENCV_TUNED = {
    # thresholding windows 3, 13, 23 px (the defaults) straddle 11-80 px tags; a step of 5
    # (5 windows) found 1 more tag of 240 for 1.7x the time.
    "adaptiveThreshWinSizeMin": 3,
    "adaptiveThreshWinSizeMax": 23,
    "adaptiveThreshWinSizeStep": 10,
    "adaptiveThreshConstant": 7.0,
    # minMarkerPerimeterRate is a fraction of the image's larger side; it is set per image from
    # this absolute side, so small tags pass at any resolution (OpenCV's default 0.03 needs a
    # side of 10 px at 1280 px wide and 14 px at 1920 px).
    "min_side_px": 4.0,
    # a looser polygon fit keeps blurred small tags four-sided; 0.05 lost 3 of the 68 real-photo
    # tags that 0.03 (the default) and 0.04 find, 0.04 finds 1 more synthetic tag than 0.03.
    "polygonalApproxAccuracyRate": 0.04,
    # corners of a small, tilted tag come closer than 5 % of its perimeter (the default).
    "minCornerDistanceRate": 0.03,
    # SUBPIX with a window of half a module (cell), at most 5 px: 0.28 px against 0.37 px with
    # the default 0.3 module; larger windows slide onto the data bits' corners (0.4-0.7 px).
    # CORNER_REFINE_APRILTAG measured 0.60 px and lost detections; CONTOUR 0.7 px.
    "cornerRefinementMethod": int(cv2.aruco.CORNER_REFINE_SUBPIX),
    "relativeCornerRefinmentWinSize": 0.5,
    "cornerRefinementWinSize": 5,
    "cornerRefinementMaxIterations": 30,
    "cornerRefinementMinAccuracy": 0.01,
}

# The hybrid's OpenCV pass only proposes candidates (AprilTag 3 confirms each on a crop), so it
# may correct more bits and needs no large window: AprilTag 3 already finds every tag over
# ~20 px. On 600 small tags (9-25 px, blur 0-1.3 px): AprilTag 3 alone 414, hybrid with these
# 438 (+6 %) for +9 ms per 1280x720 image; with the 3 windows of OPENCV_TUNED 439 for +12 ms;
# with errorCorrectionRate 0.6 far fewer (+1 %). No false positive on 30 clutter images.
HYBRID_OPENCV = {**OPENCV_TUNED, "errorCorrectionRate": 1.0, "adaptiveThreshWinSizeMin": 5,
                 "adaptiveThreshWinSizeMax": 15}

# hybrid-only parameters
HYBRID_PARAMS = {
    "union_opencv": True,       # run OpenCV as a second candidate generator
    # upsampling factors tried for AprilTag 3 on an OpenCV-only candidate, in this order (adding 1 found no
    # more tag on the degraded real photographs, and 1 first left a small blurred tag's corners 0.83 px off,
    # where 2x gave 0.59 px)
    "verify_scales": (2, 3),
    # an image whose 0.5th to 99.5th percentile grey levels (of its unclipped pixels: a saturated lamp or
    # window does not count; with it, the dark photographs lost 1 of 71) span less than this is seen by the
    # candidate passes (AprilTag 3 on the whole image, OpenCV) with those percentiles stretched to 0 and 255
    # (_stretch_contrast): both libraries threshold on absolute grey-level differences, so a dark or
    # washed-out image lost tags that AprilTag 3 at full resolution finds (the 26 real photographs at a
    # quarter of their exposure, spans 30-62: 67 of 71; all 71 stretched). Not for every image: on the
    # rendered rig frames (spans 133-190) stretching found 1 more tag of 355 for 1.4x the time (more
    # candidates in the clutter). Crops for verification and the corner re-fit stay on the original
    # pixels, and so does a whole-image pass at full resolution (--thorough: a superset of AprilTag 3
    # alone). 0: never.
    "stretch_contrast_below": 128,
    "keep_unverified": False,   # keep OpenCV-only tags AprilTag 3 could not confirm (OpenCV corners)
    # The whole-image AprilTag 3 pass: quad_decimate and quad_sigma for it only (crops always run at
    # full resolution, APRILTAG3_PARAMS). 2 / 0 (default): on cluttered, noisy 1280x720 rig frames
    # AprilTag 3's quad fitting at full resolution costs ~75 of its ~95 ms; decimated by 2 it takes
    # ~22 ms and loses the small and blurred tags, which OpenCV's candidates (decoded ones, and
    # rejected quads re-tried below) bring back. 1 / 0 (`detect --thorough`): the old default, a
    # superset of AprilTag 3 alone by construction, ~2.3x slower. Figures: see the module docstring.
    "full_image_quad_decimate": 2.0,
    "full_image_quad_sigma": 0.0,
    # OpenCV's rejected candidate quads (found but not decoded) with a side in [min, max] px are
    # re-tried by AprilTag 3 at full resolution on crops (all crops in one call per scale); 0: off.
    # On rendered rig frames 32 of the 33 tags that the decimated pass and OpenCV's decoder both lost
    # were among them.
    # 8 px: OpenCV's quad of a tag sits ~10 % inside AprilTag 3's corners; at 10 a real 10.6 px tag
    # (its quad 8.9 px) was lost once the photograph was slightly noisier.
    "rejected_min_side_px": 8.0,
    # 32 px: a larger tag survives the decimated pass; on the real photographs the 40-60 px rejected
    # quads (texture) cost 12 ms per 640x480 image, for no tag.
    "rejected_max_side_px": 32.0,
    "rejected_scales": (1, 2),      # upsampling factors tried on them (2 recovers the blurred small ones)
    "linear_refine": True,      # images are sRGB-encoded (camera output): re-fit each tag's corners in
                                # linear light (_refine_in_linear_light); False for linear (raw) images
}


def _srgb_decode(v):
    """sRGB-encoded values in [0, 1] -> linear light in [0, 1]."""
    v = np.clip(v, 0.0, 1.0)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def _srgb_encode(lin):
    """Linear light in [0, 1] -> sRGB-encoded values in [0, 1]."""
    lin = np.clip(lin, 0.0, 1.0)
    return np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)


def _srgb_to_linear_lut() -> np.ndarray:
    return np.clip(255.0 * _srgb_decode(np.arange(256) / 255.0) + 0.5, 0, 255).astype(np.uint8)


SRGB_TO_LINEAR = _srgb_to_linear_lut()


def _stretch_contrast(grey: np.ndarray, below: float = 256, lo_q: float = 0.005, hi_q: float = 0.995) -> np.ndarray:
    """The image with grey levels mapped linearly so that its lo_q / hi_q quantiles become 0 / 255
    (clipped), if they span less than ``below``; unchanged when they span more (or already (nearly) 0 to
    255), or when the image is flat. The quantiles leave out clipped pixels (0 and 255): a saturated lamp in
    a dark image does not stop the stretch."""
    hist = np.bincount(grey[::2, ::2].ravel(), minlength=256)
    hist[0] = hist[255] = 0      # clipped pixels (a lamp, a window, a shadow) say nothing about the tags' contrast
    if hist.sum() == 0:
        return grey
    cdf = np.cumsum(hist) / int(hist.sum())
    lo, hi = int(np.searchsorted(cdf, lo_q)), int(np.searchsorted(cdf, hi_q))
    if hi - lo < 8 or hi - lo >= min(below, 248):     # flat, or (nearly) the full range already
        return grey
    lut = np.clip((np.arange(256) - lo) * (255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)
    return lut[grey]


@dataclass(frozen=True, eq=False)
class TagDetection:
    """One detected tag.

    corners: (4, 2) float64 raw pixels, contract order (TL, TR, BR, BL of the upright tag),
        OpenCV pixel convention (centre of the top-left pixel = (0, 0)); read-only.
    backend: "apriltag3", "apriltag3-crop" (found by AprilTag 3 on a crop around an OpenCV candidate,
        upsampled or not) or "opencv".
    hamming: bits corrected by AprilTag 3's decoder (-1 if OpenCV decoded it).
    decision_margin: AprilTag 3's decision margin (nan if OpenCV decoded it).
    """

    id: int
    corners: np.ndarray
    backend: str = "apriltag3"
    hamming: int = -1
    decision_margin: float = float("nan")

    def __post_init__(self):
        c = np.array(self.corners, dtype=np.float64).reshape(4, 2)
        c.setflags(write=False)
        object.__setattr__(self, "corners", c)
        # derived once: the hybrid compares every candidate with every detection
        ctr = c.mean(axis=0)
        ctr.setflags(write=False)
        sides = _sides(c)
        object.__setattr__(self, "_center", ctr)
        object.__setattr__(self, "_sides", (float(sides.min()), float(sides.max())))

    @property
    def center(self) -> np.ndarray:
        """(2,) mean of the corners, px (read-only)."""
        return self._center

    @property
    def shortest_side_px(self) -> float:
        return self._sides[0]

    @property
    def longest_side_px(self) -> float:
        return self._sides[1]


def _sides(corners: np.ndarray) -> np.ndarray:
    """Side lengths (..., 4) of quads (..., 4, 2): corner i to corner i - 1."""
    d = corners - corners[..., [3, 0, 1, 2], :]
    return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)


def _overlaps(dets: list[TagDetection], others: list[TagDetection], same_id: bool = True) -> np.ndarray:
    """Per detection of ``dets``, whether one of ``others`` is the same tag: the same id, and centres closer
    than half the longer one's longest side (``same_id=False``: whatever its id)."""
    if not dets or not others:
        return np.zeros(len(dets), bool)
    c1, c2 = np.array([d.center for d in dets]), np.array([d.center for d in others])
    r1, r2 = np.array([d.longest_side_px for d in dets]), np.array([d.longest_side_px for d in others])
    near = np.linalg.norm(c1[:, None] - c2[None], axis=2) < 0.5 * np.maximum(r1[:, None], r2[None])
    if same_id:
        near &= np.array([d.id for d in dets])[:, None] == np.array([d.id for d in others])[None]
    return np.any(near, axis=1)


# --------------------------------------------------------------------------- detectors
def _apriltag_class():
    try:
        import pupil_apriltags
    except ImportError as e:   # pragma: no cover - depends on the environment
        raise ModuleNotFoundError("the apriltag3 and hybrid detectors need pupil-apriltags "
                                  "(pip install pupil-apriltags)") from e

    class _AprilTagDetector(pupil_apriltags.Detector):
        """pupil_apriltags.Detector with its destructor fixed.

        pupil-apriltags 1.0.4 frees the tag family before the detector, whose destructor
        (apriltag_detector_destroy -> apriltag_detector_clear_families -> quick_decode_uninit)
        then reads the freed family: a use after free, which segfaulted a 26-image script at
        exit in 8 runs of 8 at one point of this work (and in none later: it depends on the
        heap). Freeing the detector first is the C library's order.
        """

        def __del__(self):
            ptr = getattr(self, "tag_detector_ptr", None)
            if ptr is None:
                return
            self.tag_detector_ptr = None
            self.libc.apriltag_detector_destroy.restype = None
            self.libc.apriltag_detector_destroy(ptr)
            for fam, tf in self.tag_families.items():
                destroy = getattr(self.libc, f"{fam}_destroy")
                destroy.restype = None
                destroy(tf)
            self.tag_families = {}

    return _AprilTagDetector


_APRILTAG_DETECTORS = threading.local()


def _apriltag_detector(family: str, params: tuple):
    """One AprilTag 3 detector per (family, parameters) per thread (creating one builds a decode table; one
    detector used from two threads at once crashed the process: the C library keeps its state in it)."""
    key = (family, params)
    mine = getattr(_APRILTAG_DETECTORS, "by_key", None)
    if mine is None:
        mine = _APRILTAG_DETECTORS.by_key = {}
    det = mine.get(key)
    if det is None:
        det = _apriltag_class()(families=family, **dict(params))
        mine[key] = det
    return det


@lru_cache(maxsize=32)
def _opencv_detector(family: str, params: tuple, image_max_side: int):
    p = cv2.aruco.DetectorParameters()
    for k, v in params:
        if k == "min_side_px":
            p.minMarkerPerimeterRate = float(min(4.0 * v / max(image_max_side, 1), 4.0))
        else:
            setattr(p, k, type(getattr(p, k))(v))
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(FAMILIES[family]), p)


@lru_cache(maxsize=1)
def _opencv_param_names() -> frozenset[str]:
    p = cv2.aruco.DetectorParameters()
    return frozenset({a for a in dir(p) if not a.startswith("_") and not callable(getattr(p, a))} | {"min_side_px"})


def _split_params(detector: str, params: dict) -> tuple[tuple, tuple, dict]:
    """(apriltag params, opencv params, hybrid params) with defaults, checked against the backend."""
    if detector not in BACKENDS:
        raise ValueError(f"unknown detector {detector!r} (known: {', '.join(BACKENDS)})")
    allowed = {"apriltag3": set(APRILTAG3_PARAMS), "opencv": _opencv_param_names(),
               "hybrid": set(APRILTAG3_PARAMS) | _opencv_param_names() | set(HYBRID_PARAMS)}[detector]
    unknown = sorted(set(params) - allowed)
    if unknown:
        raise TypeError(f"detector {detector!r} has no parameter {', '.join(unknown)}")
    if detector == "hybrid":
        for k in ("quad_decimate", "quad_sigma"):
            if k in params:   # the crops must stay at full resolution; the whole-image pass has its own
                raise TypeError(f"detector 'hybrid' sets {k} for its whole-image pass with full_image_{k}")
        for k in ("verify_scales", "rejected_scales"):
            if k in params:
                v = params[k]
                if (not isinstance(v, (tuple, list)) or not v
                        or not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= 1 for x in v)):
                    raise TypeError(f"{k} takes a non-empty sequence of integer upsampling factors >= 1, got {v!r}")
    pa = {**APRILTAG3_PARAMS, **{k: v for k, v in params.items() if k in APRILTAG3_PARAMS}}
    cv = {**(HYBRID_OPENCV if detector == "hybrid" else OPENCV_TUNED),
          **{k: v for k, v in params.items() if k in _opencv_param_names()}}
    hy = {**HYBRID_PARAMS, **{k: v for k, v in params.items() if k in HYBRID_PARAMS}}
    return tuple(sorted(pa.items())), tuple(sorted(cv.items())), hy


def _as_grey(image) -> np.ndarray:
    if image is None:         # cv2.imread's answer for a missing or unreadable file
        raise TypeError("detect_tags needs a uint8 image, got None (cv2.imread returns None for a file it cannot "
                        "read: a wrong path?)")
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise TypeError(f"detect_tags needs a uint8 image, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = cv2.cvtColor(a, cv2.COLOR_BGRA2GRAY)
    elif a.ndim != 2:
        raise ValueError(f"detect_tags needs a grey (H, W) or BGR (H, W, 3) image, got shape {a.shape}")
    return np.ascontiguousarray(a)


def _from_apriltag(t, backend="apriltag3", scale=1, offset=(0.0, 0.0)) -> TagDetection:
    """A library detection -> contract order and pixels (on an image upsampled by ``scale`` at ``offset``)."""
    c = np.asarray(t.corners, float)[list(_APRILTAG_TO_CONTRACT)] - _APRILTAG_PIXEL_OFFSET
    if scale != 1:   # cv2.resize maps pixel centres as x_up = s * x + (s - 1) / 2
        c = (c - (scale - 1) / 2) / scale
    return TagDetection(int(t.tag_id), c + np.asarray(offset, float), backend, int(t.hamming),
                        float(t.decision_margin))


def _detect_apriltag3(grey, family, pa) -> list[TagDetection]:
    return [_from_apriltag(t) for t in _apriltag_detector(family, pa).detect(grey)]


def _detect_opencv(grey, family, cv) -> list[TagDetection]:
    return _opencv_candidates(grey, family, cv)[0]


def _opencv_candidates(grey, family, cv) -> tuple[list[TagDetection], list[np.ndarray]]:
    """OpenCV's decoded tags and its rejected candidate quads ((4, 2) arrays: found, not decoded)."""
    corners, ids, rejected = _opencv_detector(family, cv, max(grey.shape)).detectMarkers(grey)
    quads = [np.asarray(c, float).reshape(4, 2) for c in rejected]
    if ids is None:
        return [], quads
    return [TagDetection(int(i), np.asarray(c, float).reshape(4, 2), "opencv") for c, i in zip(corners, ids.ravel())], quads


def _crop_box(grey_shape, det_or_quad, margin: float) -> tuple[int, int, int, int, float]:
    """(x0, y0, x1, y1, radius): a square window of ``margin`` x the corner radius (+4 px) around a quad."""
    return _crop_boxes(grey_shape, [det_or_quad], margin)[0]


def _crop_boxes(grey_shape, quads, margin: float) -> list[tuple[int, int, int, int, float]]:
    """:func:`_crop_box` of each quad ((4, 2) arrays or detections), in one pass."""
    if not len(quads):
        return []
    Q = np.array([q.corners if isinstance(q, TagDetection) else q for q in quads], float).reshape(-1, 4, 2)
    ctr = Q.mean(axis=1)
    radius = np.max(np.linalg.norm(Q - ctr[:, None], axis=2), axis=1)
    half = np.ceil(margin * radius).astype(np.int64) + 4
    c = np.round(ctr).astype(np.int64)            # half to even, as round() of one value
    h, w = grey_shape
    x0, y0 = np.maximum(c[:, 0] - half, 0), np.maximum(c[:, 1] - half, 0)
    x1, y1 = np.minimum(c[:, 0] + half + 1, w), np.minimum(c[:, 1] + half + 1, h)
    return [(int(a), int(b), int(e), int(f), float(r)) for a, b, e, f, r in zip(x0, y0, x1, y1, radius)]


# crop half-width around a candidate quad or an OpenCV-decoded tag, in corner radii (+4 px): quiet zone and
# context. Around OpenCV-decoded tags it had been 2.0: 1.4 finds the same tags on the real photographs, their
# 15 degradations and the mixed and motion sets (bench_detect.py), 1 more on the rendered scene (3722 of
# 3856) and 2 fewer of 600 small ones (400), and the hybrid runs 13 % faster on the real mosaics (27.5-27.9
# against 24.4-24.6 images/s) and 5 % on synthetic frames: those crops are upsampled 2x
CROP_MARGIN = 1.4


def _verify_on_crop(grey, cand: TagDetection, family, pa, scales) -> TagDetection | None:
    """AprilTag 3 on an upsampled crop around an OpenCV candidate: its detection of the same id, or None."""
    ctr = cand.center
    x0, y0, x1, y1, radius = _crop_box(grey.shape, cand, CROP_MARGIN)
    crop = grey[y0:y1, x0:x1]
    det = _apriltag_detector(family, pa)
    for s in scales:
        up = cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)
        found = [_from_apriltag(t, "apriltag3-crop", s, (x0, y0)) for t in det.detect(up) if t.tag_id == cand.id]
        found = [d for d in found if np.linalg.norm(d.center - ctr) < radius]
        if found:
            return min(found, key=lambda d: np.linalg.norm(d.center - ctr))
    return None


def _detect_on_canvas(crops: list[np.ndarray], offsets_xy: list[tuple[int, int]], family, pa, backend: str,
                     scale: int = 1) -> list[list[TagDetection]]:
    """AprilTag 3 on image crops packed on one white canvas (one call instead of one per crop).

    ``offsets_xy[i]`` is crop i's top-left pixel in the image; with ``scale`` > 1 every crop is upsampled
    (cubic) first. Crops are packed in shelves (tallest first) 8 px apart, rows at most ~1,024 px
    wide, so the canvas is not mostly padding. Returns, per crop, the detections whose centre lies in
    its slot, in image pixels.
    """
    if not crops:
        return []
    if scale != 1:
        crops = [cv2.resize(c, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC) for c in crops]
    gap = 8
    row_w = max(1024, max(c.shape[1] for c in crops) + 2 * gap)
    slots = [(0, 0)] * len(crops)
    x = y = gap
    row_h = 0
    for i in sorted(range(len(crops)), key=lambda i: -crops[i].shape[0]):
        h, w = crops[i].shape
        if x + w + gap > row_w:
            x, y, row_h = gap, y + row_h + gap, 0
        slots[i] = (x, y)
        x += w + gap
        row_h = max(row_h, h)
    canvas = np.full((y + row_h + gap, row_w), 255, np.uint8)
    for (xs, ys), c in zip(slots, crops):
        canvas[ys:ys + c.shape[0], xs:xs + c.shape[1]] = c
    found_all = _apriltag_detector(family, pa).detect(canvas)
    out = []
    for (x0, y0), (xs, ys), c in zip(offsets_xy, slots, crops):
        # canvas pixel = s * crop pixel + (s - 1) / 2 + slot; _from_apriltag undoes the scale, then the offset
        off = (x0 - xs / scale, y0 - ys / scale)
        out.append([_from_apriltag(t, backend, scale, off) for t in found_all
                    if xs <= t.center[0] < xs + c.shape[1] and ys <= t.center[1] < ys + c.shape[0]])
    return out


def _verify_rejected(grey, quads: list[np.ndarray], found: list[TagDetection], family, pa, min_side: float,
                     max_side: float, scales) -> list[TagDetection]:
    """Tags among OpenCV's rejected candidate quads (found, but not decoded by OpenCV), confirmed by
    AprilTag 3 at full resolution on crops around them (all crops of one scale on one canvas, one call).

    A blurred, foreshortened tag that a blurred or decimated AprilTag 3 pass loses is, in the
    rendered scenes, almost always such a quad (32 of the 33 that the decimated pass and OpenCV's decoded
    tags both lost); a quad already explained by a detection, or outside [min_side, max_side] px, is
    not tried.
    """
    if not quads:
        return []
    Q = np.asarray(quads, float).reshape(-1, 4, 2)
    sides = _sides(Q)
    side = sides.min(axis=1)
    # a tag seen obliquely has one side up to ~2-3x the other; a longer sliver is texture, and costly
    ok = (side >= min_side) & (side <= max_side) & (sides.max(axis=1) <= np.minimum(3.0 * side, 2.0 * max_side))
    Q, side = Q[ok], side[ok]
    ctr = Q.mean(axis=1)
    if found and len(Q):   # explained by a detection: centre within half its longest side
        fc = np.array([d.center for d in found])
        fr = np.array([0.5 * d.longest_side_px for d in found])
        keep = ~np.any(np.linalg.norm(ctr[:, None] - fc[None], axis=2) < fr[None], axis=1)
        Q, side, ctr = Q[keep], side[keep], ctr[keep]
    # one quad per place (OpenCV reports the same quad at several thresholds): the first of each (against the
    # quads kept so far only: a matrix of all pairs took 1.4 GB for the 5,460 quads of a 4K texture)
    todo: list[int] = []
    for i in range(len(Q)):
        if not todo or not np.any(np.hypot(*(ctr[todo] - ctr[i]).T) < 0.5 * side[i]):
            todo.append(i)
    new: list[TagDetection] = []
    for s in scales:
        if not todo:
            break
        boxes = _crop_boxes(grey.shape, Q[todo], CROP_MARGIN)
        per = _detect_on_canvas([grey[y0:y1, x0:x1] for x0, y0, x1, y1, _ in boxes], [b[:2] for b in boxes],
                               family, pa, "apriltag3-crop", s)
        left = []
        for i, (*_, radius), dets in zip(todo, boxes, per):
            # near the quad, and not where a tag was already found (whatever its id)
            dets = [d for d in dets if np.linalg.norm(d.center - ctr[i]) < radius]
            near = [d for d, o in zip(dets, _overlaps(dets, found + new, same_id=False)) if not o]
            if near:
                new.append(min(near, key=lambda d: np.linalg.norm(d.center - ctr[i])))
            else:
                left.append(i)
        todo = left
    return new


def _refine_in_linear_light(grey, dets: list[TagDetection], family, pa, lut=SRGB_TO_LINEAR) -> list[TagDetection]:
    """Corners re-fitted by AprilTag 3 at full resolution on a linear-light crop around each detection
    (``lut=None``: on the image as it is, for linear images and detections from a decimated pass).

    Cameras blur in linear light and then encode with a gamma (sRGB): a blurred black/white edge is
    then no longer symmetric, and every edge-based detector places it towards the white side, i.e.
    the tag's corners move inward (measured on renders: 0.5 px median for AprilTag 3, 0.8 px for
    ArUco). Undoing the sRGB curve before fitting the edges removes it (0.09 px). Detection itself
    stays on the original image: on real photographs the linearised image loses dark tags (67 of 71).
    A tag the crop does not confirm keeps its original corners.
    """
    if not dets:
        return dets
    boxes = _crop_boxes(grey.shape, dets, 1.6)
    per = _detect_on_canvas([grey[y0:y1, x0:x1] if lut is None else lut[grey[y0:y1, x0:x1]] for x0, y0, x1, y1, _ in boxes],
                           [b[:2] for b in boxes], family, pa, "apriltag3")
    out = []
    for d, found in zip(dets, per):
        found = [TagDetection(f.id, f.corners, d.backend, f.hamming, f.decision_margin) for f in found
                 if f.id == d.id and np.max(np.linalg.norm(f.corners - d.corners, axis=1)) < 0.25 * d.shortest_side_px + 1.5]
        out.append(min(found, key=lambda f: np.linalg.norm(f.center - d.center)) if found else d)
    return out


def detect_tags(image: np.ndarray, family: str = "tag36h11", detector: str = DEFAULT, **params) -> list[TagDetection]:
    """Every tag in one image (several of the same id are all returned).

    Args:
        image: (H, W) grey or (H, W, 3) BGR (or BGRA) uint8.
        family: "tag36h11" (also "tag25h9", "tag16h5").
        detector: "hybrid" (default), "apriltag3" or "opencv" (see the module docstring).
        **params: overrides of :data:`APRILTAG3_PARAMS` (apriltag3, hybrid), of
            cv2.aruco.DetectorParameters attributes and ``min_side_px`` (opencv, hybrid; defaults
            :data:`OPENCV_TUNED`, :data:`HYBRID_OPENCV`), and of :data:`HYBRID_PARAMS` (hybrid; its
            whole-image pass takes ``full_image_quad_decimate`` / ``full_image_quad_sigma``, and
            ``quad_decimate`` / ``quad_sigma`` are refused).

    Returns:
        TagDetection list; corners (4, 2) in contract order and OpenCV pixel convention.

    Thread-safe: each thread gets detectors of its own (``detect`` runs frames in processes).

    Example:
        >>> [(t.id, t.backend) for t in detect_tags(img)]      # doctest: +SKIP
        [(3, 'apriltag3'), (4, 'apriltag3'), (5, 'apriltag3-crop')]
    """
    if family not in FAMILIES:
        raise ValueError(f"unsupported tag family {family!r} (known: {', '.join(FAMILIES)})")
    pa, cv, hy = _split_params(detector, params)
    grey = _as_grey(image)
    if min(grey.shape) < 8:
        return []
    if detector == "apriltag3":
        return _detect_apriltag3(grey, family, pa)
    if detector == "opencv":
        return _detect_opencv(grey, family, cv)
    whole = {"quad_sigma": hy["full_image_quad_sigma"], "quad_decimate": hy["full_image_quad_decimate"]}
    pa_full = tuple((k, whole.get(k, v)) for k, v in pa)
    seen = _stretch_contrast(grey, hy["stretch_contrast_below"])   # the candidate passes' image
    # at full resolution the whole-image pass stays on the original pixels: a superset of AprilTag 3 alone
    found = _detect_apriltag3(grey if hy["full_image_quad_decimate"] == 1 else seen, family, pa_full)
    def refit(dets):
        if hy["linear_refine"]:
            return _refine_in_linear_light(grey, dets, family, pa)
        if hy["full_image_quad_decimate"] != 1:   # corners of the decimated pass: re-fit at full resolution
            return _refine_in_linear_light(grey, dets, family, pa, lut=None)
        return dets

    if not hy["union_opencv"]:
        return refit(found)
    cands, rejected = _opencv_candidates(seen, family, cv)
    added: list[TagDetection] = []
    for cand, known in zip(cands, _overlaps(cands, found)):
        if known or _overlaps([cand], added)[0]:
            continue
        v = _verify_on_crop(grey, cand, family, pa, tuple(hy["verify_scales"]))
        if v is not None and not _overlaps([v], found + added)[0]:
            added.append(v)
        elif v is None and hy["keep_unverified"]:
            added.append(cand)
    found += added
    if hy["rejected_min_side_px"] > 0:
        found += _verify_rejected(grey, rejected, found, family, pa, hy["rejected_min_side_px"],
                                  hy["rejected_max_side_px"], tuple(hy["rejected_scales"]))
    return refit(found)


# --------------------------------------------------------------------------- synthetic images
def square_homography(center, side_px: float, angle_rad: float = 0.0, tilt=(0.0, 0.0), shear: float = 0.0) -> np.ndarray:
    """(3, 3) homography from the upright tag's unit square to pixels.

    Unit square: (0, 0) = top-left outer corner of the black border, (1, 0) top-right,
    (1, 1) bottom-right, (0, 1) bottom-left (x right, y down). The tag, about ``side_px``
    wide, is rotated by ``angle_rad`` (clockwise on screen) about ``center``; ``tilt``
    (dimensionless, ~0.3 is strong) adds perspective, ``shear`` an affine skew.
    """
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    S = np.array([[side_px, shear * side_px, -side_px / 2], [0, side_px, -side_px / 2], [0, 0, 1.0]])
    P = np.array([[1, 0, 0], [0, 1, 0], [tilt[0] / side_px, tilt[1] / side_px, 1.0]])
    R = np.array([[c, -s, center[0]], [s, c, center[1]], [0, 0, 1.0]])
    return R @ P @ S


def homography_corners(H: np.ndarray) -> np.ndarray:
    """(4, 2) pixels of the unit square's corners TL, TR, BR, BL under H (the true contract corners)."""
    p = np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float) @ np.asarray(H, float).T
    return p[:, :2] / p[:, 2:]


@lru_cache(maxsize=256)
def _marker_image(family: str, tag_id: int, cell: int, quiet: int) -> np.ndarray:
    d = cv2.aruco.getPredefinedDictionary(FAMILIES[family])
    cells = d.markerSize + 2                     # data bits + the black border (8 for tag36h11)
    m = cv2.aruco.generateImageMarker(d, tag_id, cells * cell)
    m = cv2.copyMakeBorder(m, quiet * cell, quiet * cell, quiet * cell, quiet * cell, cv2.BORDER_CONSTANT, value=255)
    m = m.astype(np.float32)
    m.setflags(write=False)
    return m


def render_tags(shape, tags: Iterable, *, background=128.0, black=20.0, white=235.0, blur_px: float = 0.0,
                noise_std: float = 0.0, rng: np.random.Generator | None = None, family: str = "tag36h11",
                supersample: int = 4, quiet_cells: int = 1, encoding: str = "srgb") -> np.ndarray:
    """A grey uint8 image of tags seen through homographies (for tests and benchmarks).

    Args:
        shape: (height, width).
        tags: (tag id, H) pairs, H as from :func:`square_homography`: the unit square is the
            outer edge of the black border, which a white quiet zone of ``quiet_cells`` cells
            surrounds; :func:`homography_corners` of H are the exact contract corners.
        background: a grey level or an (height, width) float image.
        black, white: grey levels of the tag's print.
        blur_px: Gaussian blur sigma (px) after area-averaging the ``supersample``-times finer image.
        noise_std: Gaussian noise (grey levels), from ``rng``.
        encoding: "srgb" (as cameras write images: area averaging and blur happen in linear light,
            then the sRGB curve; grey levels are display values) or "linear" (everything in the
            grey levels as given).
    """
    h, w = shape
    ss = int(supersample)
    bg = np.broadcast_to(np.asarray(background, np.float32), (h, w))
    hi = cv2.resize(np.ascontiguousarray(bg), (w * ss, h * ss), interpolation=cv2.INTER_NEAREST)
    cells = cv2.aruco.getPredefinedDictionary(FAMILIES[family]).markerSize + 2
    for tag_id, H in tags:
        H = np.asarray(H, float)
        side = float(np.mean(np.linalg.norm(homography_corners(H) - np.roll(homography_corners(H), 1, 0), axis=1)))
        cell = int(np.clip(round(side * ss / cells), 2, 32))
        m = _marker_image(family, int(tag_id), cell, quiet_cells)
        m = black + (white - black) * (m / 255.0)
        # marker pixel centre x_m -> unit square u = ((x_m + 0.5) / cell - quiet) / cells
        B = np.array([[1 / (cells * cell), 0, (0.5 / cell - quiet_cells) / cells],
                      [0, 1 / (cells * cell), (0.5 / cell - quiet_cells) / cells], [0, 0, 1.0]])
        # low-res pixel centre x -> fine pixel centre ss * x + (ss - 1) / 2
        A = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1.0]])
        q = 1 + 2 * quiet_cells / cells
        outer = homography_corners(H @ np.array([[q, 0, 0.5 - q / 2], [0, q, 0.5 - q / 2], [0, 0, 1.0]]))
        x0, y0 = np.floor(outer.min(0)).astype(int) - 2
        x1, y1 = np.ceil(outer.max(0)).astype(int) + 3
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            continue
        T = np.array([[1, 0, -x0 * ss], [0, 1, -y0 * ss], [0, 0, 1.0]]) @ A @ H @ B
        roi = (slice(y0 * ss, y1 * ss), slice(x0 * ss, x1 * ss))
        warped = cv2.warpPerspective(m.astype(np.float32), T, ((x1 - x0) * ss, (y1 - y0) * ss), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        inside = warped >= 0
        hi[roi][inside] = warped[inside]
    if encoding == "srgb":
        hi = _srgb_decode(hi / 255.0)
    elif encoding != "linear":
        raise ValueError(f"encoding must be 'srgb' or 'linear', got {encoding!r}")
    lo = cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA)
    if blur_px > 0:
        lo = cv2.GaussianBlur(lo, (0, 0), blur_px)
    if encoding == "srgb":
        lo = (255.0 * _srgb_encode(lo)).astype(np.float32)
    if noise_std > 0:
        lo = lo + (rng if rng is not None else np.random.default_rng(0)).normal(0.0, noise_std, lo.shape)
    return np.clip(np.rint(lo), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- scene pipeline
_IMAGE_NAME = re.compile(r"^([0-9]{6,})\.(png|jpe?g)\Z", re.IGNORECASE)   # ASCII digits; no trailing newline
_TARGETS = ("board", "markers")
CHECKPOINT_S = 30.0          # rewrite the current camera's jsonl at least this often


def load_targets(path: str | Path) -> list[tuple[int, int, str]]:
    """images/<static camera>/targets.json -> [(first, last, target)], inclusive ranges.

    The contract's ``{"board": [first, last], "markers": [first, last]}``; a target may be
    absent, and (an extension) a list of ranges ``[[first, last], ...]`` is accepted. A key given
    twice is an error (as in every scene file), not "the last one wins".
    """
    # the scene files' JSON reader: rejects a key given twice
    from .io.scene_io import _loads

    path = Path(path)
    if not path.is_file():
        if path.exists() or path.is_symlink():
            raise SceneFormatError(str(path), "not a regular file")
        raise SceneFormatError(str(path), "file not found (a static camera's images need it: "
                               '{"board": [first, last], "markers": [first, last]}, frame ranges, inclusive)')
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SceneFormatError(str(path), f"cannot read: {e}") from None
    d = _loads(text, path)
    if not isinstance(d, dict):
        raise SceneFormatError(str(path), "expected a JSON object")
    out = []
    for key, v in d.items():
        if key not in _TARGETS:
            raise SceneFormatError(str(path), "unknown target (known: board, markers)", key=key)
        ranges = v if isinstance(v, list) and v and all(isinstance(r, list) for r in v) else [v]
        for r in ranges:
            if not (isinstance(r, list) and len(r) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                               for x in r)):
                raise SceneFormatError(str(path), "expected [first, last] (integer frame numbers)", key=key)
            if r[0] < 0 or r[1] < r[0]:
                raise SceneFormatError(str(path), f"needs 0 <= first <= last, got {r}", key=key)
            out.append((r[0], r[1], key))
    out.sort()
    for (a0, a1, ta), (b0, b1, tb) in itertools.pairwise(out):
        if b0 <= a1:
            raise SceneFormatError(str(path), f"ranges [{a0}, {a1}] ({ta}) and [{b0}, {b1}] ({tb}) overlap", key=tb)
    return out


def _target_of(ranges, frame: int) -> str | None:
    for first, last, t in ranges:
        if first <= frame <= last:
            return t
    return None


# worker state: set by _init_worker in each process (or in-process when workers == 1)
_WORKER: dict = {}


def _init_worker(detector: str, family: str, params: dict, single_thread: bool, parent: int | None = None) -> None:
    from .procs import die_with_parent
    die_with_parent(parent)          # a worker process dies with the command (None: this process)
    if single_thread:
        cv2.setNumThreads(1)
    _WORKER.update(detector=detector, family=family, params=params)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _decode_grey(data: np.ndarray) -> np.ndarray | None:
    """A PNG/JPEG file's bytes -> grey uint8, pixels as stored. A 16-bit PNG is shifted right by what its
    largest value needs (8 bits for 16-bit data, 2 for 10-bit data stored in the low bits), not by 8 always:
    machine-vision cameras write 10- and 12-bit data in 16-bit PNGs, which OpenCV's 8-bit read made black."""
    flags = cv2.IMREAD_IGNORE_ORIENTATION
    if len(data) > 24 and bytes(data[:8]) == _PNG_SIGNATURE and data[24] == 16:
        img = cv2.imdecode(data, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR | flags)
        if img is None:
            return None
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
        if img.dtype == np.uint16:
            shift = max(int(img.max()).bit_length() - 8, 0)
            img = (img >> shift).astype(np.uint8)
        return img
    return cv2.imdecode(data, cv2.IMREAD_GRAYSCALE | flags)


def _detect_task(task):
    """(key, path or image, (width, height)) -> (key, [(id, corners list)] or None, error or None)."""
    key, src, size = task
    if isinstance(src, str):
        try:       # non-blocking: a FIFO put there since the listing must not hang the run
            with open(os.open(src, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)), "rb") as fh:
                if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                    return key, None, "not a regular file"
                data = np.frombuffer(fh.read(), np.uint8)
        except OSError as e:
            return key, None, f"cannot read ({e.strerror or e})"
        try:   # raw pixels, as the camera model's: an EXIF orientation is not applied
            img = _decode_grey(data) if data.size else None
        except cv2.error:   # e.g. a header claiming more pixels than OpenCV will allocate
            img = None
        if img is None:
            return key, None, "cannot decode (not a PNG/JPEG image, or truncated)"
    else:
        img = src
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        return key, None, (f"image is {img.shape[1]}x{img.shape[0]}, scene.json gives its camera "
                           f"{size[0]}x{size[1]}")
    try:
        dets = detect_tags(img, _WORKER["family"], _WORKER["detector"], **_WORKER["params"])
    except (cv2.error, ValueError) as e:        # one odd image must not end a long run
        return key, None, f"the detector failed: {str(e).strip().splitlines()[-1]}"
    return key, [(d.id, np.round(d.corners, 4).tolist()) for d in dets], None    # 1e-4 px in the files


class _Runner:
    """Runs _detect_task over tasks: in spawned worker processes (fork deadlocks OpenCV's thread
    pool), started at the first task, or in this process when workers == 1. A worker that dies
    (a crash in C) is an error naming the images in flight, not a hang."""

    def __init__(self, workers: int, init_args: tuple):
        self.workers, self.init_args = workers, init_args
        self.pool = None
        if workers == 1:
            _init_worker(*init_args, False)

    def run(self, tasks: Iterable) -> Iterator:
        """Results in submission order; at most 4 tasks per worker in flight (videos stay lazy)."""
        if self.workers == 1:
            for t in tasks:
                yield _detect_task(t)
            return
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        pending = deque()
        try:
            for t in tasks:
                if self.pool is None:
                    self.pool = ProcessPoolExecutor(self.workers, multiprocessing.get_context("spawn"),
                                                    _init_worker, (*self.init_args, True, os.getpid()))
                pending.append((t[0][3], self.pool.submit(_detect_task, t)))
                while len(pending) >= 4 * self.workers:
                    yield pending.popleft()[1].result()
            while pending:
                yield pending.popleft()[1].result()
        except BrokenProcessPool:
            names = ", ".join(name for name, _ in pending)
            raise StereoObjBAError(f"a detector process died while detecting one of: {names}") from None

    def close(self, ok: bool = True) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=ok, cancel_futures=not ok)
            self.pool = None


class _Progress:
    """A one-line progress bar on stderr: frames, frames/s, ETA (a line every 10 s when not a TTY)."""

    def __init__(self, label: str, total: int | None, enabled: bool, approx: bool = False):
        self.label, self.total, self.enabled, self.approx = label, total, enabled, approx
        self.done = 0
        self.t0 = self.last = time.perf_counter()
        self.tty = enabled and sys.stderr.isatty()

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.perf_counter()
        if self.enabled and now - self.last >= (0.2 if self.tty else 10.0):
            self.last = now
            self._print(end="\r" if self.tty else "\n")

    def _print(self, end: str) -> None:
        dt = max(time.perf_counter() - self.t0, 1e-9)
        rate = self.done / dt
        total = f"/{'~' if self.approx else ''}{self.total}" if self.total else ""
        eta = ""
        if self.total and rate > 0 and self.done < self.total:
            s = int((self.total - self.done) / rate)
            eta = f"  ETA {s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
        sys.stderr.write(f"detect {self.label}: {self.done}{total} images  {rate:.1f} images/s{eta}   {end}")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            self._print(end="\n")


def _file_kind(p: Path) -> str | None:
    """None for a regular file (or a link to one); else why it is not an image file."""
    try:
        mode = p.stat().st_mode
    except FileNotFoundError:
        return "a broken symbolic link"
    except OSError as e:
        return f"cannot stat ({e.strerror or e})"
    if stat.S_ISREG(mode):
        return None
    kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else
            "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a special file")
    return f"not a regular file: {kind}"


def _list_images(folder: Path, rel: str, skipped: list) -> dict[int, Path]:
    """frame -> image path of a folder of <frame:06d>.png|.jpg (bad names and anything that is not a
    regular file, a FIFO say, which would block the reader forever, reported in ``skipped``)."""
    out: dict[int, Path] = {}
    names = sorted((p for p in folder.iterdir() if not p.name.startswith(".")),
                   key=lambda p: (p.stem, p.suffix.lower() != ".png", p.name))
    for p in names:
        if p.is_dir() or p.name == "targets.json":
            continue
        kind = _file_kind(p)
        if kind is not None:
            skipped.append({"name": f"{rel}/{p.name}", "reason": kind})
            continue
        m = _IMAGE_NAME.match(p.name)
        if not m:
            skipped.append({"name": f"{rel}/{p.name}", "reason": "not named <frame:06d>.png or .jpg"})
            continue
        f = int(m.group(1))
        if f > MAX_FRAME:
            skipped.append({"name": f"{rel}/{p.name}", "reason": f"frame {f} is over the largest frame number, "
                                                                  f"{MAX_FRAME:,}"})
            continue
        if f in out:
            skipped.append({"name": f"{rel}/{p.name}", "reason": f"frame {f} is also {out[f].name}; used that one"})
            continue
        out[f] = p
    return out


@contextmanager
def _stderr_to(sink):
    """File descriptor 2 goes to ``sink`` (a file) for the duration.

    FFmpeg's own messages ("moov atom not found" on an empty or truncated .mp4) are printed by its
    default av_log callback straight to the process's stderr; neither cv2.utils.logging (OpenCV's
    logger only) nor anything else in cv2's Python API reaches them. OPENCV_FFMPEG_LOGLEVEL does,
    but OpenCV reads it when its FFmpeg backend initialises (opencv-python 5.1: once a process, at
    the first video opened or written), so setting it here would silence FFmpeg for the rest of
    the process, or not at all. This is scoped, and the messages are kept for our error.
    """
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):
        yield
        return
    try:
        os.dup2(sink.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


_AV_PREFIX = re.compile(r"^(\[[^\]]*\]\s*)+")     # "[mov,mp4,m4a,3gp,3g2,mj2 @ 0x55d7...] "


class _Video:
    """cv2.VideoCapture with FFmpeg's and OpenCV's messages kept off stderr (see :func:`_stderr_to`);
    the last one says why a video cannot be opened."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.log = tempfile.TemporaryFile()     # noqa: SIM115  (closed by close())
        self.cap = self._quiet(cv2.VideoCapture, str(path))
        if not self.cap.isOpened():
            self.fail("cannot open the video")
        # raw frames, as the camera model's (and the images'): a rotation in the container is not applied
        self.cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)

    def _quiet(self, fn, *args):
        if self.log.tell() > 1 << 20:
            self.log.seek(0)
            self.log.truncate()
        with _stderr_to(self.log):
            return fn(*args)

    def said(self) -> str:
        """The last line FFmpeg or OpenCV printed, without FFmpeg's "[demuxer @ 0x...]" prefix."""
        self.log.seek(0)
        lines = [_AV_PREFIX.sub("", x).strip() for x in self.log.read().decode("utf-8", "replace").splitlines()]
        self.log.seek(0, os.SEEK_END)
        lines = [x for x in lines if x]
        return lines[-1][:200] if lines else ""

    def fail(self, message: str):
        said = self.said()
        self.close()
        raise SceneFormatError(str(self.path), message + (f" (FFmpeg: {said})" if said else ""))

    def grab(self) -> bool:
        return self._quiet(self.cap.grab)

    def retrieve(self):
        return self._quiet(self.cap.retrieve)

    def get(self, prop) -> float:
        return self.cap.get(prop)

    def close(self) -> None:
        if getattr(self, "cap", None) is not None:
            self.cap.release()
            self.cap = None
        self.log.close()


def _check_video(path: Path, fps: float, camera: str, size: tuple[int, int]) -> tuple[int | None, float | None]:
    """Open a video and decode its first frame, before any detection: its sample count at ``fps`` and its
    own frame rate (each None: unknown). A video that cannot be opened, read, or is not the camera's size is
    an error."""
    v = _Video(path)
    try:
        if not v.grab():
            v.fail("no frame can be read from the video")
        ok, img = v.retrieve()
        if not ok or img is None:
            v.fail("cannot decode the video's first frame")
        if (img.shape[1], img.shape[0]) != tuple(size):
            v.fail(f"the video is {img.shape[1]}x{img.shape[0]}, scene.json gives camera {camera} "
                   f"{size[0]}x{size[1]}")
        n, native = v.get(cv2.CAP_PROP_FRAME_COUNT), v.get(cv2.CAP_PROP_FPS)
    finally:
        v.close()
    native = native if native and native > 0 else None
    if not n or n <= 0:
        return None, native
    return _samples_in(int(n), fps, native or fps), native


def _samples_in(n: int, fps: float, native: float) -> int:
    """How many samples _video_samples gives from a video of n frames: the k whose frame
    (:func:`_video_frame_of_sample`, increasing in k, and >= k) is < n. (ceil(n * fps / native) was one
    more for some rates: a complete 29.97 fps video at --fps 15 was reported truncated.)"""
    lo, hi = 0, n                     # frame(n) >= n: the count is in [0, n]
    while lo < hi:
        mid = (lo + hi) // 2
        if _video_frame_of_sample(mid, fps, native) < n:
            lo = mid + 1
        else:
            hi = mid
    return lo


def _video_frame_of_sample(k: int, fps: float, native: float) -> int:
    """The video frame _video_samples takes for sample k: the first at or after k / fps s, and each frame at most
    once (so frame k when fps >= the video's rate). Above a video's rate samples are so numbered by frame, not
    by time: a rig whose two videos have different rates is refused at an --fps above the lower one
    (:func:`_check_rig_rates`), where its left and right of one frame number would be of different moments."""
    return max(k, math.ceil((k / fps - 1e-9) * native))


def _check_rig_rates(streams: list) -> None:
    """Both rig views from videos of different frame rates: --fps must not be above the lower rate (there
    each video's samples are its frames one by one, numbered by frame: left and right of one rig frame would
    be of different moments). At or below it both are sampled by time, and pair. A rate the container does
    not give is not checked."""
    for stream in streams:
        vids = [src for src in stream.sources if src.video is not None] if stream.name == "rig" else []
        if len(vids) != 2:
            continue
        if vids[0].video[1] != vids[1].video[1]:        # (the library takes an fps per video)
            raise StereoObjBAError(f"the rig's videos are sampled at different rates ({vids[0].view} "
                                   f"{vids[0].video[1]:g} fps, {vids[1].view} {vids[1].video[1]:g} fps): sample k "
                                   f"of each would be of different moments; give both the same fps")
        if None in (vids[0].video_native_fps, vids[1].video_native_fps):
            continue
        rates = [src.video_native_fps for src in vids]
        fps = vids[0].video[1]
        if abs(rates[0] - rates[1]) > 1e-9 * max(rates) and fps > min(rates) * (1 + 1e-12):
            low = vids[0] if rates[0] < rates[1] else vids[1]
            high = vids[1] if low is vids[0] else vids[0]
            raise StereoObjBAError(
                f"the rig's videos have different frame rates ({low.view} {low.rel}: {low.video_native_fps:g} fps, "
                f"{high.view} {high.rel}: {high.video_native_fps:g} fps), and --fps {fps:g} is above the lower one: "
                f"there each video's frames would be taken one by one, so one rig frame's left and right views "
                f"would be of different moments; use --fps {low.video_native_fps:g} or less")


def _check_resume_stamps(stream: _Stream, out: _Output) -> None:
    """A resumed video must be sampled as before: each done frame's stamp is the time of the video frame that
    this run's --fps takes for it (else the file would mix two samplings under one frame numbering). A rig
    row's one stamp is its left view's when that is a video (else its right view's), so only that one is
    checked."""
    videos = [src for src in stream.sources if src.video is not None]
    if stream.name == "rig":
        videos = [src for src in videos if src.view == "left"] or videos[:1]
    for src in videos:
        path, fps = src.video
        native = src.video_native_fps or fps
        for f, row in sorted(out.rows.items()):
            if (src.view or "tags") not in row or not isinstance(row.get("stamp"), (int, float)):
                continue
            t = _video_frame_of_sample(f, fps, native) / native
            if abs(row["stamp"] - t) > 0.5 / native + 1e-6:
                raise SceneFormatError(str(out.path), f"frame {f} was sampled at {row['stamp']:.6g} s, but "
                                       f"{Path(path).name} at --fps {fps:g} gives that frame number to {t:.6g} s: "
                                       f"the earlier run sampled at another rate (or another video); run with its "
                                       f"--fps, or with --no-resume", key="stamp")


def _video_samples(path: Path, fps: float, done: set, skipped: list, rel: str, count: int | None = None):
    """Yield (sampled frame number, video time s, BGR image) at ``fps``; done frames are grabbed, not decoded.

    Sample k is the first video frame at or after k / fps s (every frame when fps >= the video's). A video
    that ends before the ``count`` samples its header promised (truncated) is reported in ``skipped``.
    """
    cap = _Video(path)
    native = cap.get(cv2.CAP_PROP_FPS)
    native = native if native and native > 0 else fps
    i = k = 0
    try:
        while cap.grab():
            frame, i = i, i + 1
            t = frame / native
            if frame < _video_frame_of_sample(k, fps, native):   # the rule the resume check predicts with
                continue
            if k not in done:
                ok, img = cap.retrieve()
                if ok and img is not None:
                    yield k, t, img
                else:
                    skipped.append({"name": f"{rel}#{k}", "reason": "cannot decode this video frame"})
            k += 1
        if count is not None and k < count:
            skipped.append({"name": rel, "reason": f"the video ended after {k} of the {count} samples its header "
                                                   f"promises at this --fps (truncated?)"})
    finally:
        cap.close()


def _normalise_videos(videos, spec) -> dict[tuple[str, str | None], tuple[Path, float]]:
    """{"left"|"right"|rig camera name|static camera name: (path, fps)}, or an iterable of such
    (camera, (path, fps)) pairs (what a command line gives: a camera may come twice there, which is
    an error), -> {(stream, view): (path, fps)}."""
    if videos is None:
        items = []
    elif hasattr(videos, "items"):
        items = list(videos.items())
    else:
        try:
            items = [(key, value) for key, value in videos]
        except (TypeError, ValueError):
            raise StereoObjBAError(f"videos: expected {{camera: (path, fps)}} or [(camera, (path, fps)), ...], "
                                   f"got {videos!r}") from None
    out, given = {}, {}
    for key, value in items:
        try:
            path, fps = value
            fps = float(fps)
        except (TypeError, ValueError):
            raise StereoObjBAError(f"video {key!r}: expected (path, fps), got {value!r}") from None
        if not math.isfinite(fps):
            raise StereoObjBAError(f"video {key!r}: fps must be a finite number, got {fps}")
        if fps <= 0:
            raise StereoObjBAError(f"video {key!r}: fps must be positive, got {fps}")
        if str(path) == "":     # Path("") is "." (the current directory): it said "not a regular video file"
            raise StereoObjBAError(f"video {key!r}: the video's path is empty")
        if key in ("left", spec.rig.left):
            k, label = ("rig", "left"), f"rig left ({spec.rig.left})"
        elif key in ("right", spec.rig.right):
            k, label = ("rig", "right"), f"rig right ({spec.rig.right})"
        elif key in spec.static_cameras:
            k, label = (key, None), key
        else:
            raise StereoObjBAError(f"video {key!r}: not a camera of scene.json (static: "
                                   f"{', '.join(spec.static_cameras)}; rig: left, right)")
        if k in out:
            raise StereoObjBAError(f"video {key!r}: camera {label} has two videos, {given[k]}={out[k][0]} "
                                   f"and {key}={path} (one video per camera)")
        p = Path(path)
        if not p.is_file():
            if p.exists():
                raise SceneFormatError(str(path), "not a regular video file" + (" (a directory)" if p.is_dir() else ""))
            raise SceneFormatError(str(path), "video file not found")
        out[k], given[k] = (p, fps), key
    return out


def _read_rows(path: Path, loader) -> dict[int, dict]:
    """frame -> row of an existing detections file, validated by its scene_io loader first."""
    loader(path)
    rows = {}
    for line in path.read_text(encoding="utf-8-sig").split("\n"):    # as scene_io reads: a BOM, "\n" only
        if line.strip():
            o = json.loads(line)
            rows[o["frame"]] = o
    return rows


def _ordered(row: dict) -> dict:
    """A row with the contract's keys first, in the contract's order (other keys kept after them)."""
    first = [k for k in ("frame", "target", "stamp", "left", "right", "tags") if k in row]
    return {**{k: row[k] for k in first}, **{k: v for k, v in row.items() if k not in first}}


def _unique_tags(dets: list, name: str, duplicates: list) -> dict[str, list]:
    """{str(id): corners}; an id seen twice in one image is ambiguous: dropped and reported."""
    ids = [i for i, _ in dets]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        duplicates.append({"name": name, "ids": dup})
    return {str(i): c for i, c in dets if i not in dup}


@dataclass
class _Source:
    """Where one camera's (or one rig view's) images come from."""

    view: str | None                  # None: a static camera; "left" / "right": a rig view
    rel: str                          # for reports: "images/static_1", "images/rig/left" or the video path
    size: tuple[int, int]             # (width, height) scene.json gives the camera
    files: dict[int, Path] = field(default_factory=dict)
    video: tuple[Path, float] | None = None
    video_count: int | None = None    # its samples at the fps (None: unknown), from _check_video
    video_native_fps: float | None = None   # its frame rate as the container gives it (None: unknown)
    stamps: dict = field(default_factory=dict)   # frame -> [size, mtime_ns] of its image file when listed
    camera: str = ""                  # its camera's name in scene.json

    def describe(self, root: Path) -> dict:
        """What detect.json records of it (``sources``): {"images": folder} or {"video": path, "fps"}, the
        path relative to the scene directory ``root`` if the video is inside it (a scene moved or mounted
        elsewhere is resumed from its own video), else absolute."""
        if self.video is None:
            return {"images": self.rel}
        p = Path(self.video[0]).resolve()
        try:
            where = p.relative_to(Path(root).resolve()).as_posix()
        except ValueError:
            where = str(p)
        return {"video": where, "fps": float(self.video[1])}


@dataclass
class _Stream:
    """One detections file: a static camera (with its targets.json ranges) or the rig."""

    name: str
    sources: list[_Source]
    ranges: list | None
    skipped: list


def _plan(root: Path, spec, vids: dict, notes: list) -> list[_Stream]:
    """Every stream with images or a video; targets.json is read (and checked) here, before any detection."""
    images = root / "images"
    if images.is_dir():
        for p in sorted(images.iterdir()):
            if p.is_dir() and p.name not in set(spec.static_cameras) | {"rig"} and not p.name.startswith("."):
                notes.append(f"images/{p.name}/: not a static camera of scene.json (ignored)")
    elif not vids:
        raise SceneFormatError(str(images), "not found (detect reads images/<camera>/<frame:06d>.png, "
                               "images/rig/left|right/..., or videos)")

    def source(key, view, folder, rel, cam, skipped):
        cm = spec.cameras[cam]
        src = _Source(view, rel, (cm.width, cm.height), camera=cam)
        if key in vids:
            src.video, src.rel = vids[key], str(vids[key][0])
        elif folder.is_dir():
            src.files = _list_images(folder, rel, skipped)
        return src if src.video or src.files else None

    streams = []
    for cam in spec.static_cameras:
        skipped: list = []
        src = source((cam, None), None, images / cam, f"images/{cam}", cam, skipped)
        if src or skipped:
            streams.append(_Stream(cam, [src] if src else [], load_targets(images / cam / "targets.json"), skipped))
        elif (root / "detections" / f"{cam}.jsonl").exists():
            notes.append(f"images/{cam}/: no images and no --video: nothing detected for static camera {cam!r} "
                         f"now (its detections/{cam}.jsonl from before is kept)")
        else:
            notes.append(f"images/{cam}/: no images and no --video: nothing detected for static camera {cam!r}, "
                         f"and a scene needs detections/{cam}.jsonl to be solved")
    skipped = []
    rig = [s for view in ("left", "right") if (s := source(("rig", view), view, images / "rig" / view,
                                                           f"images/rig/{view}", getattr(spec.rig, view), skipped))]
    if len(rig) == 2 and bool(rig[0].video) != bool(rig[1].video):
        vid, img = (rig[0], rig[1]) if rig[0].video else (rig[1], rig[0])
        raise StereoObjBAError(f"the rig's {vid.view} view is a video ({vid.rel}) and its {img.view} view images "
                               f"({img.rel}): a video's samples are numbered 0, 1, ... at --fps, the images by "
                               f"their names, so their frames would pair different moments; give both views as "
                               f"videos (--video {img.view}=PATH) or both as images")
    if len(rig) == 2 and not (rig[0].video or rig[1].video):
        reported = {x["name"].rsplit(".", 1)[0] for x in skipped}    # (a FIFO, say: skipped by its name)
        for src, other in ((rig[0], rig[1]), (rig[1], rig[0])):
            for f in sorted(set(other.files) - set(src.files)):
                if f"{src.rel}/{f:06d}" not in reported:
                    skipped.append({"name": f"{src.rel}/{f:06d}{other.files[f].suffix}",     # as its twin is named
                                    "reason": f"missing (the {other.view} image exists)"})
    elif len(rig) == 1:
        missing = "right" if rig[0].view == "left" else "left"
        notes.append(f"images/rig/{missing}/: no images and no --video for it: no {missing} views are detected "
                     f"now (any in rig.jsonl from before are kept)")
    if rig or skipped:
        streams.append(_Stream("rig", rig, None, skipped))
    elif not (root / "detections" / "rig.jsonl").exists():     # (a re-run for the static cameras alone is fine)
        notes.append("images/rig/left/ and images/rig/right/: no images and no --video: no rig frames are "
                     "detected, and a scene needs detections/rig.jsonl to be solved")
    return streams


def _tasks(stream: _Stream, src: _Source, done: set, vst: dict):
    """(tasks, count or None) of one source: ((frame, view, target, name, stamp), path or image, size) each."""
    def target(f, name):
        if src.view is not None:
            return "rig"
        t = _target_of(stream.ranges, f)
        if t is None:
            stream.skipped.append({"name": name, "reason": "outside every range of targets.json"})
        return t

    if src.video is None:
        tasks = []
        for f, p in sorted(src.files.items()):
            name = f"{src.rel}/{p.name}"
            tgt = target(f, name)
            if tgt is None:
                continue
            if f in done:
                vst["already_done"] += 1
                continue
            tasks.append(((f, src.view, tgt, name, None), str(p), src.size))
        return tasks, len(tasks)
    path, fps = src.video
    vst["already_done"] = len(done)
    left = None if src.video_count is None else max(src.video_count - sum(f < src.video_count for f in done), 0)

    def gen():
        for k, t, img in _video_samples(path, fps, done, stream.skipped, src.rel, src.video_count):
            name = f"{src.rel}#{k}"
            tgt = target(k, name)
            if tgt is not None:
                if img.ndim == 3:            # a third of the bytes to send to the workers
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                yield ((k, src.view, tgt, name, t), img, src.size)
    return gen(), left


def _row_keys(rows: dict) -> set:
    """(frame, view) of every view rows list ("tags" for a static camera), and (frame, None) per frame."""
    return {(f, k) for f, r in rows.items() for k in ("tags", "left", "right") if k in r} | {(f, None) for f in rows}


class _Output:
    """One camera's detections file and its rows (frame -> contract row).

    The file is rewritten (atomically) when the camera's detection finished. Before that, at a
    checkpoint or after an error or Ctrl-C, only if the rows list at least every view the file
    listed before this run, so a failed run never leaves less than there was: with ``resume`` the
    rows start as the file's, so always; with ``resume=False`` once the new rows cover the old file
    (until then it stays as it was). ``earlier`` None: an earlier file that could not be read,
    kept until the camera finished.
    """

    def __init__(self, path: Path, rows: dict, earlier: set | None):
        self.path, self.rows, self.earlier = path, rows, earlier
        self.dirty = False          # rows changed since the last write
        self.written = None         # called with the file's name after each write (_Provenance.record)
        self.writing = None         # and before it (_Provenance.before_write)

    def _write(self) -> None:
        from .io.atomic import write_jsonl_atomic

        if self.writing is not None:
            self.writing(self.path.name)
        try:
            write_jsonl_atomic(self.path, [_ordered(self.rows[f]) for f in sorted(self.rows)], sweep=True)
        except OSError as e:
            raise StereoObjBAError(f"{self.path}: cannot write ({e.strerror or e})") from None
        self.dirty = False
        if self.written is not None:
            self.written(self.path.name)

    def checkpoint(self) -> None:
        if self.dirty and self.rows and self.earlier is not None and self.earlier <= _row_keys(self.rows):
            self._write()

    def finish(self, read_any: bool) -> bool:
        """Write the camera's file; but a run that could read none of its images leaves a file it does
        not cover as it was (returns False then)."""
        if not read_any and self.earlier != set() and not (self.earlier is not None
                                                           and self.earlier <= _row_keys(self.rows)):
            return False
        self._write()
        return True


def _retarget(stream: _Stream, out: _Output, st: dict) -> None:
    """A static camera's earlier rows follow targets.json as it is now: a frame whose range moved to the other
    target is relabelled (its tags are the same image's), one outside every range is dropped (as its image is
    skipped); both counted in ``st`` ("retargeted", "dropped_outside_ranges")."""
    moved, gone = [], []
    for f in sorted(out.rows):
        t = _target_of(stream.ranges, f)
        if t is None:
            del out.rows[f]
            gone.append(f)
        elif out.rows[f].get("target") != t:
            out.rows[f]["target"] = t
            moved.append(f)
    if moved or gone:
        out.dirty = True
        if out.earlier:                     # dropped on purpose: not "less than there was"
            dropped = set(gone)
            out.earlier = {k for k in out.earlier if k[0] not in dropped}
    if moved:
        st["retargeted"] = moved
    if gone:
        st["dropped_outside_ranges"] = gone


def _run_stream(runner: _Runner, stream: _Stream, out: _Output, known_ids: dict, progress: bool,
                stamps: dict | None = None) -> dict:
    """Detect every pending image of a stream into ``out.rows`` (frame -> contract row); its summary.
    ``stamps``: image name -> [size, mtime_ns] when detected (_Provenance.images_of), updated here; a frame
    whose image's stamp changed since is detected again ("replaced")."""
    rows = out.rows
    stamps = {} if stamps is None else stamps
    st = {"images_read": 0, "already_done": 0, "skipped": stream.skipped, "duplicate_ids": [], "tags_found": 0,
          "unknown_ids": {}}
    views = {}
    todo = []
    if stream.name != "rig" and stream.ranges is not None:
        _retarget(stream, out, st)
        if out.earlier:     # from scratch: the earlier frames now outside every range go, as a resume drops them
            out.earlier = {k for k in out.earlier if _target_of(stream.ranges, k[0]) is not None}
    for src in stream.sources:
        key = src.view or "tags"
        done = {f for f, r in rows.items() if key in r}
        now = {f: _stamp(p) for f, p in src.files.items()}
        replaced = sorted(f for f in done & set(src.files)
                          if stamps.get(f"{src.rel}/{src.files[f].name}") not in (None, now[f]))
        for f in replaced:          # another image in its place: its earlier detections go, it is read again
            del rows[f][key]
            if not any(k in rows[f] for k in ("tags", "left", "right")):
                del rows[f]
            done.discard(f)
            if out.earlier:
                out.earlier.discard((f, "tags" if src.view is None else src.view))
                if f not in rows:
                    out.earlier.discard((f, None))
            out.dirty = True
        if replaced:
            st.setdefault("replaced", []).extend(f"{src.rel}/{src.files[f].name}" for f in replaced)
        src.stamps = now
        views[src.view] = {"source": src.rel, "images_read": 0, "already_done": 0}
        todo.append((src, *_tasks(stream, src, done, views[src.view])))
    bar = _Progress(stream.name, sum(n or 0 for *_, n in todo) or None, progress,
                    approx=any(src.video for src, *_ in todo))
    t0 = last_write = time.perf_counter()
    tried, first_error = {}, {}          # per view: images tried, the first that could not be read
    try:
        for src, tasks, _ in todo:
            for (f, view, target, name, stamp), dets, err in runner.run(tasks):
                tried[view] = tried.get(view, 0) + 1
                bar.update()
                if err is not None:
                    stream.skipped.append({"name": name, "reason": err})
                    first_error.setdefault(view, (name, err))
                    continue
                st["images_read"] += 1
                views[view]["images_read"] += 1
                if src.video is None and src.stamps.get(f) is not None:
                    stamps[name] = src.stamps[f]
                tags = _unique_tags(dets, name, st["duplicate_ids"])
                st["tags_found"] += len(tags)
                for t in tags:
                    if int(t) not in known_ids[target]:
                        st["unknown_ids"][t] = st["unknown_ids"].get(t, 0) + 1
                if view is None:
                    rows[f] = {"frame": f, "target": target, "tags": tags}
                else:
                    row = rows.setdefault(f, {"frame": f})
                    if stamp is not None and ("stamp" not in row or view == "left"):
                        row["stamp"] = float(stamp)
                    row[view] = tags
                out.dirty = True
                if time.perf_counter() - last_write > CHECKPOINT_S:
                    out.checkpoint()
                    last_write = time.perf_counter()
    except BaseException:
        bar.close()
        with suppress(StereoObjBAError):    # the first error is the one to report
            out.checkpoint()                # after an error or Ctrl-C: a re-run resumes from here
        raise
    bar.close()
    # a camera none of whose images could be read, now or by an earlier run (every image the wrong size for
    # scene.json, say): an error, not an empty file and exit 0. A resume that retries only images it could not
    # read before is not one.
    failed = [src for src in stream.sources if tried.get(src.view) and not views[src.view]["images_read"]
              and not views[src.view]["already_done"]]
    if failed:
        src = failed[0]
        name, err = first_error[src.view]
        after = "left as it was"
        if st["images_read"]:   # the rig's other view was read: kept for a resume, as after any error
            out.checkpoint()
            if not out.dirty:
                after = f"has the {'left' if src.view == 'right' else 'right'} views read, for a resume"
        raise StereoObjBAError(
            f"no image of camera {src.camera}{f' (rig {src.view})' if src.view else ''} could be read "
            f"({tried[src.view]} tried; the first, {name}: {err}); {out.path} {after}")
    if rows or stream.sources:
        if not out.finish(read_any=st["images_read"] > 0):
            st["kept_earlier"] = True
        elif out.earlier:       # a run from scratch (resume=False) drops the views it read no image for
            gone = sorted({f for f, _ in out.earlier - _row_keys(rows)})
            if gone:
                st["earlier_frames_dropped"] = gone
    dt = time.perf_counter() - t0
    st["already_done"] = sum(v["already_done"] for v in views.values())
    st["frames_listed"] = len(rows)
    st["images_per_s"] = round(st["images_read"] / dt, 2) if dt > 0 else 0.0     # the skipped ones not counted
    st["seconds"] = round(dt, 3)
    if stream.name == "rig":
        st["views"] = views
    else:
        st["source"] = views[None]["source"] if None in views else None
    return st


PROVENANCE = "detect.json"         # detections/detect.json: which detector made each detections file


class _Provenance:
    """detections/detect.json: per detections file, the detector, tag family and parameters its rows were
    detected with (``{"format": "stereobj-ba.detect/1", "files": {"rig.jsonl": {...}, ...}}``). A resume with
    other ones would mix two detectors' corners in one file (0.75 px median against 0.13 for OpenCV's rows
    resumed by the default): it is refused. A file it does not list (simulate's, an older detect's) is
    resumed, with a note. The entry is written after each write of its file, so it describes its rows. It
    also keeps each image file's (size, mtime_ns) when read (``images``): a resume detects an image again
    that another file of the same name replaced; and where each view's rows came from (``sources``: an image
    folder, or a video and its --fps): a resume from another source is refused (a static camera's rows have
    no stamp to tell a video's sampling by, and a rig's image frames and a video's samples number frames
    differently)."""

    def __init__(self, root: Path, config: dict, notes: list):
        self.path = root / "detections" / PROVENANCE
        self.config, self.files, self.images = config, {}, {}
        self.unknown = set()            # files resumed with rows of no record: they stay unlisted
        self.outputs: dict[str, _Output] = {}      # file name -> its output (for the views its rows list)
        self.now: dict[str, dict] = {}             # file name -> {view: this run's source (_Source.describe)}
        self.before: dict[str, dict] = {}          # file name -> {view: the recorded source} as read
        try:
            d = json.loads(self.path.read_text(encoding="utf-8")) if self.path.is_file() else {}
            self.files = {str(k): v for k, v in d.get("files", {}).items() if isinstance(v, dict)}
        except (OSError, ValueError, AttributeError):     # as if it listed nothing: each file of rows a note
            notes.append(f"{self.path}: unreadable, so which detector made the earlier detections is not known")

    def cover(self, out: "_Output", sources: list) -> None:
        """This run writes ``out`` from ``sources`` (its _Source list)."""
        name = out.path.name
        self.outputs[name] = out
        self.now[name] = {src.view or "tags": src.describe(self.path.parent.parent) for src in sources}
        self.before[name] = _recorded_sources(self.files.get(name))

    def _conflict(self, name: str, recorded: dict, views: set) -> tuple[str, dict, dict] | None:
        """The first (view, recorded source, this run's) of ``views`` whose sources differ."""
        for view, new in sorted(self.now.get(name, {}).items()):
            old = recorded.get(view)
            if view in views and old is not None and old != new:
                return view, old, new
        return None

    def check(self, out: "_Output", notes: list) -> None:
        """Before a resume adds rows to ``out``'s earlier ones: they must be this run's detector's, and from
        this run's sources (the same image folder, or the same video at the same --fps)."""
        if not out.rows:
            return
        self._check_sources(out, notes)
        made = self.files.get(out.path.name)
        if made is None:
            self.unknown.add(out.path.name)
            notes.append(f"{out.path}: no record of the detector its {len(out.rows)} frames were detected with "
                         f"(simulate's detections, or an older detect's): resumed with this run's, and left "
                         f"unrecorded (--no-resume detects it all with one detector, and records it)")
        elif not self._same(made):
            raise StereoObjBAError(
                f"{out.path}: its frames were detected with {_describe(made)} ({self.path}); this run's is "
                f"{_describe(self.config)}: a resume would mix the two in one file. Pass --no-resume to detect "
                f"every image again, or the options of the earlier run to resume it")

    def _check_sources(self, out: "_Output", notes: list) -> None:
        name = out.path.name
        views = {k for r in out.rows.values() for k in ("tags", "left", "right") if k in r}
        if name in self.files and "sources" not in self.files[name] and views & set(self.now.get(name, {})):
            notes.append(f"{out.path}: {self.path} does not say which images or video its frames came from (an "
                         f"older detect's record): resumed from this run's")
        c = self._conflict(name, self.before.get(name, {}), views)
        if c is None:
            return
        view, old, new = c
        what = "tags" if view == "tags" else f"{view} views"
        key = f"files.{name}.sources.{view}"
        if "video" in old and "video" in new and old["video"] == new["video"]:
            key += ".fps"
            tail = f"; resume with --fps {old['fps']:g}"
        else:
            key += ".video" if "video" in old and "video" in new else ""
            tail = f"; resume from {_source_text(old)}"
        raise SceneFormatError(str(self.path), f"{out.path}: its {what} were detected from {_source_text(old)}, "
                               f"this run reads {_source_text(new)}: a resume would mix the two samplings in one "
                               f"file{tail}, or pass --no-resume to detect every frame again", key=key)

    def _same(self, made: dict) -> bool:
        """Whether a file's record names this run's detector, family and parameters (its image stamps and
        sources aside)."""
        return {k: v for k, v in made.items() if k not in ("images", "sources")} == self.config

    def images_of(self, name: str) -> dict:
        """image name -> [size, mtime_ns] of the images detected into file ``name`` (kept up to date)."""
        if name not in self.images:
            self.images[name] = dict((self.files.get(name) or {}).get("images") or {})
        return self.images[name]

    def before_write(self, name: str) -> None:
        """Before file ``name`` is written with this run's rows: a record of another detector goes first, so a
        failed or interrupted run between the two writes leaves no record (a note), never a wrong one."""
        made = self.files.get(name)
        if made is not None and (not self._same(made) or
                                 self._conflict(name, _recorded_sources(made), {"tags", "left", "right"})):
            del self.files[name]
            self._save()

    def record(self, name: str) -> None:
        if name in self.unknown:        # its rows are partly of a detector not known: no record to give
            return
        entry = {**self.config, "images": self.images_of(name)}
        out = self.outputs.get(name)
        if out is not None:         # each view the rows list: this run's source, else the one recorded before
            now, before = self.now.get(name, {}), self.before.get(name, {})
            views = {k for r in out.rows.values() for k in ("tags", "left", "right") if k in r}
            sources = {v: now.get(v) or before.get(v) for v in sorted(views) if now.get(v) or before.get(v)}
            if sources:
                entry["sources"] = sources
        self.files[name] = entry
        self._save()

    def _save(self) -> None:
        from .io.atomic import write_json_atomic
        try:
            write_json_atomic(self.path, {"format": "stereobj-ba.detect/1", "files": self.files})
        except OSError as e:
            raise StereoObjBAError(f"{self.path}: cannot write ({e.strerror or e})") from None


def _stamp(path) -> list | None:
    """An image file's [size, mtime_ns]: what tells it from another file put in its place."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def _recorded_sources(made) -> dict:
    """{view: source} of a detect.json file entry (none, or not an object: {})."""
    sources = made.get("sources") if isinstance(made, dict) else None
    return {str(k): v for k, v in sources.items() if isinstance(v, dict)} if isinstance(sources, dict) else {}


def _source_text(d: dict) -> str:
    """A recorded source (_Source.describe) in words."""
    if "video" in d:
        fps = d.get("fps")
        return f"the video {d.get('video')} at --fps {fps:g}" if isinstance(fps, (int, float)) else \
            f"the video {d.get('video')}"
    return f"the images of {d.get('images')}/"


def _describe(config: dict) -> str:
    p = config.get("params") or {}
    return f"detector {config.get('detector')!r}" + (f" and {json.dumps(p, sort_keys=True)}" if p else " (defaults)")


def _check_detections_folder(root: Path) -> None:
    folder = root / "detections"
    if folder.exists() and not folder.is_dir():
        raise SceneFormatError(str(folder), "not a directory (detect writes detections/<camera>.jsonl)")
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not os.access(probe, os.W_OK | os.X_OK):
        raise SceneFormatError(str(probe), "not writable (detect writes detections/ there)")


def _outputs(root: Path, streams: list[_Stream], resume: bool, load_rig, load_static) -> list[_Output]:
    """Each stream's detections file, its earlier rows read (and checked) before any detection."""
    _check_detections_folder(root)
    folder = root / "detections"
    outs = []
    for stream in streams:
        path = folder / ("rig.jsonl" if stream.name == "rig" else f"{stream.name}.jsonl")
        loader = load_rig if stream.name == "rig" else partial(load_static, camera=stream.name)
        if not path.exists() and not path.is_symlink():
            outs.append(_Output(path, {}, set()))
        elif not path.is_file():
            raise SceneFormatError(str(path), "not a regular file")
        elif resume:
            rows = _read_rows(path, loader)
            outs.append(_Output(path, rows, _row_keys(rows)))
        else:           # redone from scratch; the earlier file only decides when it may be replaced
            try:
                earlier = _row_keys(_read_rows(path, loader))
            except (StereoObjBAError, ValueError, KeyError, TypeError):
                earlier = None
            outs.append(_Output(path, {}, earlier))
    return outs


def detect_scene(scene_dir, *, detector: str = DEFAULT, workers: int | None = None,
                 videos: dict[str, tuple[str, float]] | None = None, progress: bool = True, resume: bool = True,
                 params: dict | None = None, recipe="default") -> dict:
    """Detect the tags of a scene's images (and videos) and write detections/ (atomically, per camera).

    Args:
        scene_dir: the scene directory (scene.json, images/ as docs/scene-format.md says).
        detector: "hybrid", "apriltag3" or "opencv"; ``params`` go to :func:`detect_tags`.
        workers: processes (default: every core); 1 runs in this process. Worker processes are
            spawned, so a script calling this needs the ``if __name__ == "__main__":`` guard.
        videos: {"left" | "right" | rig or static camera name: (path, fps)}, or a list of
            (camera, (path, fps)) pairs (two for one camera: an error); the video replaces
            that camera's image folder; frames are sampled at ``fps`` and numbered 0, 1, ... in
            sampling order (a rig frame's ``stamp`` is its left video time). A static camera's
            video still needs images/<camera>/targets.json. A resume from another source than
            the earlier run's (its images or another video, another fps; detect.json's ``sources``)
            is refused. The rig's two videos take one fps, and if their own frame rates differ, at
            most the lower one: above a video's rate its frames are taken one by one, numbered by
            frame, not by time. Every video is opened and its first frame decoded before any
            detection.
        progress: a progress bar on stderr (images, images/s, ETA).
        resume: keep the frames the existing detections/*.jsonl already list and skip their
            images (a rig view counts as done when its key is in the frame's line); False redoes
            every camera that has images.

    Every check of the input (scene.json, targets.json, the videos, the existing detections
    files) runs before any detection or write. A camera's file is rewritten atomically when its
    detection finished; before that (every ``CHECKPOINT_S`` s, and after an error or Ctrl-C) only
    if it then lists at least every view the file listed before the run, so a failed run, with
    ``resume=False`` too, never leaves less than there was.

    Every frame whose image was read is listed, even without tags; an id seen twice in one
    image is left out of it (``duplicate_ids``); ids scene.json does not list are written and
    counted (``unknown_ids``). Undecodable, missing, wrongly named or wrongly sized images and
    static frames outside targets.json's ranges are reported in ``skipped`` and left out; but a
    camera none of whose images could be read (and none was before) is an error, its file left
    as it was (``images_per_s`` counts the images read).

    Returns:
        summary: {"detector", "workers", "seconds", "cameras": {static camera or "rig":
        {"images_read", "already_done", "skipped": [{"name", "reason"}], "duplicate_ids",
        "unknown_ids", "tags_found", "frames_listed", "images_per_s", "seconds", "source" or
        "views", ("valid_frames" for the rig), "kept_earlier" (true if none of its images could be
        read and its earlier file, which the run did not cover, was left as it was), "earlier_frames_dropped"
        (with ``resume=False``: frames the earlier file listed a view of that this run read no image
        for, so the rewritten file no longer lists that view or frame), "retargeted" / "dropped_outside_ranges"
        (a static camera's earlier frames relabelled, or dropped, because targets.json changed)}}, "rig_frames",
        "rig_valid_frames", "written",
        "notes", "valid_rule"}. ``rig_valid_frames`` counts the frames of detections/rig.jsonl (when this
        run covered the rig) passing ``recipe``'s rule (a name, path or GraphRecipe; the default's: >= 2
        markers or >= 8 marker corners over both views, ids of scene.json's markers only), which
        ``valid_rule`` states.

    Raises:
        SceneFormatError: a missing or broken targets.json, scene.json or existing detections file
            (with ``resume``), a video that cannot be opened or read or is not its camera's size, a
            resume from another source (detect.json's key named).
        StereoObjBAError: a bad ``videos`` argument; detections/ cannot be written; no image of a
            camera could be read.

    Example:
        >>> s = detect_scene("data_samples/rendered", workers=2)       # doctest: +SKIP
        >>> s["cameras"]["rig"]["images_per_s"], s["rig_valid_frames"]   # doctest: +SKIP
        (29.9, 20)
    """
    from .io.scene_io import load_scene_spec

    t_start = time.perf_counter()
    root = Path(scene_dir)
    if not root.is_dir():                  # as load_scene says it
        raise SceneFormatError(str(root), "not a scene directory")
    spec = load_scene_spec(root / "scene.json")
    if spec.tag_family not in FAMILIES:
        raise SceneFormatError(str(root / "scene.json"), f"detect knows the families {', '.join(FAMILIES)}, "
                               f"not {spec.tag_family!r}", key="tag_family")
    params = dict(params or {})
    _split_params(detector, params)          # an unknown detector or parameter fails before any work
    from .recipe import load_recipe
    recipe = load_recipe(recipe)             # a bad recipe too
    notes: list[str] = []
    # every check that can fail on the user's input runs here, before any detection or write
    streams = _plan(root, spec, _normalise_videos(videos, spec), notes)
    for stream in streams:
        for src in stream.sources:
            if src.video is not None:
                cam = stream.name if src.view is None else getattr(spec.rig, src.view)
                src.video_count, src.video_native_fps = _check_video(*src.video, cam, src.size)
    _check_rig_rates(streams)
    _check_detections_folder(root)
    made = not os.path.lexists(root / "detections")
    try:
        return _detect_locked(root, spec, streams, detector, workers, progress, resume, params, recipe, notes, t_start)
    finally:
        if made:         # a run that made detections/ and wrote nothing there (refused, interrupted): no trace
            with suppress(OSError):
                (root / "detections").rmdir()     # only if empty


def _no_tags_note(root: Path, spec, streams, n_read: int) -> str | None:
    """The note when no detections file of the scene holds a tag (earlier rows included) after a run that
    read images: the family scene.json names, or another one found in a few of the images listed (AprilTag 3
    reads every family this module knows). None if some file holds a tag."""
    from .io.scene_io import load_rig_detections, load_static_detections
    listed = {}                                    # stream name -> frames its detections file lists
    for name in list(spec.static_cameras) + ["rig"]:
        path = root / "detections" / f"{name}.jsonl"
        if not path.exists():
            continue
        det = (load_rig_detections if name == "rig" else load_static_detections)(path)
        if len(det.tag):
            return None
        listed[name] = set(det.frame_numbers.tolist())
    files = []
    for st in streams:
        for src in st.sources:
            files += [src.files[f] for f in sorted(set(src.files) & listed.get(st.name, set()))[:2]]
    files = files[:4]
    others, hit, checked = {}, {}, 0
    for p in files:
        try:
            grey = _decode_grey(np.fromfile(p, np.uint8))
        except (OSError, ValueError, cv2.error):   # (detect skipped it too: a header past OpenCV's pixel limit)
            grey = None
        if grey is None:
            continue
        checked += 1
        for fam in FAMILIES:
            if fam != spec.tag_family:
                # exact codes only: a small family's decoder reads other families' bits as its own with
                # corrected errors (tag16h5 found 30 such in a board image of 36h11 tags, none exact)
                n = sum(t.hamming == 0 for t in detect_tags(grey, fam, detector="apriltag3"))
                others[fam] = others.get(fam, 0) + n
                hit[fam] = hit.get(fam, 0) + (n > 0)
    found = [f"{others[f]} {f} tags in {hit[f]} of the {checked} images checked" for f in others if others[f]]
    return (f"no {spec.tag_family} tag in any detections file ({n_read} images read now): "
            + (f"{' and '.join(found)}; is scene.json's tag_family right?" if found
               else "is scene.json's tag_family right, and do the images show the board and markers?"))


def _detect_locked(root, spec, streams, detector, workers, progress, resume, params, recipe, notes, t_start):
    """detect_scene's work under the scene directory's lock: one detect per scene at a time (two would each
    rewrite the files from the rows they read, the last dropping the other's frames), and no `simulate
    --overwrite` of the scene meanwhile (it holds the same lock); a second one is refused at once."""
    from .io.atomic import dir_lock
    from .io.scene_io import load_rig_detections, load_static_detections
    with dir_lock(root, wait_s=0, doing="detecting tags in it"):
        outputs = _outputs(root, streams, resume, load_rig_detections, load_static_detections)
        prov = _Provenance(root, {"detector": detector, "family": spec.tag_family,
                                  "params": json.loads(json.dumps(params or {}, sort_keys=True))}, notes)
        for stream, out in zip(streams, outputs):
            _check_resume_stamps(stream, out)
            prov.cover(out, stream.sources)
            prov.check(out, notes)
            out.written, out.writing = prov.record, prov.before_write
            if not resume:              # every image read again: the earlier stamps go with the earlier rows
                prov.images[out.path.name] = {}
        if workers is None:
            workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = max(1, int(workers))
        summary = {"detector": detector, "workers": workers, "cameras": {}, "written": [], "notes": notes}
        known_ids = {"board": set(spec.board), "markers": set(spec.markers), "rig": set(spec.markers)}

        runner = _Runner(workers, (detector, spec.tag_family, params))
        ok = False
        try:
            for stream, out in zip(streams, outputs):
                summary["cameras"][stream.name] = _run_stream(runner, stream, out, known_ids, progress,
                                                              prov.images_of(out.path.name))
                if out.path.exists():
                    summary["written"].append(str(out.path))
            ok = True
        finally:
            runner.close(ok)

        # the valid-frame rule on the rig file as written, read back through the contract's loader (only when this
        # run covered the rig: a rig.jsonl it did not touch is not its business)
        rig_path = root / "detections" / "rig.jsonl"
        if "rig" in summary["cameras"] and rig_path.exists():
            from .measurements import valid_rig_frames
            from .scene import Annotations, Scene

            rig = load_rig_detections(rig_path)
            valid, _ = valid_rig_frames(Scene(root, spec, {}, rig, Annotations.empty()), recipe,
                                        np.isin(rig.tag, list(spec.markers)))
            v = recipe.valid_frames
            summary["valid_rule"] = f">= {v.min_markers} markers or >= {v.min_corners} marker corners"
            summary["rig_frames"] = len(np.unique(np.concatenate([rig.frame_numbers, rig.frame])))
            summary["rig_valid_frames"] = len(valid)
            summary["cameras"]["rig"]["valid_frames"] = len(valid)
        cams = summary["cameras"].values()
        n_read = sum(c.get("images_read", 0) for c in cams)
        if n_read and not any(c.get("tags_found", 0) for c in cams):
            note = _no_tags_note(root, spec, streams, n_read)
            if note:
                notes.append(note)
    summary["seconds"] = round(time.perf_counter() - t_start, 3)
    return summary
