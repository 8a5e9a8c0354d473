"""Tag detection: corner order and pixel convention of every backend, inputs, the scene pipeline."""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import tiny_scene_files, write_scene

from stereobj_ba import detect as D
from stereobj_ba.errors import SceneFormatError, StereoObjBAError
from stereobj_ba.io.scene_io import load_rig_detections, load_static_detections
from stereobj_ba.scene import BOARD, LEFT, MARKERS, RIGHT

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata" / "dt-apriltags"
# corner tolerance against the exact corners of a clean-ish render (px)
TOL = {"apriltag3": 0.35, "hybrid": 0.35, "opencv": 0.8}


def _cv2_aruco(img):
    """cv2.aruco's own ArucoDetector (default parameters, SUBPIX): the reference corner order."""
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), p)
    corners, ids, _ = det.detectMarkers(img)
    return {} if ids is None else {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel())}


def _linear_kw(backend):
    """The images of these geometry tests are linear light: no sRGB re-fit for the hybrid."""
    return {"linear_refine": False} if backend == "hybrid" else {}


def _one(dets, tid):
    found = [d for d in dets if d.id == tid]
    assert len(found) == 1, f"tag {tid}: {len(found)} detections"
    return found[0]


# --------------------------------------------------------------------------- corner order
@pytest.mark.parametrize("backend", D.BACKENDS)
def test_corner_order_rotated_and_warped_tags(backend):
    """Corner 0 is the upright tag's top-left, as cv2.aruco reports it, at 0/90/180/270 deg and under warps."""
    rng = np.random.default_rng(3)
    for quarter in range(4):
        tags = []
        for j, tid in enumerate((0, 7, 23, 586)):
            angle = quarter * np.pi / 2 + (0.0 if j == 0 else rng.uniform(-0.5, 0.5))
            tilt = (0.0, 0.0) if j == 0 else tuple(rng.uniform(-0.3, 0.3, 2))
            H = D.square_homography((90 + 150 * j, 100), 70, angle, tilt=tilt, shear=0.1 * (j == 3))
            tags.append((tid, H))
        img = D.render_tags((200, 640), tags, blur_px=0.6, noise_std=2.0, rng=rng, encoding="linear")
        dets = D.detect_tags(img, detector=backend, **_linear_kw(backend))
        ref = _cv2_aruco(img)
        for tid, H in tags:
            d = _one(dets, tid)
            truth = D.homography_corners(H)
            err = np.linalg.norm(d.corners - truth, axis=1)
            assert err.max() < TOL[backend], (backend, quarter, tid, err)
            # the same order as cv2.aruco (its default-parameter corners are ~0.5 px less precise)
            assert np.linalg.norm(d.corners - ref[tid], axis=1).max() < 1.5, (backend, quarter, tid)


@pytest.mark.parametrize("backend", D.BACKENDS)
def test_corner_order_on_exactly_rotated_pixels(backend):
    """np.rot90 moves pixels without resampling: corner i must follow its pixel, shifted in order by k."""
    H = D.square_homography((160, 120), 90, 0.2, tilt=(0.15, -0.1))
    img = D.render_tags((240, 320), [(11, H)], noise_std=1.0, encoding="linear")
    truth = D.homography_corners(H)
    h, w = img.shape
    for k in range(4):
        rot = np.ascontiguousarray(np.rot90(img, k))          # counter-clockwise by 90 k degrees
        p = truth.copy()
        for _ in range(k):                                     # (u, v) -> (v, W - 1 - u), W the current width
            p = np.stack([p[:, 1], (w if _ % 2 == 0 else h) - 1 - p[:, 0]], axis=1)
        d = _one(D.detect_tags(rot, detector=backend, **_linear_kw(backend)), 11)
        # the upright tag turned with the image: its corners keep their labels
        assert np.linalg.norm(d.corners - p, axis=1).max() < TOL[backend], (backend, k)


def test_apriltag_library_order_and_pixel_origin_mapping():
    """The raw library's corners are (TR, TL, BL, BR) of the upright tag and +0.5 px: the mapping we undo."""
    pa = D._apriltag_detector("tag36h11", tuple(sorted(D.APRILTAG3_PARAMS.items())))
    rng = np.random.default_rng(5)
    diffs = []
    for i in range(12):
        H = D.square_homography(rng.uniform(90, 150, 2), float(rng.uniform(40, 90)), rng.uniform(0, 6.3),
                                tilt=tuple(rng.uniform(-0.2, 0.2, 2)))
        img = D.render_tags((240, 240), [(i, H)], blur_px=0.6, noise_std=1.0, rng=rng, encoding="linear")
        (t,) = pa.detect(img)
        tl, tr, br, bl = D.homography_corners(H)
        diffs.append(np.asarray(t.corners) - np.array([tr, tl, bl, br]))
    diffs = np.concatenate(diffs)
    np.testing.assert_allclose(diffs.mean(axis=0), [0.5, 0.5], atol=0.05)
    assert np.abs(diffs - 0.5).max() < 0.4
    # ours, on a tag covering exactly the pixels 100..179 (outer edges at 99.5 and 179.5)
    H = D.square_homography((139.5, 139.5), 80.0, 0.0)
    img = D.render_tags((280, 280), [(3, H)], background=200.0, blur_px=1.0, encoding="linear")
    d = _one(D.detect_tags(img, detector="apriltag3"), 3)
    np.testing.assert_allclose(d.corners, [[99.5, 99.5], [179.5, 99.5], [179.5, 179.5], [99.5, 179.5]], atol=0.15)


@pytest.mark.parametrize("family", ["tag25h9", "tag16h5"])
def test_other_families_same_order(family):
    H = D.square_homography((100, 100), 90, 2.0)   # cv2.aruco misses these small families under tilt
    img = D.render_tags((200, 200), [(4, H)], family=family, noise_std=1.0, encoding="linear")
    for backend in D.BACKENDS:
        d = _one(D.detect_tags(img, family=family, detector=backend, **_linear_kw(backend)), 4)
        assert np.linalg.norm(d.corners - D.homography_corners(H), axis=1).max() < TOL[backend], (family, backend)


# --------------------------------------------------------------------------- inputs and outputs
def _three_fives():
    Hs = [D.square_homography((80 + 160 * i, 90), 60, 0.4 * i) for i in range(3)]
    H9 = D.square_homography((560, 90), 50, 1.0)
    return [(5, H) for H in Hs] + [(9, H9)]


@pytest.mark.parametrize("backend", D.BACKENDS)
def test_grey_bgr_and_bgra_inputs_agree(backend):
    tags = _three_fives()
    grey = D.render_tags((180, 640), tags, noise_std=2.0, rng=np.random.default_rng(1), encoding="linear")
    ref = sorted((d.id, *np.round(d.center, 6)) for d in D.detect_tags(grey, detector=backend, **_linear_kw(backend)))
    assert len(ref) == 4
    for img in (cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), cv2.cvtColor(grey, cv2.COLOR_GRAY2BGRA), grey[:, :, None],
                np.asfortranarray(grey)):
        got = sorted((d.id, *np.round(d.center, 6)) for d in D.detect_tags(img, detector=backend, **_linear_kw(backend)))
        assert got == ref


def test_bad_inputs_are_refused():
    with pytest.raises(TypeError, match="uint8"):
        D.detect_tags(np.zeros((50, 50), np.float32))
    with pytest.raises(TypeError, match="got None .*cv2.imread"):       # cv2.imread of a wrong path
        D.detect_tags(None)
    with pytest.raises(ValueError, match="shape"):
        D.detect_tags(np.zeros((50, 50, 2), np.uint8))
    with pytest.raises(ValueError, match="unknown detector"):
        D.detect_tags(np.zeros((50, 50), np.uint8), detector="yolo")
    with pytest.raises(TypeError, match="quad_decimate"):
        D.detect_tags(np.zeros((50, 50), np.uint8), detector="opencv", quad_decimate=2.0)
    with pytest.raises(ValueError, match="family"):
        D.detect_tags(np.zeros((50, 50), np.uint8), family="tag99h1")
    assert D.detect_tags(np.zeros((5, 5), np.uint8)) == []


@pytest.mark.parametrize("backend", D.BACKENDS)
def test_several_tags_of_one_id_are_all_returned(backend):
    tags = _three_fives()
    img = D.render_tags((180, 640), tags, noise_std=2.0, rng=np.random.default_rng(2), encoding="linear")
    dets = D.detect_tags(img, detector=backend, **_linear_kw(backend))
    fives = [d for d in dets if d.id == 5]
    assert len(fives) == 3
    for _, H in tags[:3]:
        truth = D.homography_corners(H)
        assert min(np.linalg.norm(d.corners - truth, axis=1).max() for d in fives) < TOL[backend]
    assert all(isinstance(d.corners, np.ndarray) and d.corners.dtype == np.float64 and d.corners.shape == (4, 2)
               and not d.corners.flags.writeable for d in dets)


def test_hybrid_keeps_every_apriltag3_tag_and_its_corners():
    rng = np.random.default_rng(9)
    tags = [(i, D.square_homography(rng.uniform(30, [610, 450]), float(rng.uniform(10, 40)), rng.uniform(0, 6.3),
                                    tilt=rng.uniform(-0.2, 0.2, 2))) for i in range(14)]
    img = D.render_tags((480, 640), tags, blur_px=0.7, noise_std=3.0, rng=rng, encoding="linear")
    at3 = D.detect_tags(img, detector="apriltag3")
    assert len(at3) >= 8
    # --thorough (a full-resolution whole-image pass): AprilTag 3's very detections, by construction
    thorough = D.detect_tags(img, detector="hybrid", linear_refine=False, full_image_quad_decimate=1.0)
    for a in at3:
        assert any(h.id == a.id and np.array_equal(h.corners, a.corners) for h in thorough)
    # the default (decimated whole-image pass, corners re-fitted at full resolution on crops): the same
    # tags, corners within a tenth of a pixel of the whole-image ones (crops threshold slightly differently)
    hyb = D.detect_tags(img, detector="hybrid", linear_refine=False)      # a linear-light image
    for a in at3:
        assert min(np.abs(h.corners - a.corners).max() if h.id == a.id else np.inf for h in hyb) < 0.12
    assert all(h.backend in ("apriltag3", "apriltag3-crop") for h in hyb + thorough)


def _same_tag(a: D.TagDetection, b: D.TagDetection) -> bool:
    """One pair at a time, the rule detect._overlaps applies in arrays (the hybrid's, before it was vectorised)."""
    return a.id == b.id and np.linalg.norm(a.center - b.center) < 0.5 * max(a.longest_side_px, b.longest_side_px)


def test_vectorised_geometry_helpers_agree_with_their_definitions():
    """_overlaps, _crop_boxes and the cached sides and centre give what _same_tag, one _crop_box at a time and
    the corners themselves give (the hybrid's candidate bookkeeping runs on them)."""
    rng = np.random.default_rng(21)
    dets = [D.TagDetection(int(rng.integers(0, 3)), rng.uniform(0, 60, 2) + rng.uniform(-12, 12, (4, 2)))
            for _ in range(40)]
    a, b = dets[:25], dets[25:]
    want = np.array([any(_same_tag(x, y) for y in b) for x in a])
    assert want.any() and not want.all()
    np.testing.assert_array_equal(D._overlaps(a, b), want)
    near = np.array([any(np.linalg.norm(x.center - y.center) < 0.5 * max(x.longest_side_px, y.longest_side_px)
                         for y in b) for x in a])
    assert (near & ~want).any()          # some overlap only when the id is ignored
    np.testing.assert_array_equal(D._overlaps(a, b, same_id=False), near)
    assert D._overlaps(a, []).tolist() == [False] * 25 and D._overlaps([], b).shape == (0,)
    for d in dets:
        sides = np.linalg.norm(d.corners - np.roll(d.corners, 1, axis=0), axis=1)
        assert (d.shortest_side_px, d.longest_side_px) == (sides.min(), sides.max())
        np.testing.assert_array_equal(d.center, d.corners.mean(axis=0))
        assert not d.center.flags.writeable
    quads = [d.corners for d in dets] + [np.array([[-3.0, -2], [5, -2], [5, 6], [-3, 6]])]   # past the border
    boxes = D._crop_boxes((50, 55), quads, 1.4)
    for q, box in zip(quads, boxes):
        ctr = q.mean(axis=0)
        radius = float(np.max(np.linalg.norm(q - ctr, axis=1)))
        half = int(np.ceil(1.4 * radius)) + 4
        assert box == (max(round(ctr[0]) - half, 0), max(round(ctr[1]) - half, 0),
                       min(round(ctr[0]) + half + 1, 55), min(round(ctr[1]) + half + 1, 50), radius)
    assert D._crop_box((50, 55), dets[0], 1.4) == boxes[0]


def test_rejected_quads_one_crop_a_place_and_one_detection_a_tag(monkeypatch):
    """OpenCV reports a quad at several thresholds: copies of one quad at one place are tried once (one crop
    a place, so the canvas holds 2 crops for 2 tags), and a quad beside a tag already found in the same pass
    (its crop holds that tag too) adds no second detection of it."""
    tags = [(7, D.square_homography((60.0, 60.0), 24.0, 0.2)), (8, D.square_homography((180.0, 70.0), 22.0, -0.3))]
    img = D.render_tags((140, 260), tags, blur_px=0.5, noise_std=1.0, rng=np.random.default_rng(5), encoding="linear")
    truth = {i: D.homography_corners(H) for i, H in tags}
    pa = tuple(sorted(D.APRILTAG3_PARAMS.items()))
    crops = []
    real = D._detect_on_canvas
    monkeypatch.setattr(D, "_detect_on_canvas", lambda c, *a, **k: crops.append(len(c)) or real(c, *a, **k))
    quads = [truth[7], truth[7] + 0.7, truth[8], truth[8] - [0.5, 0.3], truth[7] + [0.2, -0.4]]
    new = D._verify_rejected(img, quads, [], "tag36h11", pa, 10.0, 60.0, (1,))
    assert crops == [2] and sorted(d.id for d in new) == [7, 8]
    crops.clear()
    beside = truth[7] + [0.6 * 24.0, 0.0]            # not the same place (centres 14 px apart), its crop holds tag 7
    new = D._verify_rejected(img, [truth[7], beside], [], "tag36h11", pa, 10.0, 60.0, (1,))
    assert crops == [2] and [d.id for d in new] == [7]


def test_opencv_candidates_are_verified_once_each(monkeypatch):
    """An OpenCV-decoded candidate that the whole-image pass already found is not verified again, and two
    candidates of one tag are verified once: one detection a tag."""
    tags = [(3, D.square_homography((70.0, 60.0), 40.0, 0.1)), (4, D.square_homography((200.0, 70.0), 13.0, 0.3))]
    img = D.render_tags((140, 280), tags, blur_px=0.6, noise_std=1.0, rng=np.random.default_rng(6), encoding="linear")
    truth = {i: D.homography_corners(H) for i, H in tags}
    whole = D._detect_apriltag3(img, "tag36h11", tuple(sorted({**D.APRILTAG3_PARAMS, "quad_decimate": 2.0}.items())))
    assert [d.id for d in whole] == [3]              # the small tag is lost by the decimated pass
    cands = [D.TagDetection(3, truth[3], "opencv"), D.TagDetection(4, truth[4], "opencv"),
             D.TagDetection(4, truth[4] + 0.4, "opencv")]
    monkeypatch.setattr(D, "_opencv_candidates", lambda *a: (cands, []))
    calls = []
    real = D._verify_on_crop
    monkeypatch.setattr(D, "_verify_on_crop", lambda g, cand, *a: calls.append(cand.id) or real(g, cand, *a))
    out = D.detect_tags(img, linear_refine=False)
    assert calls == [4] and sorted(d.id for d in out) == [3, 4]
    # a candidate of tag 4 off its place (7.8 px, over half its side): verified too, and its crop finds the
    # tag already added, which is not added twice
    cands[2] = D.TagDetection(4, truth[4] + [0.6 * 13.0, 0.0], "opencv")
    calls.clear()
    out = D.detect_tags(img, linear_refine=False)
    assert calls == [4, 4] and sorted(d.id for d in out) == [3, 4]


def test_rejected_quads_are_retried_on_crops_and_mapped_back():
    """An undecoded candidate quad (no id) around a tag is confirmed by AprilTag 3 at 1x or 2x; corners exact."""
    H = D.square_homography((70.2, 52.7), 22.0, 0.4, tilt=(0.25, -0.1))
    img = D.render_tags((110, 150), [(23, H)], blur_px=0.9, noise_std=2.0, rng=np.random.default_rng(3),
                        encoding="linear")
    truth = D.homography_corners(H)
    pa = tuple(sorted(D.APRILTAG3_PARAMS.items()))
    sloppy = truth[[1, 2, 3, 0]] + np.array([0.8, -0.6])          # another start corner, shifted
    whole = D.detect_tags(img, detector="apriltag3")[0].corners
    for scales, tol in (((1,), 1e-4), ((2,), 0.2)):      # at 1x: the whole-image detection to the bit
        new = D._verify_rejected(img, [sloppy], [], "tag36h11", pa, 10.0, 60.0, scales)
        assert len(new) == 1 and new[0].id == 23 and new[0].backend == "apriltag3-crop"
        assert np.linalg.norm(new[0].corners - whole, axis=1).max() < tol
    # a quad already explained by a detection, too small, or too large, is not tried
    assert D._verify_rejected(img, [sloppy], new, "tag36h11", pa, 10.0, 60.0, (1,)) == []
    assert D._verify_rejected(img, [sloppy], [], "tag36h11", pa, 30.0, 60.0, (1,)) == []
    assert D._verify_rejected(img, [sloppy], [], "tag36h11", pa, 5.0, 15.0, (1,)) == []
    # a quad on a textured, tag-free patch finds nothing, and neither does one beside the tag (its crop
    # holds only part of it)
    texture = cv2.GaussianBlur(np.random.default_rng(4).integers(0, 256, (110, 150)).astype(np.uint8), (0, 0), 1.5)
    assert D._verify_rejected(texture, [sloppy], [], "tag36h11", pa, 10.0, 60.0, (1, 2)) == []
    assert D._verify_rejected(img, [sloppy + [36.0, 0.0]], [], "tag36h11", pa, 10.0, 60.0, (1, 2)) == []


def test_many_rejected_quads_on_one_canvas_map_to_their_own_tags():
    """24 quads (some clipped by the image border) on shelf-packed canvases: each tag back at its place."""
    rng = np.random.default_rng(12)
    centres = [(u, v) for u in (8.0, 120, 230, 340, 450, 560) for v in (60.0, 180, 300, 420)]
    tags = [(i, D.square_homography(c, float(rng.uniform(14, 30)), rng.uniform(0, 6.3), tilt=rng.uniform(-0.2, 0.2, 2)))
            for i, c in enumerate(centres)]
    img = D.render_tags((480, 640), tags, blur_px=0.6, noise_std=2.0, rng=rng, encoding="linear")
    truth = {i: D.homography_corners(H) for i, H in tags}
    quads = [truth[i][[2, 3, 0, 1]] + rng.uniform(-0.8, 0.8, 2) for i in truth]
    pa = tuple(sorted(D.APRILTAG3_PARAMS.items()))
    for scales in ((1,), (2,)):
        new = D._verify_rejected(img, quads, [], "tag36h11", pa, 10.0, 60.0, scales)
        assert len(new) >= 20 and len({d.id for d in new}) == len(new)
        for d in new:
            inside = np.all((truth[d.id] > 1) & (truth[d.id] < [638, 478]))
            if inside:
                assert np.linalg.norm(d.corners - truth[d.id], axis=1).max() < 0.5, (scales, d.id)
            else:   # clipped by the border: its edge fit is off, but it is this tag at this place
                assert np.linalg.norm(d.center - truth[d.id].mean(0)) < 3.0, (scales, d.id)


@pytest.mark.parametrize("seed", [0, 3])
def test_hybrid_recovers_blurred_oblique_tags_from_rejected_quads(seed):
    """Blurred, oblique 18-30 px tags: the decimated pass and OpenCV's decoder miss some; re-trying OpenCV's
    rejected quads at full resolution finds them (and loses none)."""
    rng = np.random.default_rng(seed)
    tags = [(i, D.square_homography(rng.uniform(40, [600, 440]), float(rng.uniform(18, 30)), rng.uniform(0, 6.3),
                                    tilt=rng.uniform(-0.45, 0.45, 2))) for i in range(16)]
    img = D.render_tags((480, 640), tags, blur_px=float(rng.uniform(0.8, 1.4)), noise_std=3.0, rng=rng)
    truth = {i: D.homography_corners(H) for i, H in tags}
    with_rej = D.detect_tags(img)
    without = D.detect_tags(img, rejected_min_side_px=0)
    ids, ids0 = {d.id for d in with_rej}, {d.id for d in without}
    assert ids0 < ids
    for d in with_rej:
        assert np.linalg.norm(d.corners - truth[d.id], axis=1).max() < 0.6
    assert all(d.backend == "apriltag3-crop" for d in with_rej if d.id in ids - ids0)


def test_contrast_stretch_maps_the_percentiles_to_the_full_range():
    rng = np.random.default_rng(0)
    dark = rng.integers(10, 60, (120, 160)).astype(np.uint8)
    out = D._stretch_contrast(dark)
    lo, hi = np.percentile(out, (0.5, 99.5))
    assert lo <= 3 and hi >= 252 and out.dtype == np.uint8
    assert np.all(np.diff(out.ravel()[np.argsort(dark.ravel(), kind="stable")].astype(int)) >= 0)   # monotone
    full = rng.integers(0, 256, (120, 160)).astype(np.uint8)
    assert D._stretch_contrast(full) is full                        # already full range: untouched
    assert D._stretch_contrast(dark, below=40) is dark              # spans more than asked: untouched
    flat = np.full((50, 50), 77, np.uint8)
    assert D._stretch_contrast(flat) is flat                        # nothing to stretch
    lamp = dark.copy()
    lamp[:30, :30] = 255                                            # 4.7 % saturated: a lamp, a window
    lo, hi = np.percentile(D._stretch_contrast(lamp)[30:], (0.5, 99.5))
    assert lo <= 3 and hi >= 252                                    # stretched as without it


@pytest.mark.parametrize("lamp", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_hybrid_finds_every_tag_apriltag3_finds_in_a_dark_image(seed, lamp):
    """At a fifth of the exposure the decimated pass and OpenCV (absolute grey-level thresholds) lost 16-26 px
    tags that AprilTag 3 at full resolution decodes; the candidate passes see the image contrast-stretched.
    At most one may still go (seed 1: a 17 px tag whose only OpenCV quad is its quiet zone's outline, 37 px,
    over rejected_max_side_px; `--thorough` finds it)."""
    rng = np.random.default_rng(seed)
    tags = [(i, D.square_homography((60 + 110 * (i % 6), 60 + 110 * (i // 6)), float(rng.uniform(16, 26)),
                                    rng.uniform(0, 6.3), tilt=rng.uniform(-0.3, 0.3, 2))) for i in range(24)]
    img = D.render_tags((480, 700), tags, blur_px=0.8, noise_std=2.0, rng=rng, black=4.0, white=47.0, background=25.6)
    if lamp:     # 3 % of the image saturated, away from the tags (before, it disabled the stretch)
        img[:, 680:] = 255
    truth = {i: D.homography_corners(H) for i, H in tags}
    at3 = {d.id for d in D.detect_tags(img, detector="apriltag3")}
    dets = D.detect_tags(img)
    ids = {d.id for d in dets}
    assert len(at3) >= 12 and len(ids) >= len(at3) and len(at3 - ids) <= 1
    assert at3 <= {d.id for d in D.detect_tags(img, full_image_quad_decimate=1.0)}      # --thorough: all
    assert len({d.id for d in D.detect_tags(img, stretch_contrast_below=0)}) < len(at3)   # what it was
    for d in dets:   # corners from the original pixels
        assert np.linalg.norm(d.corners - truth[d.id], axis=1).max() < 0.8


def test_hybrid_parameter_checks():
    img = np.full((64, 64), 128, np.uint8)
    for bad in ({"quad_decimate": 2.0}, {"quad_sigma": 0.8}, {"rejected_scales": 2}, {"rejected_scales": ()},
                {"verify_scales": (0,)}, {"rejected_scales": (1.5,)}):
        with pytest.raises(TypeError):
            D.detect_tags(img, **bad)
    assert D.detect_tags(img, rejected_scales=[1, 2], full_image_quad_decimate=1.0) == []


def test_crop_verification_gives_apriltag3_precision():
    """An OpenCV candidate is re-detected by AprilTag 3 on an upsampled crop, corners mapped back exactly."""
    H = D.square_homography((61.3, 47.8), 14.0, 0.7, tilt=(0.1, 0.0))
    img = D.render_tags((100, 120), [(17, H)], blur_px=0.5, noise_std=1.0, encoding="linear")
    truth = D.homography_corners(H)
    cand = D.TagDetection(17, truth + np.array([0.6, -0.4]), "opencv")     # a sloppy candidate
    pa = tuple(sorted(D.APRILTAG3_PARAMS.items()))
    v = D._verify_on_crop(img, cand, "tag36h11", pa, (2, 3))
    assert v is not None and v.backend == "apriltag3-crop" and v.id == 17
    assert np.linalg.norm(v.corners - truth, axis=1).max() < 0.35
    assert D._verify_on_crop(img, D.TagDetection(18, truth, "opencv"), "tag36h11", pa, (2, 3)) is None


def test_apriltag3_detector_freed_before_its_family():
    """pupil-apriltags 1.0.4 frees the family, then the detector, whose destructor reads the family
    (apriltag_detector_destroy -> quick_decode_uninit(fam)): a use after free. Ours frees in C's order."""
    det = D._apriltag_class()(families="tag36h11")
    real, calls = det.libc, []

    class Recorder:
        def __getattr__(self, name):
            fn = getattr(real, name)
            if not name.endswith("_destroy"):
                return fn

            class Call:
                restype = None

                def __call__(self, *a):
                    calls.append(name)
                    fn.restype = None
                    return fn(*a)
            return Call()

    det.libc = Recorder()
    try:
        det.__del__()
        assert calls == ["apriltag_detector_destroy", "tag36h11_destroy"]
        det.__del__()                           # a second call (then the GC's) frees nothing twice
        assert calls == ["apriltag_detector_destroy", "tag36h11_destroy"]
    finally:                                    # upstream's destructor would free again: disarm it
        det.tag_detector_ptr = None


@pytest.mark.skipif(not REALDATA.is_dir(), reason=f"real photographs not found at {REALDATA}")
def test_real_photographs():
    """On the 26 real photographs: hybrid >= AprilTag 3, its corners within 1 px (median) of AprilTag 3's
    after the linear-light re-fit; AprilTag 3 sits on OpenCV's pixel grid."""
    files = sorted(REALDATA.glob("*.png"))
    assert len(files) == 26
    n_at3 = n_hyb = 0
    offsets, disagreement = [], []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        at3 = D.detect_tags(img, detector="apriltag3")
        hyb = D.detect_tags(img, detector="hybrid")
        n_at3, n_hyb = n_at3 + len(at3), n_hyb + len(hyb)
        for a in at3:
            match = [h for h in hyb if h.id == a.id and np.linalg.norm(h.center - a.center) < 3]
            assert match, f.name
            disagreement += list(np.linalg.norm(match[0].corners - a.corners, axis=1))
        ref = _cv2_aruco(img)
        offsets += [a.corners - ref[a.id] for a in at3 if a.id in ref and len([b for b in at3 if b.id == a.id]) == 1]
    assert n_at3 >= 71 and n_hyb >= n_at3
    assert np.median(disagreement) < 1.0
    # without the 0.5 px correction this median would be (+0.53, +0.52)
    assert np.all(np.abs(np.median(np.concatenate(offsets), axis=0)) < 0.15)


@pytest.mark.skipif(not REALDATA.is_dir(), reason=f"real photographs not found at {REALDATA}")
@pytest.mark.parametrize("degrade", ["dark", "noise", "falloff"])
def test_real_photographs_degraded(degrade):
    """The photographs darker, noisier or unevenly lit than taken: every tag AprilTag 3 finds the default
    finds too (before: 67 of 71 at a quarter of the exposure; with noise or light falloff, 70 of 71)."""
    rng = np.random.default_rng(7)
    missed, n_at3 = [], 0
    for f in sorted(REALDATA.glob("*.png")):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE).astype(np.float64)
        h, w = img.shape
        if degrade == "dark":
            img = 0.25 * img
        elif degrade == "noise":
            img = img + rng.normal(0, 6.0, img.shape)
        else:   # in linear light: 1.0 at the right edge's top to 0.18 at the left edge's bottom
            g = np.linspace(0.3, 1.0, w)[None, :] * np.linspace(1.0, 0.6, h)[:, None]
            img = 255.0 * D._srgb_encode(D._srgb_decode(img / 255.0) * g)
        img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        at3 = D.detect_tags(img, detector="apriltag3")
        hyb = D.detect_tags(img)
        n_at3 += len(at3)
        missed += [(f.name, a.id) for a in at3 if not any(h.id == a.id and np.linalg.norm(h.center - a.center) < 3
                                                         for h in hyb)]
    assert n_at3 >= 69 and not missed


# --------------------------------------------------------------------------- detect_scene
SIZE = (320, 240)      # every camera of the test scene


def _scene_json():
    spec = tiny_scene_files()["scene.json"]
    for cam in spec["cameras"].values():
        cam["width"], cam["height"] = SIZE
        cam["K"] = [[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]
    return spec


def _img(tags, seed):
    """tags: [(id, centre, side)] -> (grey image, {id: true corners})."""
    rng = np.random.default_rng(seed)
    hs = [(t, D.square_homography(c, s, rng.uniform(0, 6.28), tilt=tuple(rng.uniform(-0.15, 0.15, 2))))
          for t, c, s in tags]
    return D.render_tags(SIZE[::-1], hs, blur_px=0.5, noise_std=2.0, rng=rng, encoding="srgb"), {t: D.homography_corners(H) for t, H in hs}


def make_image_scene(root: Path) -> tuple[Path, dict]:
    """A tiny scene with images/: static_1 (board frames 0-1, marker frames 2-3, frame 9 outside the ranges),
    rig frames 0-3 (frame 1 shows no tag; rig/right/000002.png is corrupt; frame 3 has no right image)."""
    write_scene(root, {"scene.json": _scene_json()})
    truth = {}
    s1 = root / "images" / "static_1"
    s1.mkdir(parents=True)
    (s1 / "targets.json").write_text(json.dumps({"board": [0, 1], "markers": [2, 3]}))
    board = [(0, (60, 60), 40), (1, (150, 60), 40), (2, (60, 160), 40), (3, (150, 160), 40)]
    markers = [(3, (80, 120), 30), (4, (230, 100), 34)]
    for f, tags in ((0, board), (1, board), (2, markers), (3, markers), (9, markers)):
        img, truth[("static_1", f)] = _img(tags, f)
        cv2.imwrite(str(s1 / f"{f:06d}.png"), img)
    for view in ("left", "right"):
        (root / "images" / "rig" / view).mkdir(parents=True)
    rig = {0: {"left": [(3, (70, 70), 36), (4, (200, 90), 30), (5, (120, 180), 26)], "right": [(3, (50, 72), 36)]},
           1: {"left": [], "right": []},
           2: {"left": [(4, (100, 100), 40)], "right": None},
           3: {"left": [(5, (160, 120), 50)]}}
    for f, views in rig.items():
        for view, tags in views.items():
            path = root / "images" / "rig" / view / f"{f:06d}.png"
            if tags is None:
                path.write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
                continue
            img, truth[("rig", view, f)] = _img(tags, 100 + f + (view == "right"))
            # the left images as colour PNGs: the pipeline reads colour files too
            cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if view == "left" else img)
    return root, truth


def test_detect_scene_writes_contract_valid_detections(tmp_path):
    root, truth = make_image_scene(tmp_path / "s")
    s = D.detect_scene(root, workers=1, progress=False)
    st = load_static_detections(root / "detections" / "static_1.jsonl", "static_1")
    assert st.frame_numbers.tolist() == [0, 1, 2, 3]
    assert st.frame_targets.tolist() == [BOARD, BOARD, MARKERS, MARKERS]
    for i in range(len(st.tag)):
        true = truth[("static_1", int(st.frame[i]))][int(st.tag[i])]
        assert np.linalg.norm(st.corners[i] - true, axis=1).max() < 0.35
    assert len(st.tag) == 4 + 4 + 2 + 2
    assert not (root / "detections" / "static_2.jsonl").exists()      # no images for static_2

    rig = load_rig_detections(root / "detections" / "rig.jsonl")
    assert rig.frame_numbers.tolist() == [0, 1, 2, 3]                  # frame 1: read, no tag, still listed
    for i in range(len(rig.tag)):
        view = "left" if rig.view[i] == LEFT else "right"
        true = truth[("rig", view, int(rig.frame[i]))][int(rig.tag[i])]
        assert np.linalg.norm(rig.corners[i] - true, axis=1).max() < 0.35
    assert sorted(rig.tag[(rig.frame == 0) & (rig.view == LEFT)].tolist()) == [3, 4, 5]
    assert rig.tag[(rig.frame == 0) & (rig.view == RIGHT)].tolist() == [3]
    rows = [json.loads(x) for x in (root / "detections" / "rig.jsonl").read_text().splitlines()]
    assert rows[1] == {"frame": 1, "left": {}, "right": {}}
    assert "right" not in rows[2] and "right" not in rows[3]           # not read: a re-run retries it

    c1, cr = s["cameras"]["static_1"], s["cameras"]["rig"]
    assert c1["images_read"] == 4 and c1["tags_found"] == 12
    assert [x["name"] for x in c1["skipped"]] == ["images/static_1/000009.png"]
    assert "outside every range" in c1["skipped"][0]["reason"]
    assert cr["images_read"] == 6 and cr["tags_found"] == 6
    skipped = {x["name"]: x["reason"] for x in cr["skipped"]}
    assert "cannot decode" in skipped["images/rig/right/000002.png"]
    assert "missing" in skipped["images/rig/right/000003.png"]
    # valid-frame rule: frame 0 (3 markers), frame 2 (1 marker, 4 corners: no), frame 3 (no)
    assert s["rig_valid_frames"] == 1 and s["rig_frames"] == 4 and cr["valid_frames"] == 1
    assert cr["images_per_s"] > 0


def test_resume_skips_done_frames(tmp_path, monkeypatch):
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    before = {p.name: p.read_text() for p in (root / "detections").iterdir()}
    calls = []
    real = D.detect_tags
    monkeypatch.setattr(D, "detect_tags", lambda img, *a, **k: calls.append(img.shape) or real(img, *a, **k))
    s = D.detect_scene(root, workers=1, progress=False)
    assert calls == []
    assert s["cameras"]["static_1"]["images_read"] == 0 and s["cameras"]["static_1"]["already_done"] == 4
    assert s["cameras"]["rig"]["already_done"] == 6
    # the corrupt image is tried (and reported) again, the done ones are not
    assert any(x["name"] == "images/rig/right/000002.png" for x in s["cameras"]["rig"]["skipped"])
    assert {p.name: p.read_text() for p in (root / "detections").iterdir()} == before

    # an interrupted run: drop one static frame and the right view of rig frame 0, then resume
    p1 = root / "detections" / "static_1.jsonl"
    p1.write_text("".join(x + "\n" for x in p1.read_text().splitlines() if '"frame":2,' not in x))
    pr = root / "detections" / "rig.jsonl"
    rows = [json.loads(x) for x in pr.read_text().splitlines()]
    del rows[0]["right"]
    pr.write_text("".join(json.dumps(r) + "\n" for r in rows))
    s = D.detect_scene(root, workers=1, progress=False)
    assert len(calls) == 2
    assert s["cameras"]["static_1"]["images_read"] == 1 and s["cameras"]["rig"]["images_read"] == 1
    assert {p.name: p.read_text() for p in (root / "detections").iterdir()} == before

    # resume=False redoes everything
    calls.clear()
    D.detect_scene(root, workers=1, progress=False, resume=False)
    assert len(calls) == 4 + 6      # 4 static, 6 rig images; the corrupt file never reaches detect_tags


def test_detect_scene_in_worker_processes_matches_in_process(tmp_path):
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    one = {p.name: p.read_text() for p in (root / "detections").iterdir()}
    s = D.detect_scene(root, workers=2, progress=True, resume=False)
    assert s["workers"] == 2
    assert {p.name: p.read_text() for p in (root / "detections").iterdir()} == one


def test_missing_targets_json_names_the_file(tmp_path):
    root, _ = make_image_scene(tmp_path / "s")
    (root / "images" / "static_1" / "targets.json").unlink()
    with pytest.raises(SceneFormatError) as e:
        D.detect_scene(root, workers=1, progress=False)
    assert e.value.file.endswith("images/static_1/targets.json") and "not found" in str(e.value)
    assert not (root / "detections").exists()           # checked before any detection ran


@pytest.mark.parametrize("content, key", [
    ({"board": [0, 5], "markers": [5, 9]}, "markers"),     # overlap
    ({"board": [3, 1]}, "board"),                          # first > last
    ({"board": [0, 1.5]}, "board"),
    ({"boards": [0, 1]}, "boards"),
])
def test_bad_targets_json(tmp_path, content, key):
    p = tmp_path / "targets.json"
    p.write_text(json.dumps(content))
    with pytest.raises(SceneFormatError) as e:
        D.load_targets(p)
    assert e.value.key == key and e.value.file == str(p)


def test_targets_json_list_of_ranges(tmp_path):
    p = tmp_path / "targets.json"
    p.write_text(json.dumps({"board": [[0, 2], [10, 12]], "markers": [3, 9]}))
    assert D.load_targets(p) == [(0, 2, "board"), (3, 9, "markers"), (10, 12, "board")]


def test_bad_names_and_unknown_folders_are_reported(tmp_path):
    root, _ = make_image_scene(tmp_path / "s")
    (root / "images" / "static_1" / "frame_7.png").write_bytes(b"x")
    (root / "images" / "static_9").mkdir()
    s = D.detect_scene(root, workers=1, progress=False)
    assert {"name": "images/static_1/frame_7.png", "reason": "not named <frame:06d>.png or .jpg"} in \
        s["cameras"]["static_1"]["skipped"]
    assert any("static_9" in n for n in s["notes"])
    # and the command prints them (a misspelt folder was silently ignored)
    from click.testing import CliRunner

    from stereobj_ba.cli import main
    r = CliRunner().invoke(main, ["detect", str(root), "--workers", "1", "--no-progress"])
    assert r.exit_code == 0 and "note: images/static_9/: not a static camera of scene.json (ignored)" in r.output


def test_wrong_image_size_is_skipped(tmp_path):
    root, _ = make_image_scene(tmp_path / "s")
    cv2.imwrite(str(root / "images" / "static_1" / "000001.png"), np.full((100, 100), 255, np.uint8))
    s = D.detect_scene(root, workers=1, progress=False)
    reasons = {x["name"]: x["reason"] for x in s["cameras"]["static_1"]["skipped"]}
    assert "scene.json gives its camera 320x240" in reasons["images/static_1/000001.png"]
    st = load_static_detections(root / "detections" / "static_1.jsonl", "static_1")
    assert 1 not in st.frame_numbers.tolist()


def test_video_input_sampled_at_fps(tmp_path, monkeypatch):
    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    path = tmp_path / "left.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, SIZE)
    if not vw.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    truth = []
    for i in range(10):                                  # 1 s at 10 fps; tag 3 moves, tag 4 appears at 0.5 s
        tags = [(3, (60 + 10 * i, 100), 44)] + ([(4, (240, 150), 40)] if i >= 5 else [])
        img, tr = _img(tags, i)
        truth.append(tr)
        vw.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    vw.release()
    s = D.detect_scene(root, workers=1, progress=False, videos={"left": (str(path), 4.0)})
    rows = [json.loads(x) for x in (root / "detections" / "rig.jsonl").read_text().splitlines()]
    # 4 fps from 10 fps: samples at 0, 0.25, 0.5, 0.75 s = the video frames 0, 3, 5, 8
    assert [r["frame"] for r in rows] == [0, 1, 2, 3]
    assert [r["stamp"] for r in rows] == pytest.approx([0.0, 0.3, 0.5, 0.8])
    for r, i in zip(rows, (0, 3, 5, 8)):
        assert sorted(r["left"]) == sorted(str(t) for t in truth[i]) and "right" not in r
        for t, c in r["left"].items():
            assert np.linalg.norm(np.array(c) - truth[i][int(t)], axis=1).max() < 0.6     # JPEG-compressed
    assert s["cameras"]["rig"]["images_read"] == 4
    s = D.detect_scene(root, workers=1, progress=False, videos={"left": (str(path), 4.0)})
    assert s["cameras"]["rig"]["images_read"] == 0 and s["cameras"]["rig"]["already_done"] == 4
    # resumed at another rate: refused before anything is detected or written (before: frames 0-3 of the 4 fps
    # sampling and 4-9 of the 10 fps one were mixed under one numbering, stamps going back in time)
    before = (root / "detections" / "rig.jsonl").read_bytes()
    with pytest.raises(SceneFormatError, match=r"frame 1 was sampled at 0.3 s.*--fps 10 .*another rate"):
        D.detect_scene(root, workers=1, progress=False, videos={"left": (str(path), 10.0)})
    assert (root / "detections" / "rig.jsonl").read_bytes() == before
    s = D.detect_scene(root, workers=1, progress=False, videos={"left": (str(path), 10.0)}, resume=False)
    assert s["cameras"]["rig"]["images_read"] == 10
    # a resume counts only what is left for the progress bar (before: the done samples too)
    (root / "detections" / "rig.jsonl").write_text("".join(ln + "\n" for ln in
                                                         (root / "detections" / "rig.jsonl").read_text().splitlines()[:6]))
    counts = []
    real = D._Progress.__init__

    def spy(self, label, total, enabled, approx=False):
        counts.append(total)
        real(self, label, total, enabled, approx)
    monkeypatch.setattr(D._Progress, "__init__", spy)
    s = D.detect_scene(root, workers=1, progress=False, videos={"left": (str(path), 10.0)})
    assert s["cameras"]["rig"]["images_read"] == 4 and counts == [4], counts


def test_a_truncated_video_says_how_many_samples_it_gave(tmp_path):
    """A video cut short (a copy that did not finish): the samples it gives are detected, and the shortfall
    against the frame count of its header is reported (before: '2 images read' and nothing else)."""
    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    path = tmp_path / "left.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, SIZE)
    if not vw.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for i in range(20):
        vw.write(cv2.cvtColor(_img([(3, (60 + 5 * i, 100), 44)], i)[0], cv2.COLOR_GRAY2BGR))
    vw.release()
    data = path.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[:len(data) // 3])
    cap = cv2.VideoCapture(str(cut))
    promised = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    cap.release()
    if not promised or promised <= 0:
        pytest.skip("this OpenCV build gives no frame count for a truncated AVI")
    s = D.detect_scene(root, workers=1, progress=False, videos={"left": (str(cut), 10.0)})
    got = s["cameras"]["rig"]["images_read"]
    short = [x for x in s["cameras"]["rig"]["skipped"] if "the video ended after" in x["reason"]]
    if got >= promised:
        pytest.skip(f"the truncated AVI still gave all {got} frames")
    assert len(short) == 1 and f"of the {int(promised)} samples" in short[0]["reason"], s["cameras"]["rig"]["skipped"]


def test_video_errors(tmp_path):
    from stereobj_ba.errors import StereoObjBAError
    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    with pytest.raises(SceneFormatError, match="video file not found"):
        D.detect_scene(root, progress=False, videos={"left": (str(tmp_path / "none.mp4"), 5.0)})
    with pytest.raises(StereoObjBAError, match="not a camera"):
        D.detect_scene(root, progress=False, videos={"middle": (str(tmp_path / "none.mp4"), 5.0)})
    with pytest.raises(SceneFormatError, match="images"):
        D.detect_scene(root, progress=False)                 # neither images/ nor videos



# --------------------------------------------------------------------------- failures never lose detections
def _files(root: Path) -> dict:
    d = root / "detections"
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())} if d.is_dir() else {}


def _not_a_video(tmp_path) -> Path:
    p = tmp_path / "notes.py"
    p.write_text("print('not a video')\n")
    return p


@pytest.mark.parametrize("resume", [True, False])
def test_a_bad_video_fails_before_any_detection_or_write(tmp_path, monkeypatch, resume):
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    before = _files(root)
    assert before["rig.jsonl"]
    calls = []
    monkeypatch.setattr(D, "detect_tags", lambda *a, **k: calls.append(1) or [])
    bad = (str(_not_a_video(tmp_path)), 5.0)
    with pytest.raises(SceneFormatError, match="cannot open the video") as e:
        D.detect_scene(root, workers=1, progress=False, resume=resume, videos={"left": bad, "right": bad})
    assert e.value.file.endswith("notes.py")
    assert calls == [] and _files(root) == before        # rig.jsonl was left empty here before the fix

    fresh, _ = make_image_scene(tmp_path / "fresh")      # no earlier detections: none written at all
    with pytest.raises(SceneFormatError, match="cannot open the video"):
        D.detect_scene(fresh, workers=1, progress=False, videos={"left": bad, "right": bad})
    assert not (fresh / "detections").exists() and calls == []


def test_a_broken_later_detections_file_fails_before_any_detection(tmp_path, monkeypatch):
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    (root / "detections" / "static_1.jsonl").unlink()
    (root / "detections" / "rig.jsonl").write_text("{broken\n")
    calls = []
    monkeypatch.setattr(D, "detect_tags", lambda *a, **k: calls.append(1) or [])
    with pytest.raises(SceneFormatError) as e:
        D.detect_scene(root, workers=1, progress=False)
    assert e.value.file.endswith("rig.jsonl") and calls == []
    assert not (root / "detections" / "static_1.jsonl").exists()


def _fail_after(monkeypatch, n: int):
    """detect_tags raises (a bug, a crash) at its (n+1)-th call."""
    real, calls = D.detect_tags, []

    def fake(img, *a, **k):
        calls.append(1)
        if len(calls) > n:
            raise RuntimeError("boom")
        return real(img, *a, **k)
    monkeypatch.setattr(D, "detect_tags", fake)
    return calls


@pytest.mark.parametrize("fail_after", [0, 1, 5, 8])      # in static_1 (4 images), or in the rig (6)
def test_a_failed_no_resume_run_never_leaves_less_than_there_was(tmp_path, monkeypatch, fail_after):
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    before = _files(root)
    monkeypatch.setattr(D, "CHECKPOINT_S", 0.0)          # a checkpoint after every image
    _fail_after(monkeypatch, fail_after)
    with pytest.raises(RuntimeError, match="boom"):
        D.detect_scene(root, workers=1, progress=False, resume=False)
    # static_1 is replaced only once its detection finished (the same rows here); rig.jsonl not at all
    assert _files(root) == before


def test_an_interrupted_run_checkpoints_what_it_did_and_resumes(tmp_path, monkeypatch):
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    full = _files(root)
    (root / "detections" / "rig.jsonl").unlink()
    monkeypatch.setattr(D, "CHECKPOINT_S", 0.0)
    _fail_after(monkeypatch, 3)                          # static_1 is done: 3 rig images, then a failure
    with pytest.raises(RuntimeError):
        D.detect_scene(root, workers=1, progress=False)
    rows = [json.loads(x) for x in (root / "detections" / "rig.jsonl").read_text().splitlines()]
    assert sum(len(set(r) & {"left", "right"}) for r in rows) == 3
    monkeypatch.undo()
    s = D.detect_scene(root, workers=1, progress=False)
    assert s["cameras"]["rig"]["images_read"] == 3 and _files(root) == full

    fresh, _ = make_image_scene(tmp_path / "fresh")      # a failure before any result writes no file
    _fail_after(monkeypatch, 0)
    with pytest.raises(RuntimeError):
        D.detect_scene(fresh, workers=1, progress=False)
    assert _files(fresh) == {}


def test_a_fifo_is_skipped_not_read(tmp_path):
    import os
    import threading

    root, _ = make_image_scene(tmp_path / "s")
    fifo = root / "images" / "rig" / "left" / "000001.png"
    fifo.unlink()
    os.mkfifo(fifo)

    def unblock():          # without the fix the reader would wait forever for a writer: be one, late
        try:
            fd = os.open(fifo, os.O_WRONLY)
            os.close(fd)
        except OSError:
            pass
    t = threading.Timer(10.0, unblock)
    t.daemon = True
    t.start()
    try:
        s = D.detect_scene(root, workers=1, progress=False)
    finally:
        t.cancel()
    if t.is_alive():        # the writer is blocked in open(): a reader releases it
        os.close(os.open(fifo, os.O_RDONLY | os.O_NONBLOCK))
    reasons = {x["name"]: x["reason"] for x in s["cameras"]["rig"]["skipped"]}
    assert reasons["images/rig/left/000001.png"] == "not a regular file: a FIFO (named pipe)"
    rows = [json.loads(x) for x in (root / "detections" / "rig.jsonl").read_text().splitlines()]
    assert "left" not in rows[1] and "right" in rows[1]
    # and the reader itself refuses one that appears after the listing
    _, dets, err = D._detect_task(("k", str(fifo), None))
    assert dets is None and err == "not a regular file"


def test_targets_json_key_given_twice(tmp_path):
    p = tmp_path / "targets.json"
    p.write_text('{"board": [0, 5], "markers": [6, 9], "board": [0, 1]}')
    with pytest.raises(SceneFormatError) as e:
        D.load_targets(p)
    assert e.value.file == str(p) and e.value.key == "board" and "twice" in str(e.value)
    assert "\n" not in str(e.value)


def test_ffmpeg_messages_stay_off_stderr(tmp_path, capfd):
    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    capfd.readouterr()
    with pytest.raises(SceneFormatError, match="cannot open the video") as e:
        D.detect_scene(root, progress=False, videos={"left": (str(empty), 5.0)})
    out, err = capfd.readouterr()
    assert err == "" and out == ""                       # FFmpeg printed "moov atom not found" here
    assert e.value.file == str(empty) and "\n" not in str(e.value)


def test_cli_bad_video_is_one_line(tmp_path):
    import subprocess
    import sys

    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    r = subprocess.run([sys.executable, "-m", "stereobj_ba.cli", "detect", str(root), "--no-progress",
                        "--video", f"left={empty}"], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and "empty.mp4: cannot open the video" in r.stderr, r.stderr


def test_video_checked_up_front(tmp_path):
    from stereobj_ba.errors import StereoObjBAError
    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    path = tmp_path / "small.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    if not vw.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for _ in range(3):
        vw.write(np.zeros((48, 64, 3), np.uint8))
    vw.release()
    with pytest.raises(SceneFormatError, match="the video is 64x48, scene.json gives camera"):
        D.detect_scene(root, progress=False, videos={"left": (str(path), 5.0)})
    assert not (root / "detections").exists()
    # two videos for one camera (a command line may give a camera twice: pairs, not a dict)
    with pytest.raises(StereoObjBAError, match="has two videos") as e:
        D.detect_scene(root, progress=False, videos=[("left", (str(path), 5.0)), ("left", (str(tmp_path), 5.0))])
    assert str(path) in str(e.value) and str(tmp_path) in str(e.value)
    with pytest.raises(SceneFormatError, match="not a regular video file"):
        D.detect_scene(root, progress=False, videos=[("left", (str(tmp_path), 5.0))])

def test_linear_light_refit_removes_the_gamma_bias():
    """Blur in linear light then the sRGB curve (a camera) pulls edge-fitted corners inward; the default
    hybrid re-fits them in linear light."""
    rng = np.random.default_rng(21)
    errs = {"hybrid": [], "raw": []}
    for k in range(6):
        tags = [(i, D.square_homography((70 + 120 * i, 90), float(rng.uniform(30, 70)), rng.uniform(0, 6.3),
                                        tilt=rng.uniform(-0.2, 0.2, 2))) for i in range(4)]
        img = D.render_tags((180, 520), tags, blur_px=1.0, noise_std=2.0, rng=rng, encoding="srgb")
        for name, kw in (("hybrid", {}), ("raw", {"linear_refine": False})):
            dets = D.detect_tags(img, **kw)
            for tid, H in tags:
                d = _one(dets, tid)
                errs[name] += list(np.linalg.norm(d.corners - D.homography_corners(H), axis=1))
    assert np.median(errs["raw"]) > 0.3                  # the bias exists on camera-like images
    assert np.median(errs["hybrid"]) < 0.15              # and the re-fit removes it


def test_a_no_resume_run_that_reads_no_image_keeps_the_earlier_file(tmp_path):
    import cv2
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    before = _files(root)
    assert before["static_1.jsonl"]
    for p in (root / "images" / "static_1").iterdir():   # every image now the wrong size: all skipped
        if p.suffix == ".png":
            img = cv2.imread(str(p))
            cv2.imwrite(str(p), img[: img.shape[0] // 2, : img.shape[1] // 2])
    with pytest.raises(StereoObjBAError, match="no image of camera static_1 could be read"):   # (was exit 0)
        D.detect_scene(root, workers=1, progress=False, resume=False)
    assert _files(root)["static_1.jsonl"] == before["static_1.jsonl"]


def test_a_no_resume_run_reports_the_earlier_frames_it_no_longer_lists(tmp_path):
    from click.testing import CliRunner

    from stereobj_ba.cli import main
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    frames = sorted(json.loads(x)["frame"] for x in _files(root)["static_1.jsonl"].splitlines())
    gone = frames[:2]
    for f in gone:
        (root / "images" / "static_1" / f"{f:06d}.png").unlink()
    r = CliRunner().invoke(main, ["detect", str(root), "--workers", "1", "--no-progress", "--no-resume"])
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if x.startswith("static_1:"))
    assert f"2 frames of the earlier file are no longer listed in full (no image of theirs read now: missing, unreadable or outside targets.json; first: {gone[0]}, " \
           f"{gone[1]})" in line
    left = sorted(json.loads(x)["frame"] for x in _files(root)["static_1.jsonl"].splitlines())
    assert left == frames[2:]
    # resuming keeps what the file lists, so nothing is reported dropped
    s = D.detect_scene(root, workers=1, progress=False)
    assert "earlier_frames_dropped" not in s["cameras"]["static_1"]
    # one view of a rig frame gone: that frame is no longer listed in full
    (root / "images" / "rig" / "right" / "000001.png").unlink()
    s = D.detect_scene(root, workers=1, progress=False, resume=False)
    assert s["cameras"]["rig"]["earlier_frames_dropped"] == [1]
    # no usable image name at all: the file is left as it was, and nothing is reported dropped from it
    before = _files(root)["static_1.jsonl"]
    for p in (root / "images" / "static_1").glob("*.png"):
        p.rename(p.with_name("img_" + p.name))
    s = D.detect_scene(root, workers=1, progress=False, resume=False)
    assert "earlier_frames_dropped" not in s["cameras"]["static_1"]
    assert _files(root)["static_1.jsonl"] == before


def test_resume_reads_rows_split_as_the_loaders_split_them(tmp_path):
    """An extension string holding U+2028 is text inside one line, for the resume reader too."""
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    p = root / "detections" / "static_1.jsonl"
    lines = p.read_text().split("\n")
    row = json.loads(lines[0])
    row["note"] = "a\u2028b"
    lines[0] = json.dumps(row, ensure_ascii=False)
    p.write_text("\n".join(lines), encoding="utf-8")
    assert "\u2028" in p.read_text(encoding="utf-8")
    s = D.detect_scene(root, workers=1, progress=False)
    assert s["cameras"]["static_1"]["already_done"] == len([x for x in lines if x.strip()])


def test_a_scene_without_rig_images_says_so(tmp_path):
    # it exited 0 with no rig.jsonl and not a word, and the solve then failed on the missing file
    import shutil
    root, _ = make_image_scene(tmp_path / "s")
    shutil.rmtree(root / "images" / "rig")
    s = D.detect_scene(root, workers=1, progress=False)
    assert any("no rig frames are detected" in n for n in s["notes"])
    assert not (root / "detections" / "rig.jsonl").exists()


def test_a_static_camera_without_images_says_so(tmp_path):
    # it was passed over without a word (exit 0), and the solve then failed on the missing file
    root, _ = make_image_scene(tmp_path / "s")                         # images of static_1 and the rig only
    assert not (root / "images" / "static_2").exists()
    s = D.detect_scene(root, workers=1, progress=False)
    assert "static_2" not in s["cameras"] and not (root / "detections" / "static_2.jsonl").exists()
    assert [n for n in s["notes"] if "static_2" in n] == [
        "images/static_2/: no images and no --video: nothing detected for static camera 'static_2', and a scene "
        "needs detections/static_2.jsonl to be solved"]
    (root / "detections" / "static_2.jsonl").write_text("")            # detected before, by another tool say
    s = D.detect_scene(root, workers=1, progress=False)
    assert any("static_2.jsonl from before is kept" in n for n in s["notes"])


def test_no_tag_of_the_scenes_family_names_the_family_found(tmp_path):
    """Images of 36h11 tags under a scene.json saying tag25h9: no tag anywhere, and the note says which family
    the images hold (exact codes only: tag16h5's decoder reads 36h11 tags as its own with corrected bits)."""
    root, _ = make_image_scene(tmp_path / "s")
    d = json.loads((root / "scene.json").read_text())
    d["tag_family"] = "tag25h9"
    (root / "scene.json").write_text(json.dumps(d))
    s = D.detect_scene(root, workers=1, progress=False)
    assert not any(c["tags_found"] for c in s["cameras"].values())
    note = [n for n in s["notes"] if n.startswith("no tag25h9 tag in any detections file")]
    assert len(note) == 1 and re.search(r"\d+ tag36h11 tags in [1-4] of the 4 images checked", note[0]), note
    assert "tag16h5" not in note[0]
    d["tag_family"] = "tag36h11"                                       # the right family: no such note
    (root / "scene.json").write_text(json.dumps(d))
    s = D.detect_scene(root, workers=1, progress=False, resume=False)
    assert not any("tag in any detections file" in n for n in s["notes"])
    # a resume that reads only tagless new frames, in a scene whose files hold tags: no note either
    blank = np.full((240, 320), 200, np.uint8)
    for view in ("left", "right"):
        cv2.imwrite(str(root / "images" / "rig" / view / "000077.png"), blank)
    s = D.detect_scene(root, workers=1, progress=False)
    assert s["cameras"]["rig"]["images_read"] == 2 and s["cameras"]["rig"]["tags_found"] == 0
    assert not any("tag in any detections file" in n for n in s["notes"])
    # an image the note cannot decode (a PNG header past OpenCV's pixel limit) is passed over, not a traceback
    d["tag_family"] = "tag25h9"
    (root / "scene.json").write_text(json.dumps(d))
    bomb = root / "images" / "static_1" / "000000.png"
    data = bytearray(bomb.read_bytes())
    data[16:24] = (50000).to_bytes(4, "big") * 2                        # IHDR width, height
    bomb.write_bytes(bytes(data))
    s = D.detect_scene(root, workers=1, progress=False, resume=False)
    assert any(n.startswith("no tag25h9 tag in any detections file") for n in s["notes"])


def test_resume_reads_a_file_that_starts_with_a_bom(tmp_path):
    # the loaders accept a BOM; the resume reader raised JSONDecodeError (a traceback) on it
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    p = root / "detections" / "static_1.jsonl"
    n = len([x for x in p.read_text().split("\n") if x.strip()])
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    s = D.detect_scene(root, workers=1, progress=False)
    assert s["cameras"]["static_1"]["already_done"] == n


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """The JPEG with an APP1 EXIF segment holding only an Orientation tag (0x0112)."""
    import struct
    tiff = b"MM\x00*" + struct.pack(">I", 8) + struct.pack(">H", 1) + struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) \
        + struct.pack(">I", 0)
    app1 = b"Exif\x00\x00" + tiff
    assert jpeg[:2] == b"\xff\xd8"
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


def test_pixels_are_read_as_stored_whatever_the_exif_orientation(tmp_path):
    """A JPEG whose EXIF says 'rotated 180 degrees': its corners are the stored pixels' (the camera model's), not
    those of the image turned upright (before: every corner 300-1,100 px off, no warning)."""
    root, truth = make_image_scene(tmp_path / "s")
    left = root / "images" / "rig" / "left"
    img = cv2.imread(str(left / "000000.png"), cv2.IMREAD_GRAYSCALE)
    (left / "000000.png").unlink()
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 97])
    data = _with_exif_orientation(buf.tobytes(), 3)
    plain = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    turned = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)   # OpenCV's default: turned
    assert np.array_equal(turned, plain[::-1, ::-1])
    (left / "000000.jpg").write_bytes(data)
    D.detect_scene(root, workers=1, progress=False)
    rig = load_rig_detections(root / "detections" / "rig.jsonl")
    sel = (rig.frame == 0) & (rig.view == LEFT)
    assert set(rig.tag[sel].tolist()) == set(truth[("rig", "left", 0)])
    for t, c in zip(rig.tag[sel], rig.corners[sel]):
        assert np.abs(c - truth[("rig", "left", 0)][int(t)]).max() < 1.0


def test_a_frame_number_over_the_readers_limit_is_skipped_not_written(tmp_path):
    """detect wrote frame 10,000,000 into rig.jsonl, which every reader (detect's resume, solve) then refused."""
    import shutil as sh
    root, _ = make_image_scene(tmp_path / "s")
    for view in ("left", "right"):
        sh.copy(root / "images" / "rig" / view / "000000.png", root / "images" / "rig" / view / "10000000.png")
    s = D.detect_scene(root, workers=1, progress=False)
    reasons = {x["name"]: x["reason"] for x in s["cameras"]["rig"]["skipped"]}
    assert "over the largest frame number" in reasons["images/rig/left/10000000.png"]
    rig = load_rig_detections(root / "detections" / "rig.jsonl")
    assert 10_000_000 not in rig.frame_numbers.tolist()
    D.detect_scene(root, workers=1, progress=False)            # the resume reads its own file back


def test_an_image_whose_decoder_raises_is_skipped(tmp_path):
    """A PNG header claiming 60000 x 60000 pixels makes cv2.imdecode raise, not return None: skipped, not a
    traceback that stops the run."""
    import struct
    import zlib

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    w = 60000
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, w, 8, 0, 0, 0, 0)) \
        + chunk(b"IDAT", zlib.compress(b"".join(b"\x00" + b"\x80" * w for _ in range(4)))) + chunk(b"IEND", b"")
    root, _ = make_image_scene(tmp_path / "s")
    (root / "images" / "rig" / "left" / "000003.png").write_bytes(png)
    s = D.detect_scene(root, workers=1, progress=False)
    reasons = {x["name"]: x["reason"] for x in s["cameras"]["rig"]["skipped"]}
    assert reasons["images/rig/left/000003.png"].startswith("cannot decode")
    assert s["cameras"]["rig"]["images_read"] >= 5


def test_a_rig_file_the_run_did_not_cover_is_not_read_back(tmp_path):
    """Static images only and a broken earlier rig.jsonl: the run succeeds (before: the static files were
    rewritten, then the valid-frame count read rig.jsonl and the run failed, exit 2)."""
    import shutil as sh
    root, _ = make_image_scene(tmp_path / "s")
    sh.rmtree(root / "images" / "rig")
    (root / "detections").mkdir(exist_ok=True)
    (root / "detections" / "rig.jsonl").write_text('{"frame": 1, "left": {"1": [[1, 2], [3, 4]]}}\n')
    s = D.detect_scene(root, workers=1, progress=False)
    assert "rig_valid_frames" not in s and "static_1" in s["cameras"]


def test_detect_counts_valid_frames_by_the_given_recipe_and_names_duplicate_ids(tmp_path):
    from click.testing import CliRunner

    from stereobj_ba.cli import main
    root, _ = make_image_scene(tmp_path / "s")
    left = root / "images" / "rig" / "left" / "000000.png"
    img = cv2.imread(str(left))
    img[150:210, 240:300] = img[40:100, 40:100]                  # tag 3 a second time
    cv2.imwrite(str(left), img)
    strict = tmp_path / "strict.toml"
    strict.write_text('name = "strict"\n[valid_frames]\nmin_markers = 3\nmin_corners = 100\n')
    r = CliRunner().invoke(main, ["detect", str(root), "--workers", "1", "--no-progress", "--graph", str(strict)])
    assert r.exit_code == 0, r.output
    assert "pass the valid-frame rule (>= 3 markers or >= 100 marker corners)" in r.output
    assert "showed a tag id twice" in r.output and "images/rig/left/000000.png (id 3)" in r.output
    r = CliRunner().invoke(main, ["detect", str(root), "--workers", "1", "--no-progress", "--graph", "nope"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1


def test_a_resume_follows_targets_json_as_it_is_now(tmp_path):
    """Frames already detected keep their tags but take the target targets.json now gives them; a frame now
    outside every range is dropped, as its image is skipped (before: both kept their old label, and solve used
    it)."""
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    path = root / "detections" / "static_1.jsonl"
    before = {r["frame"]: r for r in map(json.loads, path.read_text().splitlines())}
    assert before[1]["target"] == "board" and 3 in before
    (root / "images" / "static_1" / "targets.json").write_text(json.dumps({"board": [0, 0], "markers": [1, 2]}))
    s = D.detect_scene(root, workers=1, progress=False)
    st = s["cameras"]["static_1"]
    assert st["retargeted"] == [1] and st["dropped_outside_ranges"] == [3] and st["images_read"] == 0
    after = {r["frame"]: r for r in map(json.loads, path.read_text().splitlines())}
    assert sorted(after) == [0, 1, 2] and after[1]["target"] == "markers" and after[1]["tags"] == before[1]["tags"]
    static = load_static_detections(path, "static_1")
    assert set(static.frame_numbers.tolist()) == {0, 1, 2}


def test_a_second_detect_of_one_scene_is_refused_while_one_runs(tmp_path, monkeypatch):
    """Two detects of one scene would each rewrite the files from the rows they had read, the last one dropping
    the other's frames, and a `simulate --overwrite` of the scene meanwhile would mix two scenes: all hold the
    scene directory's lock, and the second is refused at once, naming the scene."""
    from stereobj_ba.errors import StereoObjBAError
    from stereobj_ba.io.atomic import dir_lock
    root, _ = make_image_scene(tmp_path / "s")
    with dir_lock(root, wait_s=0, doing="writing a scene there"):     # what simulate holds
        with pytest.raises(StereoObjBAError, match=str(root)):
            D.detect_scene(root, workers=1, progress=False)
    assert not (root / "detections").exists()

    def interrupted(*a, **k):       # Ctrl-C before anything was written: the lock's detections/ goes too
        raise KeyboardInterrupt
    monkeypatch.setattr(D, "_run_stream", interrupted)
    with pytest.raises(KeyboardInterrupt):
        D.detect_scene(root, workers=1, progress=False)
    assert not (root / "detections").exists()
    monkeypatch.undo()
    D.detect_scene(root, workers=1, progress=False)
    assert (root / "detections" / "rig.jsonl").exists()


@pytest.mark.parametrize("bits", [16, 12, 10])
def test_16_bit_pngs_keep_their_contrast(tmp_path, bits):
    """10- and 12-bit data in 16-bit PNGs (machine-vision cameras): the tags are found as in the 8-bit image
    (before: 10-bit frames came out black, recorded as done with no tags)."""
    root, truth = make_image_scene(tmp_path / "s")
    left = root / "images" / "rig" / "left" / "000000.png"
    img8 = cv2.imread(str(left), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(left), (img8.astype(np.uint16) << (bits - 8)))
    assert cv2.imread(str(left), cv2.IMREAD_ANYDEPTH).dtype == np.uint16
    D.detect_scene(root, workers=1, progress=False)
    rig = load_rig_detections(root / "detections" / "rig.jsonl")
    sel = (rig.frame == 0) & (rig.view == LEFT)
    assert set(rig.tag[sel].tolist()) == set(truth[("rig", "left", 0)])


@pytest.mark.parametrize("fps,native", [(4.0, 10.0), (10.0, 10.0), (20.0, 10.0), (30.0, 29.97), (15.0, 29.97),
                                        (3.0, 60.0), (7.0, 25.0)])
def test_the_resume_check_predicts_the_sampling_exactly(fps, native):
    """_video_frame_of_sample is the frame _video_samples' loop takes for each sample (before: the check assumed
    fps <= the video's rate, so a 29.97 fps video at --fps 30 was refused on every resume past ~33 s)."""
    taken, k = [], 0
    for i in range(5000):                       # _video_samples' loop over the video's frames
        if i / native + 1e-9 < k / fps:
            continue
        taken.append(i)
        k += 1
    assert [D._video_frame_of_sample(j, fps, native) for j in range(len(taken))] == taken


def test_rig_videos_of_two_rates_resume(tmp_path):
    """A rig row's one stamp is its left view's: a right video of another frame rate must not fail the resume."""
    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    paths = {}
    for view, rate in (("left", 10.0), ("right", 30.0)):
        paths[view] = tmp_path / f"{view}.avi"
        vw = cv2.VideoWriter(str(paths[view]), cv2.VideoWriter_fourcc(*"MJPG"), rate, SIZE)
        if not vw.isOpened():
            pytest.skip("this OpenCV build cannot write MJPG video")
        for i in range(int(rate)):
            vw.write(cv2.cvtColor(_img([(3, (60 + 100 * i / rate, 100), 44)], i)[0], cv2.COLOR_GRAY2BGR))
        vw.release()
    vids = {v: (str(p), 3.0) for v, p in paths.items()}
    s = D.detect_scene(root, workers=1, progress=False, videos=vids)
    assert s["cameras"]["rig"]["images_read"] == 6
    s = D.detect_scene(root, workers=1, progress=False, videos=vids)
    assert s["cameras"]["rig"]["images_read"] == 0 and s["cameras"]["rig"]["already_done"] == 6
    vids20 = {"left": (str(paths["left"]), 20.0)}                # above the left video's 10 fps: every frame
    D.detect_scene(root, workers=1, progress=False, videos=vids20, resume=False)
    s = D.detect_scene(root, workers=1, progress=False, videos=vids20)
    assert s["cameras"]["rig"]["images_read"] == 0 and s["cameras"]["rig"]["already_done"] == 10


def test_a_resume_with_another_detector_is_refused_not_mixed(tmp_path):
    # the files recorded nothing of what made them: a resume with the default after an OpenCV run mixed the
    # two in one file (0.75 px median corner error against 0.13 px for the default alone)
    root, _ = make_image_scene(tmp_path / "s")
    (root / "images" / "static_1" / "000001.png").rename(tmp_path / "later.png")      # detected later
    D.detect_scene(root, detector="opencv", workers=1, progress=False)
    made = json.loads((root / "detections" / "detect.json").read_text())
    assert made["files"]["static_1.jsonl"]["detector"] == "opencv" and set(made["files"]) == {"static_1.jsonl", "rig.jsonl"}
    (tmp_path / "later.png").rename(root / "images" / "static_1" / "000001.png")
    before = _files(root)
    with pytest.raises(StereoObjBAError, match="static_1.jsonl: its frames were detected with detector 'opencv'.*"
                                                   "--no-resume"):
        D.detect_scene(root, workers=1, progress=False)
    assert _files(root) == before
    s = D.detect_scene(root, detector="opencv", workers=1, progress=False)          # the same: resumed
    assert s["cameras"]["static_1"]["images_read"] == 1
    D.detect_scene(root, workers=1, progress=False, resume=False)                   # all again, by the default
    assert {v["detector"] for v in json.loads((root / "detections" / "detect.json").read_text())["files"].values()} \
        == {"hybrid"}
    (root / "detections" / "detect.json").unlink()                                   # e.g. simulate's detections
    s = D.detect_scene(root, detector="apriltag3", workers=1, progress=False)
    assert any("no record of the detector" in n for n in s["notes"])
    # ... and stays unrecorded: its rows are not all apriltag3's (a record would refuse their own detector)
    assert not (root / "detections" / "detect.json").exists()


def test_a_run_failing_between_a_detections_file_and_its_record_leaves_no_wrong_record(tmp_path, monkeypatch):
    # the file was renamed into place with OpenCV's rows and detect.json still said "hybrid": a default resume
    # then passed the check and mixed the two
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)

    def full(self, name):
        raise StereoObjBAError(f"{self.path}: cannot write (No space left on device)")

    monkeypatch.setattr(D._Provenance, "record", full)
    with pytest.raises(StereoObjBAError, match="No space left"):
        D.detect_scene(root, detector="opencv", workers=1, progress=False, resume=False)
    monkeypatch.undo()
    files = json.loads((root / "detections" / "detect.json").read_text())["files"]
    assert "static_1.jsonl" not in files                     # no record, rather than a wrong one
    s = D.detect_scene(root, workers=1, progress=False)
    assert any("static_1.jsonl: no record of the detector" in n for n in s["notes"])


def test_a_rig_with_one_view_a_video_and_the_other_images_is_refused(tmp_path):
    # the video's samples are numbered 0, 1, ... at --fps and the images by their names: rows paired the left
    # of one moment with the right of another, silently
    root, _ = make_image_scene(tmp_path / "s")
    with pytest.raises(StereoObjBAError, match="left view is a video .* right view images .*--video right=PATH"):
        D.detect_scene(root, workers=1, progress=False, videos={"left": (str(_not_a_video(tmp_path)), 5.0)})
    assert not (root / "detections").exists()


def test_a_no_resume_run_drops_the_earlier_frames_outside_every_range_as_a_resume_does(tmp_path):
    # every earlier frame now outside targets.json: --no-resume kept the file, old labels and all, where a
    # resume drops them
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    assert _files(root)["static_1.jsonl"]
    (root / "images" / "static_1" / "targets.json").write_text(json.dumps({"board": [100, 101], "markers": [102, 103]}))
    s = D.detect_scene(root, workers=1, progress=False, resume=False)
    assert "kept_earlier" not in s["cameras"]["static_1"] and _files(root)["static_1.jsonl"] == b""


def test_a_resume_detects_again_an_image_another_file_replaced(tmp_path):
    # a resume took every listed frame as done: an image overwritten by another kept the first one's corners
    import os
    root, truth = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    p0, p1 = root / "images" / "static_1" / "000000.png", root / "images" / "static_1" / "000003.png"
    p0.write_bytes(p1.read_bytes())                      # frame 0's image is now frame 3's (markers)
    os.utime(p0, ns=(p0.stat().st_atime_ns, p0.stat().st_mtime_ns + 10**9))
    s = D.detect_scene(root, workers=1, progress=False)
    cam = s["cameras"]["static_1"]
    assert cam["images_read"] == 1 and cam["replaced"] == ["images/static_1/000000.png"]
    row0 = next(json.loads(x) for x in _files(root)["static_1.jsonl"].splitlines() if json.loads(x)["frame"] == 0)
    row3 = next(json.loads(x) for x in _files(root)["static_1.jsonl"].splitlines() if json.loads(x)["frame"] == 3)
    assert set(row0["tags"]) == set(row3["tags"])        # the new image's tags (frame 0 keeps its target)
    s = D.detect_scene(root, workers=1, progress=False)  # and then it is done
    assert s["cameras"]["static_1"]["images_read"] == 0 and "replaced" not in s["cameras"]["static_1"]


def test_an_unreadable_detect_record_is_no_record(tmp_path):
    # it was "resumed as if this run's" and then rewritten as this run's, for rows of any detector
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    (root / "detections" / "detect.json").write_text("{broken")
    s = D.detect_scene(root, detector="opencv", workers=1, progress=False)
    assert sum("no record of the detector" in n for n in s["notes"]) == 2
    assert (root / "detections" / "detect.json").read_text() == "{broken"
    D.detect_scene(root, detector="opencv", workers=1, progress=False, resume=False)      # all of it again: recorded
    made = json.loads((root / "detections" / "detect.json").read_text())["files"]
    assert {v["detector"] for v in made.values()} == {"opencv"}


# --------------------------------------------------------------------------- sources, rates, unreadable cameras
def _video(path: Path, rate: float, n: int) -> Path:
    """An MJPG .avi of n frames at ``rate`` fps, SIZE, tag 3 moving (skips the test where OpenCV cannot write it)."""
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), rate, SIZE)
    if not vw.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for i in range(n):
        vw.write(cv2.cvtColor(_img([(3, (60 + 150 * i / n, 100), 44)], i)[0], cv2.COLOR_GRAY2BGR))
    vw.release()
    return path


def _static_video_scene(root: Path) -> Path:
    write_scene(root, {"scene.json": _scene_json()})
    (root / "images" / "static_1").mkdir(parents=True)
    (root / "images" / "static_1" / "targets.json").write_text(json.dumps({"board": [0, 100]}))
    return root


def test_a_static_video_resumed_at_another_fps_is_refused(tmp_path):
    """A static camera's rows have no stamp: the resume check passed any --fps, and the file mixed two samplings
    under one frame numbering. detect.json now records each view's source."""
    from click.testing import CliRunner

    from stereobj_ba.cli import main
    root = _static_video_scene(tmp_path / "s")
    path = _video(tmp_path / "s1.avi", 10.0, 10)
    s = D.detect_scene(root, workers=1, progress=False, videos={"static_1": (str(path), 5.0)})
    assert s["cameras"]["static_1"]["images_read"] == 5
    made = json.loads((root / "detections" / "detect.json").read_text())["files"]["static_1.jsonl"]
    assert made["sources"] == {"tags": {"video": str(path.resolve()), "fps": 5.0}}
    s = D.detect_scene(root, workers=1, progress=False, videos={"static_1": (str(path), 5.0)})    # same: resumed
    assert s["cameras"]["static_1"]["images_read"] == 0 and s["cameras"]["static_1"]["already_done"] == 5
    before = _files(root)
    with pytest.raises(SceneFormatError, match=r"static_1.jsonl: its tags were detected from the video .*s1.avi at "
                                               r"--fps 5, this run reads .* at --fps 10.*--fps 5.*--no-resume") as e:
        D.detect_scene(root, workers=1, progress=False, videos={"static_1": (str(path), 10.0)})
    assert e.value.file.endswith("detect.json") and e.value.key == "files.static_1.jsonl.sources.tags.fps"
    assert _files(root) == before
    r = CliRunner().invoke(main, ["detect", str(root), "--workers", "1", "--no-progress", "--fps", "10",
                                  "--video", f"static_1={path}"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1 and "--no-resume" in r.output, r.output
    other = _video(tmp_path / "other.avi", 10.0, 10)         # another video at the same rate: refused too
    with pytest.raises(SceneFormatError, match="other.avi") as e:
        D.detect_scene(root, workers=1, progress=False, videos={"static_1": (str(other), 5.0)})
    assert e.value.key == "files.static_1.jsonl.sources.tags.video"
    s = D.detect_scene(root, workers=1, progress=False, videos={"static_1": (str(path), 10.0)}, resume=False)
    assert s["cameras"]["static_1"]["images_read"] == 10
    made = json.loads((root / "detections" / "detect.json").read_text())["files"]["static_1.jsonl"]
    assert made["sources"]["tags"]["fps"] == 10.0


def test_a_rig_detected_from_images_is_not_resumed_from_videos(tmp_path):
    """Rig frames detected from images/ (no stamps), then resumed from --video: the video's samples 0, 1, ... were
    added to the image frames of those numbers."""
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    made = json.loads((root / "detections" / "detect.json").read_text())["files"]["rig.jsonl"]
    assert made["sources"] == {"left": {"images": "images/rig/left"}, "right": {"images": "images/rig/right"}}
    vids = {v: (str(_video(tmp_path / f"{v}.avi", 10.0, 10)), 5.0) for v in ("left", "right")}
    before = _files(root)
    with pytest.raises(SceneFormatError, match=r"rig.jsonl: its left views were detected from the images of "
                                               r"images/rig/left/, this run reads the video .*left.avi") as e:
        D.detect_scene(root, workers=1, progress=False, videos=vids)
    assert e.value.key == "files.rig.jsonl.sources.left" and "\n" not in str(e.value)
    assert _files(root) == before
    s = D.detect_scene(root, workers=1, progress=False, videos=vids, resume=False)
    assert s["cameras"]["rig"]["images_read"] == 10
    # and back: the video's samples are not resumed from the images either
    with pytest.raises(SceneFormatError, match="this run reads the images of images/rig/left/"):
        D.detect_scene(root, workers=1, progress=False)


def test_a_record_without_sources_is_resumed_with_a_note(tmp_path):
    # an older detect's detect.json: no "sources" (optional), so nothing to check against
    root, _ = make_image_scene(tmp_path / "s")
    D.detect_scene(root, workers=1, progress=False)
    p = root / "detections" / "detect.json"
    d = json.loads(p.read_text())
    for v in d["files"].values():
        del v["sources"]
    p.write_text(json.dumps(d))
    s = D.detect_scene(root, workers=1, progress=False)
    assert any("does not say which images or video" in n for n in s["notes"])
    assert "sources" in json.loads(p.read_text())["files"]["rig.jsonl"]


def test_rig_videos_of_two_rates_above_the_lower_rate_are_refused(tmp_path):
    """Above a video's rate its frames are taken one by one, numbered by frame: with a 10 and a 30 fps video at
    --fps 20, rig frame 10 paired the left video's 1.0 s with the right video's 0.33 s."""
    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    paths = {"left": _video(tmp_path / "left.avi", 10.0, 10), "right": _video(tmp_path / "right.avi", 30.0, 30)}
    with pytest.raises(StereoObjBAError, match=r"different frame rates \(left .*left.avi: 10 fps, right .*: 30 fps\), "
                                                r"and --fps 20 is above the lower one.*--fps 10 or less") as e:
        D.detect_scene(root, workers=1, progress=False, videos={v: (str(p), 20.0) for v, p in paths.items()})
    assert "\n" not in str(e.value) and not (root / "detections").exists()
    s = D.detect_scene(root, workers=1, progress=False, videos={v: (str(p), 10.0) for v, p in paths.items()})
    rows = [json.loads(x) for x in (root / "detections" / "rig.jsonl").read_text().splitlines()]
    assert s["cameras"]["rig"]["images_read"] == 20 and [r["stamp"] for r in rows] == pytest.approx(
        [k / 10 for k in range(10)])
    with pytest.raises(StereoObjBAError, match="sampled at different rates"):      # the library takes one per video
        D.detect_scene(root, workers=1, progress=False, videos={"left": (str(paths["left"]), 5.0),
                                                                "right": (str(paths["right"]), 10.0)})


@pytest.mark.parametrize("fps,native,n", [(15.0, 29.97, 30), (15.0, 29.97, 300), (4.0, 10.0, 10), (10.0, 10.0, 7),
                                          (20.0, 10.0, 9), (30.0, 29.97, 1000), (7.0, 25.0, 101), (3.0, 60.0, 1)])
def test_the_promised_sample_count_is_the_sampling_rules(fps, native, n):
    """The count the truncation check compares with is what _video_samples' rule gives for n frames (before:
    ceil(n * fps / native), one more for a complete 29.97 fps video at --fps 15)."""
    k = 0
    while D._video_frame_of_sample(k, fps, native) < n:
        k += 1
    assert D._samples_in(n, fps, native) == k


def test_a_complete_29_97_fps_video_is_not_reported_truncated(tmp_path):
    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    path = _video(tmp_path / "left.avi", 29.97, 30)
    cap = cv2.VideoCapture(str(path))
    native, n = cap.get(cv2.CAP_PROP_FPS), cap.get(cv2.CAP_PROP_FRAME_COUNT)
    cap.release()
    if abs(native - 29.97) > 1e-3 or n != 30:
        pytest.skip(f"this OpenCV build reads the AVI back as {native} fps, {n} frames")
    s = D.detect_scene(root, workers=1, progress=False, videos={"left": (str(path), 15.0)})
    assert s["cameras"]["rig"]["images_read"] == 15
    assert not [x for x in s["cameras"]["rig"]["skipped"] if "truncated" in x["reason"]], s["cameras"]["rig"]["skipped"]


def _shrink(folder: Path, names=None) -> None:
    for p in sorted(folder.glob("*.png")):
        if names is None or p.name in names:
            img = cv2.imread(str(p))
            if img is not None:         # (make_image_scene's corrupt one stays corrupt)
                cv2.imwrite(str(p), img[: img.shape[0] // 2, : img.shape[1] // 2])


def test_a_camera_none_of_whose_images_can_be_read_is_an_error(tmp_path):
    """Every image of a camera the wrong size for scene.json: detect wrote an empty file and exited 0, so
    `detect && solve` went on."""
    from click.testing import CliRunner

    from stereobj_ba.cli import main
    root, _ = make_image_scene(tmp_path / "s")
    _shrink(root / "images" / "static_1")
    with pytest.raises(StereoObjBAError, match=r"no image of camera static_1 could be read \(4 tried; the first, "
                                                r"images/static_1/000000.png: image is 160x120, scene.json gives its "
                                                r"camera 320x240\); .*static_1.jsonl left as it was") as e:
        D.detect_scene(root, workers=1, progress=False)
    assert "\n" not in str(e.value) and not (root / "detections" / "static_1.jsonl").exists()
    r = CliRunner().invoke(main, ["detect", str(root), "--workers", "1", "--no-progress"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1 and "no image of camera static_1" in r.output

    fresh, _ = make_image_scene(tmp_path / "rig")            # one rig view unreadable: named, the other kept
    _shrink(fresh / "images" / "rig" / "right")
    with pytest.raises(StereoObjBAError, match=r"no image of camera right \(rig right\) could be read .*"
                                                r"rig.jsonl has the left views read, for a resume"):
        D.detect_scene(fresh, workers=1, progress=False)
    rows = [json.loads(x) for x in (fresh / "detections" / "rig.jsonl").read_text().splitlines()]
    assert all("right" not in r for r in rows) and sum("left" in r for r in rows) == 4


def test_images_per_s_counts_only_the_images_read(tmp_path, monkeypatch):
    import time
    root, _ = make_image_scene(tmp_path / "s")
    _shrink(root / "images" / "static_1", {"000000.png", "000001.png"})      # 2 of 4 skipped, 2 read
    monkeypatch.setattr(D, "detect_tags", lambda *a, **k: time.sleep(0.15) or [])
    s = D.detect_scene(root, workers=1, progress=False)
    c = s["cameras"]["static_1"]
    assert c["images_read"] == 2 and len([x for x in c["skipped"] if "160x120" in x["reason"]]) == 2
    assert c["images_per_s"] * c["seconds"] == pytest.approx(2, rel=0.1)      # before: 4 (the skipped counted)


def test_empty_video_path_and_infinite_fps_messages(tmp_path):
    from click.testing import CliRunner

    from stereobj_ba.cli import main
    root = write_scene(tmp_path / "v", {"scene.json": _scene_json()})
    with pytest.raises(StereoObjBAError, match="the video's path is empty"):     # was "not a regular video file"
        D.detect_scene(root, progress=False, videos={"left": ("", 5.0)})
    for fps in (float("inf"), float("nan")):                                      # was "must be positive"
        with pytest.raises(StereoObjBAError, match="fps must be a finite number"):
            D.detect_scene(root, progress=False, videos={"left": (str(tmp_path), fps)})
    r = CliRunner().invoke(main, ["detect", str(root), "--no-progress", "--video", "left="])
    assert r.exit_code == 2 and "the path is empty" in r.output and len(r.output.strip().splitlines()) == 1, r.output
    r = CliRunner().invoke(main, ["detect", str(root), "--no-progress", "--video", f"left={tmp_path}", "--fps", "inf"])
    assert r.exit_code == 2 and "--fps" in r.output and "finite" in r.output, r.output


def test_the_module_example_reads_pixels_as_detect_does():
    # cv2.imread("frame.png") applies a JPEG's EXIF orientation; detect reads with IMREAD_IGNORE_ORIENTATION
    example = [ln for ln in D.__doc__.splitlines() if "detect_tags(cv2.imread(" in ln]
    assert example and all("IMREAD_IGNORE_ORIENTATION" in ln for ln in example)


def test_detect_tags_from_two_threads_gives_what_one_thread_gives():
    """One AprilTag 3 detector shared by two threads had crashed the process (a segmentation fault)."""
    from concurrent.futures import ThreadPoolExecutor
    paths = sorted((Path(__file__).resolve().parents[1] / "data_samples" / "rendered" / "images" / "rig"
                    ).glob("*/*.jpg"))[:12]
    assert len(paths) == 12
    imgs = [cv2.imread(str(p), cv2.IMREAD_IGNORE_ORIENTATION) for p in paths]

    def run(im):
        return sorted((t.id, t.corners.round(6).tobytes()) for t in D.detect_tags(im))
    ref = [run(im) for im in imgs]
    assert sum(map(len, ref)) > 40
    with ThreadPoolExecutor(2) as ex:
        assert list(ex.map(run, imgs)) == ref


def test_a_moved_scene_resumes_from_its_own_video(tmp_path):
    """A video inside the scene is recorded relative to it: the moved scene's resume had been refused as
    'from another video' (the absolute path of the old place), leaving only --no-resume."""
    import shutil
    root = _static_video_scene(tmp_path / "s")
    (root / "videos").mkdir()
    path = _video(root / "videos" / "s1.avi", 10.0, 10)
    D.detect_scene(root, workers=1, progress=False, videos={"static_1": (str(path), 5.0)})
    made = json.loads((root / "detections" / "detect.json").read_text())["files"]["static_1.jsonl"]
    assert made["sources"] == {"tags": {"video": "videos/s1.avi", "fps": 5.0}}
    moved = tmp_path / "elsewhere"
    shutil.move(str(root), moved)
    s = D.detect_scene(moved, workers=1, progress=False, videos={"static_1": (str(moved / "videos" / "s1.avi"), 5.0)})
    assert s["cameras"]["static_1"]["images_read"] == 0 and s["cameras"]["static_1"]["already_done"] == 5
