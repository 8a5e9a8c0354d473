"""Benchmark of the tag detectors (stereobj_ba.detect): recall, corner accuracy, throughput.

Prints these tables:
1. the 26 real photographs of ../shared/realdata/dt-apriltags (skipped when absent): tags found
   by OpenCV with its default parameters, OpenCV tuned (our "opencv"), AprilTag 3 at
   quad_decimate=1 and the hybrid default, and each one's median corner disagreement with
   AprilTag 3 (in the contract's pixel convention, and against the library's raw output, whose
   pixel origin is half a pixel off); then ("degraded") the same photographs degraded 15 ways
   (DEGRADE: smaller, larger, blurred and motion-blurred in linear light, noisier, JPEG, darker,
   washed out, re-toned, unevenly lit): tags found by the default and by AprilTag 3 on each, and
   corner distances from AprilTag 3 on the clean photograph;
2. synthetic 1280x720 renders with clutter, a "mixed" set (tags 11-80 px, blur 0-1 px), a
   "small" one (9-25 px, blur 0-1.3 px) and a "motion" one (20-50 px, 4-7 px motion blur):
   recall by tag size, false positives, median and 90th-percentile corner error against the
   exact corners, time per image; and false positives on tag-free clutter;
3. throughput (images/s) at 1280x720 with --workers processes: the detector alone (images in
   memory) and the whole `detect_scene` (PNG decoding and jsonl writing included);
5. with --scan DIR (a rendered scene): `detect_scene` on DIR's rig images repeated --repeat times
   (default 4: 1,200 images for bench/out/frontend/1_pixels), default vs --thorough vs AprilTag 3;
4. with --rendered DIR (a scene rendered elsewhere, with DIR/images/truth_corners.json
   {"<camera>/<frame>": {"<tag id>": [[u, v] x4]}}, camera a static camera or "rig/left",
   "rig/right"): recall of tags with shortest side >= 20 px and median corner error vs truth.

Example:
    python bench/bench_detect.py                       # everything, ~2-3 minutes on 2 cores
    python bench/bench_detect.py --quick --rendered data_samples/rendered
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from stereobj_ba import detect as D

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata" / "dt-apriltags"


# --------------------------------------------------------------------------- helpers
def opencv_default(img) -> list:
    """OpenCV's ArucoDetector with its own default parameters (no corner refinement)."""
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11),
                                  cv2.aruco.DetectorParameters())
    corners, ids, _ = det.detectMarkers(img)
    return [] if ids is None else [D.TagDetection(int(i), c.reshape(4, 2), "opencv") for c, i in zip(corners, ids.ravel())]


def apriltag3_subpix(img) -> list:
    """AprilTag 3 corners refined by cv2.cornerSubPix with a window of half a cell (the rejected design)."""
    out = []
    for t in D.detect_tags(img, detector="apriltag3"):
        w = max(1, round(0.5 * t.shortest_side_px / 8))
        c = cv2.cornerSubPix(img, t.corners.astype(np.float32).reshape(-1, 1, 2).copy(), (w, w), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        out.append(D.TagDetection(t.id, c.reshape(4, 2), "apriltag3+subpix"))
    return out


def backend(name, **kw):
    return lambda img: D.detect_tags(img, detector=name, **kw)


MAIN = {
    "opencv-default": opencv_default,
    "opencv-tuned": backend("opencv"),
    "apriltag3": backend("apriltag3"),
    "hybrid (default)": backend("hybrid"),
}
EXTRA = {
    "apriltag3 qd=1.5": backend("apriltag3", quad_decimate=1.5),
    "apriltag3 qd=2": backend("apriltag3", quad_decimate=2.0),
    "apriltag3+cornerSubPix": apriltag3_subpix,
    "hybrid keep_unverified": backend("hybrid", keep_unverified=True),
    "hybrid --thorough": backend("hybrid", full_image_quad_decimate=1.0),
    "hybrid rejected <= 48 px": backend("hybrid", rejected_max_side_px=48.0),
}


def match(dets, tid, corners, side) -> D.TagDetection | None:
    """The detection of ``tid`` whose centre is nearest the true one (within half a side)."""
    ctr = np.mean(corners, axis=0)
    c = [d for d in dets if d.id == tid and np.linalg.norm(d.center - ctr) < side / 2]
    return min(c, key=lambda d: np.linalg.norm(d.center - ctr)) if c else None


def corner_err(a, b) -> np.ndarray:
    return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1)


def med(x) -> float:
    return float(np.median(np.concatenate(x))) if len(x) else float("nan")


def clutter(shape, rng) -> np.ndarray:
    """A smooth random grey background with dark and light rectangles and lines (false candidates)."""
    h, w = shape
    bg = cv2.resize(rng.uniform(60, 200, (h // 40 + 2, w // 40 + 2)).astype(np.float32), (w, h),
                    interpolation=cv2.INTER_CUBIC)
    for _ in range(40):
        x, y = (int(v) for v in rng.integers(0, (w, h)))
        a, b = (int(v) for v in rng.integers(5, 80, 2))
        col = float(rng.uniform(10, 60) if rng.random() < 0.5 else rng.uniform(190, 250))
        if rng.random() < 0.5:
            cv2.rectangle(bg, (x, y), (x + a, y + b), col, -1)
        else:
            cv2.line(bg, (x, y), (x + 3 * a, y + b), col, int(rng.integers(1, 4)))
    return bg


def motion_blur(img: np.ndarray, length: float, angle: float) -> np.ndarray:
    """A straight motion blur of ``length`` px at ``angle`` (rad), in linear light (as the sensor integrates)."""
    n = int(np.ceil(length)) | 1
    k = np.zeros((n, n), np.float32)
    c, d = (n - 1) / 2, (length - 1) / 2
    p0 = (round((c - d * np.cos(angle)) * 16), round((c - d * np.sin(angle)) * 16))
    p1 = (round((c + d * np.cos(angle)) * 16), round((c + d * np.sin(angle)) * 16))
    cv2.line(k, p0, p1, 1.0, 1, cv2.LINE_AA, shift=4)
    k /= k.sum()
    return _linear(lambda lin: cv2.filter2D(lin, -1, k, borderType=cv2.BORDER_REPLICATE))(img)


def synthetic(rng, shape=(720, 1280), n=12, sides=(11.0, 80.0), blur=(0.0, 1.0), noise=(1.0, 4.0), motion=None):
    """(image, [(id, true corners (4, 2), side px)]): tags of log-uniform size, random pose, no overlap;
    with ``motion`` (min, max px), a motion blur of that length in a random direction."""
    h, w = shape
    tags, placed = [], []
    for tid in rng.choice(60, n, replace=False):
        side = float(np.exp(rng.uniform(*np.log(sides))))
        for _ in range(50):
            ctr = rng.uniform([side + 10, side + 10], [w - side - 10, h - side - 10])
            if all(np.hypot(*(ctr - c)) > 0.9 * (side + s) for c, s in placed):
                break
        else:
            continue
        placed.append((ctr, side))
        H = D.square_homography(ctr, side, rng.uniform(0, 2 * np.pi), tilt=rng.uniform(-0.25, 0.25, 2),
                                shear=rng.uniform(-0.15, 0.15))
        tags.append((int(tid), H, side))
    img = D.render_tags(shape, [(t, H) for t, H, _ in tags], background=clutter(shape, rng),
                        black=float(rng.uniform(15, 70)), white=float(rng.uniform(170, 245)),
                        blur_px=float(rng.uniform(*blur)), noise_std=float(rng.uniform(*noise)), rng=rng)
    if motion is not None:
        img = motion_blur(img, float(rng.uniform(*motion)), float(rng.uniform(0, np.pi)))
    return img, [(t, D.homography_corners(H), s) for t, H, s in tags]


# --------------------------------------------------------------------------- 1. real photographs
def real_photographs(section: str) -> tuple[list, list] | None:
    """(files, grey images) of the real photographs, or None (and a 'skipped' line) when they are absent."""
    files = sorted(REALDATA.glob("*.png"))
    if not files:
        print(f"\n[{section}] skipped: {REALDATA} not found")
        return None
    return files, [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]


def bench_real(out: dict) -> None:
    got = real_photographs("real photographs")
    if got is None:
        return
    files, imgs = got
    ref = [D.detect_tags(im, detector="apriltag3") for im in imgs]
    print(f"\n[real photographs] {len(files)} images of {REALDATA} (tag36h11, 11-100 px)")
    print(f"{'detector':<26}{'tags':>6}{'missed vs AT3':>15}{'extra':>7}{'median px vs AT3':>18}{'vs AT3 raw':>12}"
          f"{'ms/img':>8}")
    res = {}
    for name, fn in {**MAIN, "apriltag3+cornerSubPix": apriltag3_subpix,
                     "hybrid rejected <= 48 px": EXTRA["hybrid rejected <= 48 px"]}.items():
        t0 = time.perf_counter()
        dets = [fn(im) for im in imgs]
        ms = 1e3 * (time.perf_counter() - t0) / len(imgs)
        e, e_raw, missed, extra = [], [], 0, 0
        for r, d in zip(ref, dets):
            for t in r:
                m = match(d, t.id, t.corners, t.longest_side_px)
                if m is None:
                    missed += 1
                    continue
                e.append(corner_err(m.corners, t.corners))
                e_raw.append(corner_err(m.corners, t.corners + D._APRILTAG_PIXEL_OFFSET))
            extra += sum(match(r, x.id, x.corners, x.longest_side_px) is None for x in d)
        n = sum(len(d) for d in dets)
        res[name] = {"tags": n, "missed_vs_apriltag3": missed, "extra": extra, "median_px_vs_apriltag3": med(e),
                     "median_px_vs_apriltag3_raw": med(e_raw), "ms_per_image": ms}
        print(f"{name:<26}{n:>6}{missed:>15}{extra:>7}{med(e):>18.3f}{med(e_raw):>12.3f}{ms:>8.1f}")
    print("(AT3 = AprilTag 3, pupil-apriltags, quad_decimate=1, in the contract's pixel convention; "
          "'raw' = the library's own output, +0.5 px)")
    out["real"] = res


def _linear(fn):
    """Apply fn in linear light: decode sRGB, fn, encode (optics blur and pixels average photons, not grey
    levels; the default detector's corner fit assumes that, see detect._refine_in_linear_light)."""
    def f(im):
        lin = D._srgb_decode(im.astype(np.float64) / 255.0).astype(np.float32)
        return np.clip(255.0 * D._srgb_encode(np.clip(fn(lin), 0, 1)) + 0.5, 0, 255).astype(np.uint8)
    return f


def _scaled(s):
    """Resize by s in linear light (area averaging down, linear up): a lower or higher resolution camera; with
    the map of contract pixel coordinates (pixel centres at integers)."""
    def f(im):
        h, w = im.shape
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        return cv2.resize(im, (round(w * s), round(h * s)), interpolation=interp)
    return _linear(f), lambda c: s * c + (s - 1) / 2


def _same_geometry(fn):
    return fn, lambda c: c


def _blur(sigma):
    return _linear(lambda im: cv2.GaussianBlur(im, (0, 0), sigma))


def _motion(n):
    k = np.zeros((n, n), np.float32)
    k[n // 2] = 1.0 / n
    return _linear(lambda im: cv2.filter2D(im, -1, k, borderType=cv2.BORDER_REPLICATE))


def _jpeg(q):
    return lambda im: cv2.imdecode(cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, q])[1], cv2.IMREAD_GRAYSCALE)


def _noise(sigma):
    def f(im):
        rng = np.random.default_rng([7, *im.shape])
        return np.clip(im + rng.normal(0, sigma, im.shape), 0, 255).astype(np.uint8)
    return f


def _tone(fn):
    """A change of exposure or tone curve, on encoded grey levels in [0, 1]."""
    return lambda im: np.clip(fn(im.astype(np.float64) / 255.0) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _falloff(im):
    h, w = im.shape
    g = np.linspace(0.3, 1.0, w)[None, :] * np.linspace(1.0, 0.6, h)[:, None]
    return _linear(lambda lin: lin * g.astype(np.float32))(im)


# Degradations of the real photographs: conditions the detector's parameters were not chosen on (they were
# chosen on these photographs as taken and on renders). Each also maps the clean photograph's corners.
DEGRADE = {
    "as taken": _same_geometry(lambda im: im),
    "scaled 0.75": _scaled(0.75),
    "scaled 0.6": _scaled(0.6),
    "scaled 1.5": _scaled(1.5),
    "Gaussian blur 1 px": _same_geometry(_blur(1.0)),
    "Gaussian blur 2 px": _same_geometry(_blur(2.0)),
    "motion blur 7 px": _same_geometry(_motion(7)),
    "noise 6 grey levels": _same_geometry(_noise(6.0)),
    "noise 12 grey levels": _same_geometry(_noise(12.0)),
    "JPEG quality 30": _same_geometry(_jpeg(30)),
    "dark (x0.25)": _same_geometry(_tone(lambda x: 0.25 * x)),
    "washed out (0.5 + 0.4x)": _same_geometry(_tone(lambda x: 0.5 + 0.4 * x)),
    "gamma 0.5": _same_geometry(_tone(np.sqrt)),
    "light falloff (1.0 to 0.18)": _same_geometry(_falloff),
    "blur 1 px, noise 6, JPEG 50": _same_geometry(lambda im: _jpeg(50)(_noise(6.0)(_blur(1.0)(im)))),
}


def bench_real_degraded(out: dict) -> None:
    """The real photographs degraded (DEGRADE): tags found by the default vs AprilTag 3 (quad_decimate=1),
    their corner disagreement on the same image, and each one's corner distance from AprilTag 3 on the clean
    photograph (mapped through the resize)."""
    got = real_photographs("real photographs, degraded")
    if got is None:
        return
    files, imgs = got
    clean = [D.detect_tags(im, detector="apriltag3") for im in imgs]
    print(f"\n[real photographs, degraded] the {len(files)} photographs, each degradation applied to all "
          f"({sum(map(len, clean))} tags found by AprilTag 3 in the clean ones)")
    print(f"{'degradation':<30}{'AT3':>5}{'default':>8}{'missed':>7}{'extra':>6}{'px vs AT3':>10}"
          f"{'AT3 vs clean':>13}{'default vs clean':>17}")
    res = {}
    for name, (fn, cmap) in DEGRADE.items():
        at3_n = dflt_n = missed = extra = 0
        e, e_at3, e_dflt = [], [], []
        for im, c0 in zip(imgs, clean):
            d_im = fn(im)
            r = D.detect_tags(d_im, detector="apriltag3")
            d = D.detect_tags(d_im)
            at3_n, dflt_n = at3_n + len(r), dflt_n + len(d)
            for t in r:
                m = match(d, t.id, t.corners, t.longest_side_px)
                if m is None:
                    missed += 1
                else:
                    e.append(corner_err(m.corners, t.corners))
            extra += sum(match(r, x.id, x.corners, x.longest_side_px) is None for x in d)
            for t in c0:
                ref = cmap(t.corners)
                side = float(np.min(np.linalg.norm(ref - np.roll(ref, 1, axis=0), axis=1)))
                for dets, acc in ((r, e_at3), (d, e_dflt)):
                    m = match(dets, t.id, ref, side)
                    if m is not None:
                        acc.append(corner_err(m.corners, ref))
        res[name] = {"apriltag3": at3_n, "default": dflt_n, "missed_vs_apriltag3": missed, "extra": extra,
                     "median_px_vs_apriltag3": med(e), "apriltag3_median_px_vs_clean": med(e_at3),
                     "default_median_px_vs_clean": med(e_dflt)}
        print(f"{name:<30}{at3_n:>5}{dflt_n:>8}{missed:>7}{extra:>6}{med(e):>10.3f}{med(e_at3):>13.3f}"
              f"{med(e_dflt):>17.3f}")
    print("(missed / extra: tags AprilTag 3 found on the degraded image that the default did not, and the "
          "reverse; 'vs clean': median corner distance from AprilTag 3's corners on the clean photograph)")
    out["real_degraded"] = res


# --------------------------------------------------------------------------- 2. synthetic accuracy
BINS = ((0, 15), (15, 20), (20, 30), (30, 50), (50, 1000))


SETS = {
    "mixed": {"n": 12, "sides": (11.0, 80.0), "blur": (0.0, 1.0)},      # 1280x720, tags 11-80 px
    "small": {"n": 20, "sides": (9.0, 25.0), "blur": (0.0, 1.3)},       # 1280x720, tags 9-25 px, more blur
    # a hand-held camera's motion blur, 4-7 px (at 15 fps and 1/60 s exposure, a 1 m/s sweep at 1 m)
    "motion": {"n": 12, "sides": (20.0, 50.0), "blur": (0.3, 0.6), "motion": (4.0, 7.0)},
}


def bench_synthetic(out: dict, name: str, n_images: int, seed: int = 42) -> None:
    rng = np.random.default_rng(seed)
    kw = SETS[name]
    data = [synthetic(rng, **kw) for _ in range(n_images)]
    n_tags = sum(len(t) for _, t in data)
    print(f"\n[synthetic, {name}] {n_images} renders 1280x720, {n_tags} tags {kw['sides'][0]:.0f}-{kw['sides'][1]:.0f} px, "
          f"clutter, blur {kw['blur'][0]}-{kw['blur'][1]} px, noise 1-4 grey levels"
          + (f", motion blur {kw['motion'][0]:.0f}-{kw['motion'][1]:.0f} px" if "motion" in kw else ""))
    head = "".join(f"{f'{a}-{b}px' if b < 1000 else f'>={a}px':>10}" for a, b in BINS)
    print(f"{'detector':<26}{head}{'all':>9}{'fp':>5}{'med px':>8}{'p90 px':>8}{'ms/img':>8}")
    res = {}
    cv2.setNumThreads(1)
    for det, fn in {**MAIN, **EXTRA}.items():
        t0 = time.perf_counter()
        dets = [fn(im) for im, _ in data]
        ms = 1e3 * (time.perf_counter() - t0) / len(data)
        found = {b: [0, 0] for b in BINS}
        errs, fp = [], 0
        for (_, truth), d in zip(data, dets):
            used = set()
            for tid, c, side in truth:
                b = next(b for b in BINS if b[0] <= side < b[1])
                found[b][1] += 1
                m = match(d, tid, c, side)
                if m is not None:
                    found[b][0] += 1
                    used.add(id(m))
                    errs.append(corner_err(m.corners, c))
            fp += sum(id(x) not in used for x in d)
        e = np.concatenate(errs)
        cells = "".join(f"{f'{v[0]}/{v[1]}':>10}" if v[1] else f"{'-':>10}" for v in found.values())
        n_found = sum(v[0] for v in found.values())
        print(f"{det:<26}{cells}{n_found:>9}{fp:>5}{np.median(e):>8.3f}{np.percentile(e, 90):>8.3f}{ms:>8.1f}")
        res[det] = {"recall": {f"{a}-{b}": v for (a, b), v in found.items()}, "found": n_found, "tags": n_tags,
                    "false_positives": fp, "median_px": float(np.median(e)), "p90_px": float(np.percentile(e, 90)),
                    "ms_per_image": ms}
    cv2.setNumThreads(-1)
    print("(recall found/total by tag side; one thread each; fp = detections matching no tag of the render)")
    out[f"synthetic_{name}"] = res


def bench_clutter(out: dict, n_images: int, seed: int = 99) -> None:
    """False positives on clutter without any tag."""
    rng = np.random.default_rng(seed)
    bgs = [np.clip(clutter((720, 1280), rng) + rng.normal(0, 3, (720, 1280)), 0, 255).astype(np.uint8)
           for _ in range(n_images)]
    print(f"\n[clutter] false positives on {n_images} tag-free 1280x720 clutter images")
    res = {}
    for det, fn in {**MAIN, "hybrid keep_unverified": EXTRA["hybrid keep_unverified"],
                    "opencv errorCorrection 1.0": backend("opencv", errorCorrectionRate=1.0)}.items():
        res[det] = sum(len(fn(b)) for b in bgs)
        print(f"  {det:<28}{res[det]:>4}")
    out["clutter_false_positives"] = res


# --------------------------------------------------------------------------- 3. throughput
_IMGS: list = []


def _init_throughput(imgs):
    cv2.setNumThreads(1)
    _IMGS[:] = imgs


def _detect_index(args):
    i, det = args
    return len(D.detect_tags(_IMGS[i % len(_IMGS)], detector=det))


def _pid(_):
    time.sleep(0.05)
    return __import__("os").getpid()


def _warm_up(pool, workers):
    """Return once every worker has started (spawned, imported, initialised) and detected once."""
    seen = set()
    while len(seen) < workers:
        seen.update(pool.map(_pid, range(2 * workers), chunksize=1))
    pool.map(_detect_index, [(i, "hybrid") for i in range(2 * workers)], chunksize=1)


def bench_throughput(out: dict, workers: int, n_images: int) -> None:
    print(f"\n[throughput] 1280x720 with {workers} worker processes: synthetic (tags 15-80 px, blur, noise, clutter) "
          "and 2x2 mosaics of the real photographs")
    res = {}
    rng = np.random.default_rng(7)
    sets = {"synthetic": [synthetic(rng, sides=(15.0, 80.0))[0] for _ in range(16)]}
    photos = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in sorted(REALDATA.glob("test_image_multiple_*.png"))]
    if len(photos) >= 4:   # 2 x 2 mosaics of the 640x480 real photographs, cropped to 1280x720
        sets["real mosaics"] = [np.vstack([np.hstack([photos[(i + k) % len(photos)] for k in (0, 1)]),
                                           np.hstack([photos[(i + k) % len(photos)] for k in (2, 3)])])[:720]
                                for i in range(len(photos))]
    for label, imgs in sets.items():
        with multiprocessing.get_context("spawn").Pool(workers, _init_throughput, (imgs,)) as pool:
            _warm_up(pool, workers)
            for det in ("apriltag3", "opencv", "hybrid"):
                t0 = time.perf_counter()
                pool.map(_detect_index, [(i, det) for i in range(n_images)], chunksize=1)
                rate = n_images / (time.perf_counter() - t0)
                res[f"{label} {det}"] = rate
                print(f"  detect_tags {det:<10} {rate:6.1f} images/s ({label}, images in memory)")
    # the whole pipeline on PNG files: decoding, detection, writing
    tmp = Path(tempfile.mkdtemp(prefix="bench_detect_"))
    try:
        rng = np.random.default_rng(8)
        scene = _pipeline_scene(tmp, rng, 3 * n_images)
        for colour in (False, True):
            if colour:
                for p in (scene / "images" / "rig" / "left").glob("*.png"):
                    cv2.imwrite(str(p), cv2.cvtColor(cv2.imread(str(p), 0), cv2.COLOR_GRAY2BGR))
            shutil.rmtree(scene / "detections", ignore_errors=True)
            t0 = time.perf_counter()
            s = D.detect_scene(scene, workers=workers, progress=False, resume=False)
            wall = time.perf_counter() - t0
            rig = s["cameras"]["rig"]
            key = "detect_scene_bgr_png" if colour else "detect_scene_grey_png"
            res[key] = rig["images_per_s"]
            print(f"  detect_scene hybrid     {rig['images_per_s']:6.1f} images/s ({'BGR' if colour else 'grey'} PNG "
                  f"files, {rig['images_read']} images; {wall:.1f} s wall with the pool's start)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out["throughput"] = res


def _pipeline_scene(root: Path, rng, n: int) -> Path:
    cam = {"width": 1280, "height": 720, "K": [[900.0, 0, 639.5], [0, 900.0, 359.5], [0, 0, 1]], "dist": []}
    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    spec = {"format": "stereobj-ba.scene/1", "name": "bench", "tag_family": "tag36h11",
            "cameras": {"s": cam, "left": cam, "right": cam}, "static_cameras": ["s"],
            "rig": {"left": "left", "right": "right", "left_T_right": eye},
            "board": {"tags": {"0": {"size": 0.08, "world_T_tag": eye}}},
            "markers": {str(i): {"size": 0.04} for i in range(60)},
            "objects": {"o": {"model": "m.ply", "keypoints": [[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]}}}
    (root / "images" / "rig" / "left").mkdir(parents=True)
    (root / "scene.json").write_text(json.dumps(spec))
    distinct = [cv2.imencode(".png", synthetic(rng, sides=(15.0, 80.0))[0])[1] for _ in range(min(n, 32))]
    for i in range(n):                      # a few distinct renders, repeated: the files are what is timed
        (root / "images" / "rig" / "left" / f"{i:06d}.png").write_bytes(distinct[i % len(distinct)].tobytes())
    return root


# --------------------------------------------------------------------------- 4. rendered scene
def bench_rendered(out: dict, folder: Path) -> None:
    truth_path = folder / "images" / "truth_corners.json"
    truth = json.loads(truth_path.read_text())
    items = []
    for key, tags in truth.items():
        cam, _, frame = key.rpartition("/")
        base = folder / "images" / cam / f"{int(frame):06d}"
        path = next((p for p in (base.with_suffix(".png"), base.with_suffix(".jpg")) if p.exists()), None)
        if path is None:
            print(f"  {key}: no image at {base}.png|.jpg, skipped")
            continue
        items.append((key, path, {int(t): np.asarray(c, float) for t, c in tags.items()}))
    print(f"\n[rendered] {folder}: {len(items)} images, "
          f"{sum(len(t) for *_, t in items)} true tags ({truth_path})")
    print(f"{'detector':<26}{'recall >=20px':>15}{'recall all':>12}{'fp':>5}{'med px':>8}{'p90 px':>8}")
    res = {}
    for name, fn in MAIN.items():
        big, allr, errs, fp = [0, 0], [0, 0], [], 0
        for key, path, tags in items:
            d = fn(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
            used = set()
            for tid, c in tags.items():
                side = float(np.min(np.linalg.norm(c - np.roll(c, 1, 0), axis=1)))
                m = match(d, tid, c, max(side, 4.0))
                allr[1] += 1
                big[1] += side >= 20
                if m is not None:
                    used.add(id(m))
                    allr[0] += 1
                    big[0] += side >= 20
                    errs.append(corner_err(m.corners, c))
            fp += sum(id(x) not in used for x in d)
        e = np.concatenate(errs) if errs else np.array([np.nan])
        rb = big[0] / big[1] if big[1] else math.nan
        print(f"{name:<26}{f'{rb:.3f} ({big[0]}/{big[1]})':>15}{f'{allr[0]}/{allr[1]}':>12}{fp:>5}"
              f"{np.median(e):>8.3f}{np.percentile(e, 90):>8.3f}")
        res[name] = {"recall_ge20": rb, "found_ge20": big, "found": allr, "false_positives": fp,
                     "median_px": float(np.median(e)), "p90_px": float(np.percentile(e, 90))}
    out["rendered"] = res


# --------------------------------------------------------------------------- 5. a scan of rendered rig frames
def bench_scan(out: dict, folder: Path, repeat: int, workers: int) -> None:
    """``detect_scene`` (what `stereobj-ba detect` runs) on a rendered scene's rig images, repeated
    ``repeat`` times as one long scan (PNG decoding and writing included): the throughput figure."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_scan_"))
    try:
        shutil.copy(folder / "scene.json", tmp / "scene.json")
        if (folder / "models").is_dir():
            shutil.copytree(folder / "models", tmp / "models")
        n = 0
        for view in ("left", "right"):
            src = sorted((folder / "images" / "rig" / view).glob("*.png"))
            dst = tmp / "images" / "rig" / view
            dst.mkdir(parents=True)
            for r in range(repeat):
                for i, f in enumerate(src):
                    (dst / f"{r * len(src) + i:06d}.png").symlink_to(f.resolve())
            n += repeat * len(src)
        print(f"\n[scan] {folder}: its rig images repeated {repeat}x = {n} PNG images "
              f"(1280x720 rendered rig frames with clutter and objects), {workers} processes")
        res = {}
        for label, params in (("hybrid (default)", None), ("hybrid --thorough", {"full_image_quad_decimate": 1.0}),
                              ("apriltag3", None)):
            shutil.rmtree(tmp / "detections", ignore_errors=True)
            det = "apriltag3" if label == "apriltag3" else "hybrid"
            t0 = time.perf_counter()
            s = D.detect_scene(tmp, detector=det, workers=workers, progress=False, resume=False, params=params)
            wall = time.perf_counter() - t0
            rig = s["cameras"]["rig"]
            res[label] = {"images_per_s": rig["images_per_s"], "wall_s": wall, "tags": rig["tags_found"]}
            print(f"  {label:<20} {rig['images_per_s']:6.1f} images/s  ({rig['tags_found']} tags; {wall:.1f} s wall "
                  f"with the pool's start; a 2,100-frame stereo scan: {4200 / rig['images_per_s'] / 60:.1f} min)")
        out["scan"] = res
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rendered", type=Path, help="a rendered scene folder with images/truth_corners.json")
    ap.add_argument("--scan", type=Path, help="a rendered scene folder: time detect_scene on its rig images")
    ap.add_argument("--repeat", type=int, default=4, help="--scan: how often its rig images are repeated")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="fewer images (a smoke run)")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: real,degraded,synthetic,throughput")
    a = ap.parse_args(argv)
    skip = set(filter(None, a.skip.split(",")))
    out: dict = {}
    if "real" not in skip:
        bench_real(out)
    if "degraded" not in skip:
        bench_real_degraded(out)
    if "synthetic" not in skip:
        bench_synthetic(out, "mixed", 6 if a.quick else 20)
        bench_synthetic(out, "small", 6 if a.quick else 30, seed=5)
        bench_synthetic(out, "motion", 6 if a.quick else 20, seed=11)
        bench_clutter(out, 5 if a.quick else 30)
    if "throughput" not in skip:
        bench_throughput(out, a.workers, 16 if a.quick else 96)
    if a.rendered:
        bench_rendered(out, a.rendered)
    if a.scan:
        bench_scan(out, a.scan, a.repeat, a.workers)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
