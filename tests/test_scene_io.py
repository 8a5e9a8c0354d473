"""Readers/writers of the scene contract: round trips, rejection of bad files, atomic writes."""
from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_scene_files, write_scene
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stereobj_ba.errors import SceneFormatError
from stereobj_ba.frames import make_T, rodrigues, tag_corners_local, transform_points
from stereobj_ba.io import atomic
from stereobj_ba.io import scene_io as sio
from stereobj_ba.scene import (
    BOARD,
    LEFT,
    MARKERS,
    RIGHT,
    Annotations,
    Flags,
    PoseLabels,
    RigDetections,
    SceneEstimate,
    StaticDetections,
)

RNG = np.random.default_rng(1234)


def rand_T(rng=RNG, scale=1.0):
    return make_T(rodrigues(rng.normal(size=3)), rng.normal(size=3) * scale)


def square(cx, cy, half, angle):
    """A tag's 4 image corners in the contract's order (TL, TR, BR, BL: clockwise on screen, y down)."""
    c, s = math.cos(angle), math.sin(angle)
    return [[cx + c * x - s * y, cy + s * x + c * y] for x, y in ((-half, -half), (half, -half), (half, half), (-half, half))]


def corners(rng=RNG, n=1):
    """n random tags' corners: squares of 4-100 px turned by any angle, each corner moved up to 0.2 of a side."""
    half = rng.uniform(2, 50, n)
    out = np.array([square(cx, cy, h, a) for cx, cy, h, a in
                    zip(*rng.uniform(100, 900, (2, n)), half, rng.uniform(-np.pi, np.pi, n))])
    return out + rng.uniform(-0.2, 0.2, (n, 4, 2)) * half[:, None, None]


# =========================================================================== round trips
def test_scene_spec_round_trip(tmp_path, scene_files):
    root = write_scene(tmp_path / "a", scene_files)
    spec = sio.load_scene_spec(root / "scene.json")
    assert spec.static_cameras == ("static_1", "static_2")
    assert set(spec.cameras) == {"static_1", "static_2", "left", "right"}
    assert len(spec.cameras["left"].dist) == 8 and len(spec.cameras["static_2"].dist) == 0
    assert spec.board[3].size == 0.08 and np.allclose(spec.board[3].world_T_tag[:3, 3], [0.1, 0.1, 0])
    assert spec.markers == {3: 0.045, 4: 0.045, 5: 0.03}
    assert spec.objects["plate"].symmetry.type == "discrete"
    assert spec.objects["plate"].symmetry.keypoint_permutations.tolist() == [[1, 0, 3, 2]]
    assert spec.objects["hammer"].symmetry.type == "none"
    sio.save_scene_spec(spec, tmp_path / "b" / "scene.json")
    again = sio.load_scene_spec(tmp_path / "b" / "scene.json")
    assert again == spec
    # and what is written is, as JSON, what was read (nothing renamed, dropped or reinterpreted)
    assert json.loads((tmp_path / "b" / "scene.json").read_text()) == scene_files["scene.json"]


def test_scene_spec_keeps_unknown_optional_keys(tmp_path, scene_files):
    scene_files["scene.json"]["capture"] = {"date": "2021-06-01", "operator": "x"}
    root = write_scene(tmp_path / "a", scene_files)
    spec = sio.load_scene_spec(root / "scene.json")
    sio.save_scene_spec(spec, tmp_path / "b.json")
    assert json.loads((tmp_path / "b.json").read_text())["capture"] == {"date": "2021-06-01", "operator": "x"}
    assert sio.load_scene_spec(tmp_path / "b.json") == spec


def test_scene_spec_continuous_symmetry_loads(tmp_path, scene_files):
    scene_files["scene.json"]["objects"]["can"] = {
        "model": "models/can.ply", "keypoints": [[0, 0, 0], [0, 0, 0.1], [0.03, 0, 0.05]],
        "symmetry": {"type": "continuous", "axis": [0, 0, 2.0], "point": [0.0, 0.0, 0.0]}}
    spec = sio.load_scene_spec(write_scene(tmp_path, scene_files) / "scene.json")
    s = spec.objects["can"].symmetry
    assert s.type == "continuous"
    assert np.allclose(s.axis, [0, 0, 1]) and np.allclose(s.point, 0)


def test_scene_spec_round_trip_continuous_axis_exact(tmp_path, scene_files):
    scene_files["scene.json"]["objects"]["can"] = {
        "model": "models/can.ply", "keypoints": [[0, 0, 0], [0, 0, 0.1], [0.03, 0, 0.05]],
        "symmetry": {"type": "continuous", "axis": [0.0, 0.9, -0.7], "point": [0.0, 0.0, 0.01]}}
    spec = sio.load_scene_spec(write_scene(tmp_path / "a", scene_files) / "scene.json")
    sio.save_scene_spec(spec, tmp_path / "b.json")
    assert sio.load_scene_spec(tmp_path / "b.json") == spec


def test_static_detections_round_trip(tmp_path):
    c = corners(n=5)
    det = StaticDetections(
        camera="static_1",
        frame_numbers=np.array([4, 0, 9, 12], np.int64),          # file order, not sorted, 9 has no tags
        frame_targets=np.array([BOARD, BOARD, MARKERS, MARKERS], np.int8),
        frame=np.array([4, 4, 0, 12, 12], np.int64),
        target=np.array([BOARD, BOARD, BOARD, MARKERS, MARKERS], np.int8),
        tag=np.array([2, 0, 1, 3, 0], np.int64),
        corners=c,
        line=np.array([1, 1, 2, 4, 4], np.int64),
    )
    p = tmp_path / "detections" / "static_1.jsonl"
    sio.save_static_detections(det, p)
    back = sio.load_static_detections(p)
    assert back == det
    rows = [json.loads(x) for x in p.read_text().splitlines()]
    assert [r["frame"] for r in rows] == [4, 0, 9, 12]
    assert rows[2] == {"frame": 9, "target": "markers", "tags": {}}
    assert rows[0]["tags"]["2"] == c[0].tolist()


def _rig(stamps):
    c = corners(n=6)
    return RigDetections(
        frame_numbers=np.array([120, 7, 300, 301], np.int64),
        stamps=np.array(stamps, float),
        frame=np.array([120, 120, 120, 7, 301, 301], np.int64),
        view=np.array([LEFT, LEFT, RIGHT, RIGHT, LEFT, RIGHT], np.int8),
        tag=np.array([3, 4, 3, 5, 4, 4], np.int64),
        corners=c,
        line=np.array([1, 1, 1, 2, 4, 4], np.int64),
    )


@pytest.mark.parametrize("stamps", [[8.0, 0.25, 9.5, 9.55], [np.nan] * 4, [8.0, np.nan, np.nan, 9.55]],
                         ids=["stamped", "no-stamps", "mixed"])
def test_rig_detections_round_trip(tmp_path, stamps):
    det = _rig(stamps)
    p = tmp_path / "rig.jsonl"
    sio.save_rig_detections(det, p)
    back = sio.load_rig_detections(p)
    assert back == det
    rows = [json.loads(x) for x in p.read_text().splitlines()]
    assert [("stamp" in r) for r in rows] == [not math.isnan(s) for s in stamps]
    assert rows[2]["frame"] == 300 and not rows[2].get("left") and not rows[2].get("right")   # empty views kept


def test_rig_detections_empty_file(tmp_path):
    p = tmp_path / "rig.jsonl"
    p.write_text("")
    det = sio.load_rig_detections(p)
    assert det.frame_numbers.shape == (0,) and det.corners.shape == (0, 4, 2)
    sio.save_rig_detections(det, tmp_path / "b.jsonl")
    assert sio.load_rig_detections(tmp_path / "b.jsonl") == det


_quad = st.builds(square, st.floats(-100, 5000), st.floats(-100, 5000), st.floats(0.5, 200), st.floats(-4, 4))
_tags = st.dictionaries(st.integers(0, 586).map(str), _quad, max_size=3)
_row = st.fixed_dictionaries({"stamp": st.one_of(st.none(), st.floats(0, 1e4)), "left": _tags, "right": _tags})


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=st.lists(st.integers(0, 10**6), unique=True, max_size=6), data=st.data())
def test_rig_detections_round_trip_random(tmp_path, frames, data):
    rows = []
    for f in frames:
        r = data.draw(_row)
        row = {"frame": f, **({"stamp": r["stamp"]} if r["stamp"] is not None else {}),
               "left": r["left"], "right": r["right"]}
        rows.append(row)
    p = tmp_path / "in.jsonl"
    p.write_text("".join(json.dumps(r) + "\n" for r in rows))
    det = sio.load_rig_detections(p)
    n = sum(len(r["left"]) + len(r["right"]) for r in rows)
    assert det.corners.shape == (n, 4, 2) and det.frame_numbers.tolist() == frames
    sio.save_rig_detections(det, tmp_path / "out.jsonl")
    assert sio.load_rig_detections(tmp_path / "out.jsonl") == det
    assert [json.loads(x) for x in (tmp_path / "out.jsonl").read_text().splitlines()] == rows


def test_annotations_round_trip(tmp_path):
    ann = Annotations(
        object=np.array(["hammer", "plate", "hammer"]),
        frame=np.array([120, 120, 3], np.int64),
        view=np.array([LEFT, RIGHT, RIGHT], np.int8),
        keypoint=np.array([3, 0, 1], np.int64),
        uv=np.array([[10.5, 20.25], [1919.0, 0.0], [-0.5, 3.0]]),
        sigma_px=np.array([np.nan, 2.0, 0.5]),
        line=np.array([1, 2, 3], np.int64),
    )
    p = tmp_path / "annotations.jsonl"
    sio.save_annotations(ann, p)
    assert sio.load_annotations(p) == ann
    rows = [json.loads(x) for x in p.read_text().splitlines()]
    assert "sigma_px" not in rows[0] and rows[1]["sigma_px"] == 2.0
    assert rows[0] == {"object": "hammer", "frame": 120, "view": "left", "keypoint": 3, "uv": [10.5, 20.25]}


def test_annotations_blank_lines_keep_line_numbers(tmp_path):
    p = tmp_path / "annotations.jsonl"
    row = {"object": "hammer", "frame": 1, "view": "left", "keypoint": 0, "uv": [1.0, 2.0]}
    p.write_text(json.dumps(row) + "\n\n" + json.dumps({**row, "keypoint": 1}) + "\n")
    assert sio.load_annotations(p).line.tolist() == [1, 3]


def test_a_keypoint_clicked_twice_in_one_view_is_refused(tmp_path):
    # a second click of it (a copy, a re-click, a second annotator's) would count twice and, among an object's
    # first few, pass the placement rule (distinct keypoints) that it does not meet
    p = tmp_path / "annotations.jsonl"
    row = {"object": "hammer", "frame": 1, "view": "left", "keypoint": 0, "uv": [1.0, 2.0]}
    other = [{**row, "view": "right"}, {**row, "frame": 2}, {**row, "keypoint": 1}]
    p.write_text("".join(json.dumps(r) + "\n" for r in [row, *other]))
    assert len(sio.load_annotations(p)) == 4           # another view, frame or keypoint: fine
    for again in ({**row, "uv": [1.5, 2.0]}, {**row, "sigma_px": 2.0}):
        p.write_text("".join(json.dumps(r) + "\n" for r in [row, *other, again]))
        with pytest.raises(SceneFormatError, match=r"annotations.jsonl:5: key 'keypoint': .*keypoint 0 in frame 1 "
                                                   r"\(left\) is already clicked on line 1"):
            sio.load_annotations(p)


def _estimate(extra):
    frames = np.array([3, 10, 120], np.int64)
    return SceneEstimate(
        world_T_static={"static_1": rand_T(), "static_2": rand_T()},
        marker_corners_world={3: transform_points(rand_T(), tag_corners_local(0.045)), 4: RNG.normal(size=(4, 3))},
        world_T_object={"hammer": rand_T(), "plate": rand_T()},
        rig_frames=frames,
        world_T_left=np.stack([rand_T() for _ in frames]),
        extra=extra,
    )


def test_solution_round_trip(tmp_path):
    est = _estimate({"summary": {"iterations": 12, "final_error": 0.5,
                                 "frames_left_out": [{"frame": 88, "reason": "2 corners"}]}})
    p = tmp_path / "solution" / "solution.json"
    sio.save_solution(est, p)
    back = sio.load_solution(p)
    assert back == est
    d = json.loads(p.read_text())
    assert d["format"] == "stereobj-ba.solution/1"
    assert set(d["rig"]["world_T_left"]) == {"3", "10", "120"}
    assert d["summary"]["iterations"] == 12
    assert np.array_equal(back.rig_pose(10), est.world_T_left[1]) and back.rig_pose(11) is None


def test_solution_rig_frames_come_back_sorted(tmp_path):
    est = _estimate({"summary": {}})
    d = sio.estimate_to_json(est)
    d["rig"]["world_T_left"] = dict(reversed(list(d["rig"]["world_T_left"].items())))
    p = tmp_path / "solution.json"
    p.write_text(json.dumps(d))
    back = sio.load_solution(p)
    assert back.rig_frames.tolist() == [3, 10, 120]
    assert back == est


def test_ground_truth_round_trip(tmp_path):
    est = _estimate({"noise": {"click_px": 1.0, "rig_corner_px": 0.3, "outliers": [1, 5]}, "seed": 7})
    p = tmp_path / "ground_truth.json"
    sio.save_ground_truth(est, p)
    back = sio.load_ground_truth(p)
    assert back == est
    d = json.loads(p.read_text())
    assert d["format"] == "stereobj-ba.ground_truth/1" and d["noise"]["outliers"] == [1, 5]
    with pytest.raises(SceneFormatError, match="format"):
        sio.load_solution(p)           # a ground truth is not a solution


def test_poses_round_trip(tmp_path):
    labels = PoseLabels(np.array([100, 101, 250], np.int64),
                        {"hammer": np.stack([rand_T() for _ in range(3)]),
                         "plate": np.stack([rand_T() for _ in range(3)])})
    p = tmp_path / "poses.jsonl"
    sio.save_poses(labels, p)
    assert sio.load_poses(p) == labels
    rows = [json.loads(x) for x in p.read_text().splitlines()]
    assert [r["frame"] for r in rows] == [100, 101, 250]
    assert all(set(r["left_T_object"]) == {"hammer", "plate"} for r in rows)


def test_flags_round_trip(tmp_path):
    flags = Flags(
        clicks=[{"line": 17, "object": "hammer", "frame": 120, "view": "left", "keypoint": 3,
                 "residual_px": 41.7, "action": "dropped"},
                {"line": 2, "object": "plate", "frame": 3, "view": "right", "keypoint": 0,
                 "residual_px": 6.5, "action": "downweighted"}],
        relabels=[{"object": "plate", "frame": 300, "permutation": [1, 0, 3, 2]}],
        frames=[{"frame": 88, "reason": "2 corners"}],
    )
    p = tmp_path / "flags.json"
    sio.save_flags(flags, p)
    assert sio.load_flags(p) == flags
    assert json.loads(p.read_text())["format"] == "stereobj-ba.flags/1"
    sio.save_flags(Flags(), p)
    assert sio.load_flags(p) == Flags()


def test_load_scene_save_scene_load_again(tmp_path, scene_dir):
    scene = sio.load_scene(scene_dir)
    assert set(scene.static) == {"static_1", "static_2"}
    assert scene.static["static_1"].frame_numbers.tolist() == [0, 1, 10]
    assert scene.static["static_1"].target.tolist() == [BOARD] * 8 + [MARKERS] * 2
    assert scene.static["static_2"].frame_numbers.tolist() == [3, 7, 8]      # frame 8 has no tags
    assert scene.rig.frame_numbers.tolist() == [100, 101, 105, 106]
    assert np.isnan(scene.rig.stamps[1]) and scene.rig.stamps[0] == 3.25
    assert len(scene.rig.tag) == 11 and scene.rig.line.tolist() == [1] * 5 + [2, 3] + [4] * 4
    assert len(scene.annotations) == 5 and scene.annotations.sigma_px[2] == 2.5
    first = tiny_scene_files()["detections/rig.jsonl"][0]["left"]["3"]
    assert scene.rig.corners[0].tolist() == first
    sio.save_scene(scene, tmp_path / "copy")
    again = sio.load_scene(tmp_path / "copy")
    assert again.root == tmp_path / "copy"
    assert replace(again, root=scene.root) == scene


def test_load_scene_tolerates_missing_optional_files(tmp_path, scene_files):
    del scene_files["annotations.jsonl"]
    del scene_files["detections/static_2.jsonl"]
    scene = sio.load_scene(write_scene(tmp_path, scene_files))
    assert len(scene.annotations) == 0
    assert scene.static["static_2"].corners.shape == (0, 4, 2)


def test_load_scene_requires_rig_detections(tmp_path, scene_files):
    del scene_files["detections/rig.jsonl"]
    with pytest.raises(SceneFormatError, match="rig.jsonl"):
        sio.load_scene(write_scene(tmp_path, scene_files))


def test_unknown_detected_tag_ids_are_not_load_errors(tmp_path, scene_files):
    scene_files["detections/static_1.jsonl"][0]["tags"]["17"] = [[1, 2], [3, 2], [3, 4], [1, 4]]
    scene_files["detections/static_2.jsonl"][1]["tags"]["300"] = [[1, 2], [3, 2], [3, 4], [1, 4]]
    scene_files["detections/rig.jsonl"][1]["right"]["42"] = [[1, 2], [3, 2], [3, 4], [1, 4]]
    scene = sio.load_scene(write_scene(tmp_path, scene_files))
    assert 17 in scene.static["static_1"].tag.tolist()
    assert 300 in scene.static["static_2"].tag.tolist()
    assert 42 in scene.rig.tag[scene.rig.frame == 101].tolist()


def test_board_and_markers_may_share_ids(tmp_path, scene_files):
    spec = sio.load_scene_spec(write_scene(tmp_path, scene_files) / "scene.json")
    assert 3 in spec.board and 3 in spec.markers
    assert np.allclose(spec.marker_corners_local(3), tag_corners_local(0.045))
    assert np.allclose(spec.board_corners_world()[1][0], [0.1 - 0.04, 0.04, 0.0])


# =========================================================================== bad files
def _set(path, value):
    """Mutation: set a dotted path ('cameras.left.K'); list indices as ints."""
    def f(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value
    return f


def _del(path):
    def f(d):
        *head, last = path
        for k in head:
            d = d[k]
        del d[last]
    return f


_scaled = [[1.01, 0, 0, 0.12], [0, 1.01, 0, 0], [0, 0, 1.01, 0], [0, 0, 0, 1]]
_reflect = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]
_nan, _inf = float("nan"), float("inf")
_huge = 99999999999999999999           # >= 2**63: numpy's int64 cannot hold it

def _rename_camera(old, new):
    def f(d):
        d["cameras"][new] = d["cameras"].pop(old)
        d["static_cameras"] = [new if c == old else c for c in d["static_cameras"]]
        for side in ("left", "right"):
            if d["rig"][side] == old:
                d["rig"][side] = new
    return f


def test_camera_names_that_name_no_file_are_free(tmp_path, scene_files):
    # rig cameras name no file (detections/rig.jsonl, images/rig/left|right): any name; a static camera's
    # names its detections file, so only path separators and '.'/'..' are refused
    _rename_camera("left", "zed/left")(scene_files["scene.json"])
    _rename_camera("static_2", ".tripod_b")(scene_files["scene.json"])
    scene_files["detections/.tripod_b.jsonl"] = scene_files.pop("detections/static_2.jsonl")
    spec = sio.load_scene(write_scene(tmp_path, scene_files)).spec
    assert spec.rig.left == "zed/left" and spec.static_cameras[1] == ".tripod_b"


SCENE_JSON_CASES = {
    "wrong-version": (_set(["format"], "stereobj-ba.scene/2"), "format", "unsupported version"),
    "not-a-scene": (_set(["format"], "stereobj-ba.solution/1"), "format", ""),
    "missing-tag_family": (_del(["tag_family"]), "tag_family", "missing"),
    "missing-K": (_del(["cameras", "left", "K"]), "cameras.left.K", "missing"),
    "width-string": (_set(["cameras", "static_1", "width"], "1920"), "cameras.static_1.width", "integer"),
    "width-bool": (_set(["cameras", "static_1", "height"], True), "cameras.static_1.height", ""),
    "width-negative": (_set(["cameras", "right", "width"], -1280), "cameras.right.width", "positive"),
    "height-zero": (_set(["cameras", "left", "height"], 0), "cameras.left.height", "positive"),
    "K-2x3": (_set(["cameras", "static_2", "K"], [[1000, 0, 960], [0, 1000, 540]]), "cameras.static_2.K", "shape"),
    "K-string": (_set(["cameras", "static_2", "K", 0, 0], "1000"), "cameras.static_2.K", ""),
    "K-skew": (_set(["cameras", "static_2", "K", 0, 1], 0.5), "cameras.static_2.K", ""),
    "K-nan": (_set(["cameras", "static_2", "K", 0, 0], _nan), "cameras.static_2.K", "NaN"),
    "K-infinity": (_set(["cameras", "left", "K", 1, 2], _inf), "cameras.left.K", ""),
    "dist-3": (_set(["cameras", "left", "dist"], [0.1, 0.01, 0.001]), "cameras.left.dist", "3 coefficients"),
    "dist-nan": (_set(["cameras", "right", "dist", 1], _nan), "cameras.right.dist", ""),
    "static-unknown": (_set(["static_cameras", 1], "static_9"), "static_cameras[1]", ""),
    "static-twice": (_set(["static_cameras"], ["static_1", "static_1"]), "static_cameras", ""),
    "rig-left-unknown": (_set(["rig", "left"], "lefty"), "rig.left", ""),
    "rig-static": (_set(["rig", "right"], "static_2"), "rig.right", ""),
    "left_T_right-scaled": (_set(["rig", "left_T_right"], _scaled), "rig.left_T_right", "rigid"),
    "left_T_right-reflection": (_set(["rig", "left_T_right"], _reflect), "rig.left_T_right", "rigid"),
    "left_T_right-bad-last-row": (_set(["rig", "left_T_right", 3], [0, 0, 0.1, 1]), "rig.left_T_right", "rigid"),
    "world_T_tag-3x4": (_set(["board", "tags", "2", "world_T_tag"], [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]),
                        "board.tags.2.world_T_tag", "shape"),
    "world_T_tag-scaled": (_set(["board", "tags", "1", "world_T_tag"], _scaled), "board.tags.1.world_T_tag", "rigid"),
    "board-size-negative": (_set(["board", "tags", "0", "size"], -0.08), "board.tags.0.size", "positive"),
    "board-size-zero": (_set(["board", "tags", "0", "size"], 0), "board.tags.0.size", "positive"),
    "board-size-string": (_set(["board", "tags", "0", "size"], "0.08"), "board.tags.0.size", "number"),
    "board-tag-id": (_set(["board", "tags", "x7"], {"size": 0.08, "world_T_tag": np.eye(4).tolist()}),
                     "board.tags.x7", ""),
    "board-empty": (_set(["board", "tags"], {}), "board.tags", ""),
    "marker-size-negative": (_set(["markers", "4", "size"], -0.045), "markers.4.size", "positive"),
    "marker-size-nan": (_set(["markers", "3", "size"], _nan), "markers.3.size", "finite"),
    "marker-size-infinity": (_set(["markers", "5", "size"], _inf), "markers.5.size", "finite"),
    "marker-missing-size": (_set(["markers", "5"], {}), "markers.5.size", "missing"),
    "keypoints-2d": (_set(["objects", "hammer", "keypoints"], [[0, 0], [1, 0], [0, 1]]),
                     "objects.hammer.keypoints", "shape"),
    "keypoints-nan": (_set(["objects", "hammer", "keypoints", 1, 2], _nan), "objects.hammer.keypoints", ""),
    "model-missing": (_del(["objects", "plate", "model"]), "objects.plate.model", "missing"),
    "symmetry-type": (_set(["objects", "plate", "symmetry", "type"], "mirror"), "objects.plate.symmetry.type", ""),
    "permutation-not": (_set(["objects", "plate", "symmetry", "keypoint_permutations"], [[1, 1, 3, 2]]),
                        "objects.plate.symmetry.keypoint_permutations[0]", "permutation"),
    "permutation-short": (_set(["objects", "plate", "symmetry", "keypoint_permutations"], [[1, 0]]),
                          "objects.plate.symmetry.keypoint_permutations[0]", ""),
    "permutation-float": (_set(["objects", "plate", "symmetry", "keypoint_permutations"], [[1.0, 0, 3, 2]]),
                          "objects.plate.symmetry.keypoint_permutations[0]", ""),
    # the contract lists the symmetries other than the identity, and each must be a rigid one
    "permutation-identity": (_set(["objects", "plate", "symmetry", "keypoint_permutations"], [[0, 1, 2, 3]]),
                             "objects.plate.symmetry.keypoint_permutations", "other than the identity"),
    # kp0 <-> kp1 alone is the mirror x -> -x of the plate: not a proper rotation
    "permutation-mirror": (_set(["objects", "plate", "symmetry", "keypoint_permutations"], [[1, 0, 2, 3]]),
                           "objects.plate.symmetry.keypoint_permutations[0]", "matches no rigid symmetry"),
    "permutation-not-rigid-second": (_set(["objects", "plate", "symmetry", "keypoint_permutations"],
                                          [[1, 0, 3, 2], [2, 3, 0, 1]]),
                                     "objects.plate.symmetry.keypoint_permutations[1]", "matches no rigid symmetry"),
    # an asymmetric object given a symmetry: swap only keypoints 0 and 1
    "permutation-asymmetric-swap": (_set(["objects", "hammer", "symmetry"],
                                         {"type": "discrete", "keypoint_permutations": [[1, 0, 2, 3]]}),
                                    "objects.hammer.symmetry.keypoint_permutations[0]", "matches no rigid symmetry"),
    "continuous-zero-axis": (_set(["objects", "plate", "symmetry"], {"type": "continuous", "axis": [0, 0, 0]}),
                             "objects.plate.symmetry.axis", ""),
    "cameras-list": (_set(["cameras"], []), "cameras", ""),
    # integers beyond int64
    "width-huge": (_set(["cameras", "left", "width"], _huge), "cameras.left.width", "out of range"),
    "marker-id-huge": (_set(["markers", str(_huge)], {"size": 0.045}), f"markers.{_huge}", "out of range"),
    "board-id-huge": (_set(["board", "tags", str(2 ** 63)], {"size": 0.08, "world_T_tag": np.eye(4).tolist()}),
                      f"board.tags.{2 ** 63}", "out of range"),
    "K-huge-int": (_set(["cameras", "left", "K", 0, 2], 10 ** 400), "cameras.left.K", "too large"),
    # implausible intrinsics
    "fx-below-1px": (_set(["cameras", "left", "K", 0, 0], 0.5), "cameras.left.K", "fx = 0.5 px is implausible"),
    "fy-above-1e7": (_set(["cameras", "static_1", "K", 1, 1], 2e7), "cameras.static_1.K", "fy = 2e7 px"),
    "cx-far-outside": (_set(["cameras", "right", "K", 0, 2], 1e6), "cameras.right.K", "far outside the 1280x720"),
    "cy-far-outside": (_set(["cameras", "static_2", "K", 1, 2], -2000.0), "cameras.static_2.K", "cy"),
    # the world is defined by the board seen by the static cameras
    "static-empty": (_set(["static_cameras"], []), "static_cameras", "at least one static camera"),
    # a camera's name is a file name (detections/<camera>.jsonl, images/<camera>/) inside the scene
    "camera-path": (_rename_camera("static_2", "../other/detections/static_2"), "static_cameras[1]",
                    "plain file name"),
    "camera-dotdot": (_rename_camera("static_2", ".."), "static_cameras[1]", "plain file name"),
    "camera-empty": (_rename_camera("static_1", ""), "cameras", "empty or holds a control character"),
    "camera-newline": (_rename_camera("left", "a/\nb"), "cameras", "control character"),
    "camera-line-separator": (_rename_camera("static_1", "a\u2028b"), "cameras", "control character"),
    "static-named-rig": (_rename_camera("static_2", "rig"), "static_cameras[1]", "detections/rig.jsonl"),
    "board-size-mm": (_set(["board", "tags", "0", "size"], 70.3), "board.tags.0.size", "sizes are in metres"),
    "marker-size-tiny": (_set(["markers", "3", "size"], 1e-4), "markers.3.size", "implausible"),
}


# _Ctx.array builds np.array(value, dtype=float), and numpy converts numeric *strings*.


def _params(cases):
    return list(cases)


@pytest.mark.parametrize("case", _params(SCENE_JSON_CASES))
def test_bad_scene_json(tmp_path, scene_files, case):
    mutate, key, words = SCENE_JSON_CASES[case]
    mutate(scene_files["scene.json"])
    root = write_scene(tmp_path, scene_files)
    with pytest.raises(SceneFormatError) as ei:
        sio.load_scene(root)
    msg = str(ei.value)
    assert "scene.json" in msg
    assert f"'{key}'" in msg, msg
    assert words in msg, msg
    assert ei.value.key == key


def _load_object(tmp_path, scene_files, keypoints, perms):
    scene_files["scene.json"]["objects"]["thing"] = {
        "model": "models/thing.ply", "keypoints": keypoints,
        "symmetry": {"type": "discrete", "keypoint_permutations": perms}}
    return sio.load_scene_spec(write_scene(tmp_path, scene_files) / "scene.json").objects["thing"]


def _symmetry_error(tmp_path, scene_files, keypoints, perms) -> SceneFormatError:
    with pytest.raises(SceneFormatError) as ei:
        _load_object(tmp_path, scene_files, keypoints, perms)
    msg = str(ei.value)
    assert "scene.json" in msg and "\n" not in msg, msg
    return ei.value


_PLATE = [[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0], [0.0, 0.03, 0.01], [0.0, -0.03, 0.01]]


def test_symmetry_permutation_tolerance(tmp_path, scene_files):
    # plate: the RMS radius (~0.042 m with kp3 moved) gives tolerance 1e-2 x 0.042 + 1e-3 = 1.4e-3 m RMS; moving
    # kp3 by d leaves the best 180-degree fit ~0.49 d RMS off
    assert (sio.SYMMETRY_REL_TOL, sio.SYMMETRY_ABS_TOL_M) == (1e-2, 1e-3)
    near = copy.deepcopy(_PLATE)
    near[3][1] -= 5e-4                       # 2.4e-4 m RMS: a CAD rounding-level slip, accepted
    obj = _load_object(tmp_path / "a", copy.deepcopy(scene_files), near, [[1, 0, 3, 2]])
    assert obj.symmetry.keypoint_permutations.tolist() == [[1, 0, 3, 2]]
    far = copy.deepcopy(_PLATE)
    far[3][1] -= 6e-3                        # 2.9e-3 m RMS: rejected, with the numbers
    e = _symmetry_error(tmp_path / "b", scene_files, far, [[1, 0, 3, 2]])
    assert e.key == "objects.thing.symmetry.keypoint_permutations[0]"
    assert "0.00293" in e.reason and "tolerance 0.00142682 m" in e.reason, e.reason


def test_symmetry_exact_on_scaled_keypoints_and_huge_ones_refused(tmp_path, scene_files):
    # the check is scale-relative; keypoints beyond 5 m are millimetres by mistake (or worse), refused as such
    # before any arithmetic could overflow
    for i, scale in enumerate((1e-2, 1.0, 40.0)):
        kps = (np.array(_PLATE) * scale).tolist()
        obj = _load_object(tmp_path / str(i), copy.deepcopy(scene_files), kps, [[1, 0, 3, 2]])
        assert obj.symmetry.type == "discrete"
    e = _symmetry_error(tmp_path / "y", copy.deepcopy(scene_files), (np.array(_PLATE) * 40).tolist(), [[1, 0, 2, 3]])
    assert "matches no rigid symmetry" in e.reason
    for i, scale in enumerate((1e3, 1e150, 1e300)):
        e = _symmetry_error(tmp_path / f"h{i}", copy.deepcopy(scene_files), (np.array(_PLATE) * scale).tolist(),
                            [[1, 0, 3, 2]])
        assert e.key.endswith("keypoints") and "implausible" in e.reason and "in metres" in e.reason
        assert "nan" not in e.reason and "inf" not in e.reason


def test_symmetry_degenerate_keypoint_sets(tmp_path, scene_files):
    def ok(name, kps, perm):
        obj = _load_object(tmp_path / name, copy.deepcopy(scene_files), kps, [perm])
        assert obj.symmetry.keypoint_permutations.tolist() == [perm]

    def bad(name, kps, perm):
        e = _symmetry_error(tmp_path / name, copy.deepcopy(scene_files), kps, [perm])
        assert "matches no rigid symmetry" in e.reason, e.reason

    # coplanar: the in-plane mirror x -> -x is a proper rotation (180 deg about y) of the points
    tri = [[0.05, 0.02, 0.0], [-0.05, 0.02, 0.0], [0.0, -0.04, 0.0]]
    ok("tri", tri, [1, 0, 2])
    bad("tri-bad", tri, [2, 1, 0])             # |kp0 - kp1| = 0.1 m, |kp2 - kp1| != 0.1 m
    # collinear: reversing an uneven row is no rigid motion; an even row's reversal is, but keypoints on a
    # line cannot fix a pose (its rotation about the line), so the object is refused for that
    bad("row-bad", [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.3, 0.0, 0.0]], [2, 1, 0])
    e = _symmetry_error(tmp_path / "row", copy.deepcopy(scene_files), [[-0.1, 0.0, 0.0], [0.0, 0.0, 0.0],
                                                                       [0.1, 0.0, 0.0]], [[2, 1, 0]])
    assert e.key.endswith(".keypoints") and "one line" in e.reason
    # all coincident: refused as no pose, before their symmetry is looked at
    e = _symmetry_error(tmp_path / "point-id", scene_files, [[0.0, 0.0, 0.0]] * 3, [[0, 1, 2]])
    assert e.key.endswith(".keypoints") and "coincide" in e.reason
    e = _symmetry_error(tmp_path / "point", copy.deepcopy(scene_files), [[0.2, -0.1, 0.3]] * 3, [[2, 0, 1]])
    assert e.key.endswith(".keypoints") and "coincide" in e.reason


def test_a_listed_identity_is_dropped(tmp_path, scene_files):
    obj = _load_object(tmp_path, scene_files, _PLATE, [[0, 1, 2, 3], [1, 0, 3, 2]])
    assert obj.symmetry.keypoint_permutations.tolist() == [[1, 0, 3, 2]]


def test_symmetry_ok_for_three_fold_and_several_permutations(tmp_path, scene_files):
    # a 3-fold object (120 deg about z, irrational coordinates): both non-identity rotations listed
    a = 2 * np.pi / 3
    ring = np.array([[0.04 * np.cos(k * a), 0.04 * np.sin(k * a), 0.0] for k in range(3)])
    kps = np.concatenate([ring, ring * [0.5, 0.5, 0] + [0, 0, 0.02]]).tolist()
    perms = [[1, 2, 0, 4, 5, 3], [2, 0, 1, 5, 3, 4]]
    obj = _load_object(tmp_path, copy.deepcopy(scene_files), kps, perms)
    assert obj.symmetry.keypoint_permutations.tolist() == perms
    e = _symmetry_error(tmp_path / "m", scene_files, kps, [perms[0], [0, 2, 1, 3, 5, 4]])   # a mirror
    assert e.key == "objects.thing.symmetry.keypoint_permutations[1]"


def test_bad_scene_json_truncated(tmp_path, scene_files):
    text = json.dumps(scene_files["scene.json"], indent=1)
    scene_files["scene.json"] = text[: len(text) // 2]
    with pytest.raises(SceneFormatError) as ei:
        sio.load_scene(write_scene(tmp_path, scene_files))
    assert "scene.json" in str(ei.value) and "invalid JSON" in str(ei.value)


def test_bad_scene_json_not_an_object(tmp_path, scene_files):
    scene_files["scene.json"] = "[1, 2]"
    with pytest.raises(SceneFormatError, match="scene.json"):
        sio.load_scene(write_scene(tmp_path, scene_files))


# ---------------------------------------------------------------- .jsonl files: (file, line index, mutation, key, words)
def _row_set(i, path, value):
    def f(rows):
        _set(path, value)(rows[i])
    return f


def _row_del(i, path):
    def f(rows):
        _del(path)(rows[i])
    return f


def _row_raw(i, text):
    def f(rows):
        rows[i] = text
    return f


S1, S2, RIG, ANN = "detections/static_1.jsonl", "detections/static_2.jsonl", "detections/rig.jsonl", "annotations.jsonl"
_3c = [[1.0, 2.0], [3.0, 2.0], [3.0, 4.0]]
_quad4 = [[1.0, 2.0], [3.0, 2.0], [3.0, 4.0], [1.0, 4.0]]

JSONL_CASES = {
    # static detections
    "static-truncated": (S1, 1, _row_raw(1, '{"frame": 1, "target": "board", "tags": {"0": [[1, 2], [3'), None, "invalid JSON"),
    "static-frame-string": (S1, 2, _row_set(2, ["frame"], "10"), "frame", "integer"),
    "static-frame-float": (S1, 2, _row_set(2, ["frame"], 10.5), "frame", "integer"),
    "static-frame-negative": (S2, 0, _row_set(0, ["frame"], -3), "frame", ""),
    "static-missing-frame": (S1, 0, _row_del(0, ["frame"]), "frame", "missing"),
    "static-missing-target": (S2, 1, _row_del(1, ["target"]), "target", "missing"),
    "static-missing-tags": (S2, 1, _row_del(1, ["tags"]), "tags", "missing"),
    "static-target-wall": (S1, 2, _row_set(2, ["target"], "wall"), "target", "wall"),
    "static-three-corners": (S1, 0, _row_set(0, ["tags", "2"], _3c), "tags.2", "got 3 corners"),
    "static-corner-string": (S1, 1, _row_set(1, ["tags", "1", 2, 0], "809.5"), "tags.1", "number"),
    "static-corner-nan": (S2, 0, _row_set(0, ["tags", "2", 3, 1], _nan), "tags.2", "finite"),
    "static-corner-infinity": (S2, 0, _row_set(0, ["tags", "0", 0, 0], -_inf), "tags.0", "finite"),
    "static-corner-3-coords": (S2, 1, _row_set(1, ["tags", "5", 0], [1.0, 2.0, 3.0]), "tags.5",
                               "corner 0 is [1.0, 2.0, 3.0], not [u, v]"),
    "static-tag-id": (S2, 1, _row_set(1, ["tags", "five"], [[1, 2], [3, 2], [3, 4], [1, 4]]), "tags.five", ""),
    "static-duplicate-frame": (S1, 2, _row_set(2, ["frame"], 0), "frame", "twice"),
    "static-not-object": (S2, 2, _row_raw(2, "[8, 9]"), None, "object"),
    # rig detections
    "rig-truncated": (RIG, 2, _row_raw(2, '{"frame": 105, "stamp": 3.5, "right": {"5": [[1, 2], '), None, "invalid JSON"),
    "rig-frame-string": (RIG, 3, _row_set(3, ["frame"], "106"), "frame", "integer"),
    "rig-missing-frame": (RIG, 1, _row_del(1, ["frame"]), "frame", "missing"),
    "rig-duplicate-frame": (RIG, 3, _row_set(3, ["frame"], 100), "frame", "twice"),
    "rig-frame-a-time-stamp": (RIG, 3, _row_set(3, ["frame"], 1_733_990_400_000), "frame", "not time stamps"),
    "rig-frame-past-the-keys": (RIG, 3, _row_set(3, ["frame"], 10_000_000), "frame", "9,999,999"),
    "rig-stamp-string": (RIG, 0, _row_set(0, ["stamp"], "3.25"), "stamp", "number"),
    "rig-stamp-nan": (RIG, 2, _row_set(2, ["stamp"], _nan), "stamp", "finite"),
    "rig-three-corners": (RIG, 3, _row_set(3, ["right", "5"], _3c), "right.5", "4 corners"),
    "rig-five-corners": (RIG, 0, _row_set(0, ["left", "3"], _3c + _3c[:2]), "left.3", "4 corners"),
    "rig-corner-string": (RIG, 0, _row_set(0, ["left", "4", 1, 1], "x"), "left.4", ""),
    "rig-corner-infinity": (RIG, 1, _row_set(1, ["left", "3", 0, 1], _inf), "left.3", "finite"),
    "rig-view-list": (RIG, 1, _row_set(1, ["left"], []), "left", ""),
    "rig-static-keys": (RIG, 1, _row_set(1, ["tags"], {}), "tags", ""),
    # annotations
    "ann-truncated": (ANN, 3, _row_raw(3, '{"object": "plate", "frame": 106, "view": "ri'), None, "invalid JSON"),
    "ann-view-middle": (ANN, 1, _row_set(1, ["view"], "middle"), "view", "middle"),
    "ann-unknown-object": (ANN, 2, _row_set(2, ["object"], "teapot"), "object", "teapot"),
    "ann-keypoint-out-of-range": (ANN, 4, _row_set(4, ["keypoint"], 4), "keypoint", ""),
    "ann-keypoint-negative": (ANN, 0, _row_set(0, ["keypoint"], -1), "keypoint", ""),
    "ann-keypoint-string": (ANN, 0, _row_set(0, ["keypoint"], "2"), "keypoint", "integer"),
    "ann-frame-string": (ANN, 3, _row_set(3, ["frame"], "106"), "frame", "integer"),
    "ann-frame-past-the-keys": (ANN, 3, _row_set(3, ["frame"], 2 ** 57), "frame", "out of range"),
    "ann-missing-uv": (ANN, 1, _row_del(1, ["uv"]), "uv", "missing"),
    "ann-missing-object": (ANN, 1, _row_del(1, ["object"]), "object", "missing"),
    "ann-uv-3": (ANN, 2, _row_set(2, ["uv"], [1.0, 2.0, 3.0]), "uv", "shape"),
    "ann-uv-string": (ANN, 2, _row_set(2, ["uv"], ["500", 300.0]), "uv", ""),
    "ann-uv-nan": (ANN, 0, _row_set(0, ["uv", 1], _nan), "uv", "NaN"),
    "ann-uv-bool": (ANN, 0, _row_set(0, ["uv", 1], True), "uv", ""),
    "ann-sigma-negative": (ANN, 2, _row_set(2, ["sigma_px"], -2.5), "sigma_px", "positive"),
    "ann-sigma-string": (ANN, 2, _row_set(2, ["sigma_px"], "2.5"), "sigma_px", "number"),
    "ann-sigma-infinity": (ANN, 4, _row_set(4, ["sigma_px"], _inf), "sigma_px", "finite"),
    # integers beyond int64
    "static-frame-huge": (S1, 1, _row_set(1, ["frame"], _huge), "frame", "out of range"),
    "static-tag-id-huge": (S2, 0, _row_set(0, ["tags", str(_huge)], _quad4), f"tags.{_huge}", "out of range"),
    "rig-frame-huge": (RIG, 2, _row_set(2, ["frame"], _huge), "frame", "out of range"),
    "rig-frame-2**63": (RIG, 2, _row_set(2, ["frame"], 2 ** 63), "frame", "out of range"),
    "rig-tag-id-huge": (RIG, 0, _row_set(0, ["left", str(_huge)], _quad4), f"left.{_huge}", "out of range"),
    "ann-frame-huge": (ANN, 2, _row_set(2, ["frame"], _huge), "frame", "out of range"),
    "ann-frame-huge-negative": (ANN, 2, _row_set(2, ["frame"], -_huge), "frame", "out of range"),
    "ann-keypoint-huge": (ANN, 1, _row_set(1, ["keypoint"], _huge), "keypoint", "out of range"),
    "ann-uv-huge-int": (ANN, 3, _row_set(3, ["uv", 0], 10 ** 400), "uv", "too large"),
    "ann-sigma-huge-int": (ANN, 3, _row_set(3, ["sigma_px"], 10 ** 400), "sigma_px", "out of range"),
    "static-corner-huge-int": (S1, 0, _row_set(0, ["tags", "1", 0, 0], 10 ** 400), "tags.1", "out of range"),
    "ann-integer-too-long": (ANN, 1, _row_raw(1, '{"object": "hammer", "frame": 1' + "0" * 5000 + '}'), None,
                             "more than"),
    "rig-nested-too-deeply": (RIG, 2, _row_raw(2, '{"frame": 105, "left": ' + "[" * 100000), None, "too deeply"),
    # plausibility: pixels far outside the camera's image, absurd sigmas
    "ann-uv-far-right": (ANN, 1, _row_set(1, ["uv"], [2561.0, 10.0]), "uv", "far outside the 1280x720 image"),
    "ann-uv-far-up": (ANN, 4, _row_set(4, ["uv"], [10.0, -721.0]), "uv", "far outside the 1280x720 image"),
    "ann-uv-absurd": (ANN, 0, _row_set(0, ["uv"], [1e30, 5.0]), "uv", "far outside"),
    "static-corner-far": (S1, 2, _row_set(2, ["tags", "3", 1], [5000.0, 400.0]), "tags.3", "far outside the 1920x1080"),
    "rig-corner-far": (RIG, 3, _row_set(3, ["right", "5", 2], [300.0, 1e9]), "right.5", "far outside the 1280x720"),
    "ann-sigma-tiny": (ANN, 2, _row_set(2, ["sigma_px"], 1e-300), "sigma_px", "implausible"),
    "ann-sigma-huge": (ANN, 4, _row_set(4, ["sigma_px"], 1e5), "sigma_px", "implausible"),
    # corners not in the contract's order (TL, TR, BR, BL, clockwise on screen): a converter's mistake
    "rig-corners-reversed": (RIG, 1, _row_set(1, ["left", "3"], _quad4[::-1]), "left.3", "counter-clockwise"),
    "rig-corners-mirrored": (RIG, 2, _row_set(2, ["right", "5"], [_quad4[i] for i in (1, 0, 3, 2)]), "right.5",
                             "counter-clockwise"),
    "rig-corners-coincide": (RIG, 3, _row_set(3, ["right", "5"], [[5.0, 6.0]] * 4), "right.5", "coincide"),
    "static-corners-reversed": (S2, 1, _row_set(1, ["tags", "5"], _quad4[::-1]), "tags.5", "counter-clockwise"),
    "static-corners-coincide": (S1, 0, _row_set(0, ["tags", "2"], [[7.5, 1.0]] * 4), "tags.2", "coincide"),
    # a misspelt view: its tags would vanish
    "rig-misspelt-view": (RIG, 1, lambda rows: rows[1].__setitem__("center", rows[1].pop("left")), "center",
                          "'left' and 'right'"),
    "rig-misspelt-right": (RIG, 0, lambda rows: rows[0].__setitem__("rigth", rows[0].pop("right")), "rigth",
                           "no 'right'"),
    # a misspelt sigma_px: the click would get the recipe's sigma
    "ann-sigma-misspelt": (ANN, 1, _row_set(1, ["sigma"], 2.5), "sigma", "'sigma_px'"),
    "ann-sigma-pix": (ANN, 3, _row_set(3, ["sigma_pix"], 0.5), "sigma_pix", "'sigma_px'"),
    "ann-sig-px": (ANN, 0, _row_set(0, ["sig_px"], 3), "sig_px", "'sigma_px'"),
}


@pytest.mark.parametrize("case", _params(JSONL_CASES))
def test_bad_jsonl(tmp_path, scene_files, case):
    rel, i, mutate, key, words = JSONL_CASES[case]
    mutate(scene_files[rel])
    root = write_scene(tmp_path, scene_files)
    with pytest.raises(SceneFormatError) as ei:
        sio.load_scene(root)
    msg = str(ei.value)
    assert f"{Path(rel).name}:{i + 1}" in msg, msg
    if key is not None:
        assert f"'{key}'" in msg, msg
        assert ei.value.key == key
    assert words in msg, msg
    assert ei.value.line == i + 1


def test_annotations_extension_keys_stay_allowed(tmp_path, scene_files):
    # keys that do not look like sigma_px, or a sigma_px given beside a note about it, are extensions
    scene_files[ANN][0].update({"annotator": "ab", "image_px": 3, "stamp": 12.5, "size_px": 40})
    scene_files[ANN][1].update({"sigma_px": 2.0, "sigma_note": "blurred", "sigma_m": 0.001})
    root = write_scene(tmp_path, scene_files)
    ann = sio.load_scene(root).annotations
    assert np.isnan(ann.sigma_px[0]) and ann.sigma_px[1] == 2.0


def test_an_outside_tools_keys_on_a_click_line_survive_a_save(tmp_path, scene_files):
    # an annotation tool's own keys ("annotator", a time) were dropped by save_annotations: a GUI that
    # loads, edits and saves the clicks lost them
    scene_files[ANN][0].update({"annotator": "kim", "t": 3.25, "tool": {"name": "labeler", "v": [1, 2]}})
    root = write_scene(tmp_path, scene_files)
    ann = sio.load_scene(root).annotations
    sio.save_annotations(ann, tmp_path / "again.jsonl")
    rows = [json.loads(x) for x in (tmp_path / "again.jsonl").read_text().splitlines()]
    assert {k: rows[0][k] for k in ("annotator", "t", "tool")} == {"annotator": "kim", "t": 3.25,
                                                                     "tool": {"name": "labeler", "v": [1, 2]}}
    assert all(set(r) <= {"object", "frame", "view", "keypoint", "uv", "sigma_px"} for r in rows[1:])
    assert sio.load_annotations(tmp_path / "again.jsonl") == ann
    assert ann.select(np.arange(len(ann)) > 0).extra.tolist() == [None] * (len(ann) - 1)


def test_annotations_without_spec_skip_object_check(tmp_path, scene_files):
    scene_files[ANN][0]["object"] = "teapot"
    root = write_scene(tmp_path, scene_files)
    ann = sio.load_annotations(root / ANN)          # no spec: nothing to check the name against
    assert ann.object[0] == "teapot"
    spec = sio.load_scene_spec(root / "scene.json")
    with pytest.raises(SceneFormatError, match=r"annotations.jsonl:1:.*'object'"):
        sio.load_annotations(root / ANN, spec)


def test_missing_file_names_the_file(tmp_path):
    with pytest.raises(SceneFormatError, match="nope.json"):
        sio.load_solution(tmp_path / "nope.json")
    with pytest.raises(SceneFormatError, match="not a scene directory"):
        sio.load_scene(tmp_path / "absent")


# ---------------------------------------------------------------- solution / ground truth / poses / flags
def _solution_dict():
    return sio.estimate_to_json(_estimate({"summary": {"iterations": 3}}))


ESTIMATE_CASES = {
    "version": (_set(["format"], "stereobj-ba.solution/2"), "format", "unsupported version"),
    "missing-objects": (_del(["objects"]), "objects", "missing"),
    "static-3x4": (_set(["static_cameras", "static_1", "world_T_camera"], np.eye(4)[:3].tolist()),
                   "static_cameras.static_1.world_T_camera", "shape"),
    "object-scaled": (_set(["objects", "plate", "world_T_object"], _scaled), "objects.plate.world_T_object", "rigid"),
    "object-nan": (_set(["objects", "plate", "world_T_object", 0, 3], _nan), "objects.plate.world_T_object", ""),
    "marker-3-corners": (_set(["markers", "4", "corners_world"], [[0, 0, 0]] * 3), "markers.4.corners_world", "shape"),
    "marker-corner-string": (_set(["markers", "3", "corners_world", 0, 0], "0.1"), "markers.3.corners_world", ""),
    "marker-id": (_set(["markers", "four"], {"corners_world": [[0, 0, 0]] * 4}), "markers.four", ""),
    "rig-frame-key": (_set(["rig", "world_T_left", "ten"], np.eye(4).tolist()), "rig.world_T_left.ten", ""),
    "rig-noncanonical-frame": (_set(["rig", "world_T_left", "010"], np.eye(4).tolist()), "rig.world_T_left.010",
                               "integer string"),
    "rig-pose-string": (_set(["rig", "world_T_left", "3"], "identity"), "rig.world_T_left.3", ""),
    "rig-frame-huge": (_set(["rig", "world_T_left", str(_huge)], np.eye(4).tolist()),
                       f"rig.world_T_left.{_huge}", "out of range"),
    "marker-id-huge": (_set(["markers", str(_huge)], {"corners_world": [[0, 0, 0]] * 4}), f"markers.{_huge}",
                       "out of range"),
    "phase-frame-huge": (_set(["summary", "continuous_phases"], {"can": {str(_huge): 0.5}}),
                         f"summary.continuous_phases.can.{_huge}", "out of range"),
    # summary (docs/format-extensions.md): the keys covariance/suggest read
    "summary-list": (_set(["summary"], [1]), "summary", "expected an object"),
    "summary-recipe-int": (_set(["summary", "recipe"], 3), "summary.recipe", "string"),
    "summary-recipe_source-int": (_set(["summary", "recipe_source"], 3), "summary.recipe_source", "string"),
    "summary-input_hash-list": (_set(["summary", "input_hash"], []), "summary.input_hash", "string"),
    "summary-sigma_scales-list": (_set(["summary", "sigma_scales"], [1.0]), "summary.sigma_scales", "object"),
    "summary-sigma_scales-zero": (_set(["summary", "sigma_scales"], {"clicks": 0.0}), "summary.sigma_scales.clicks",
                                  "positive"),
    "summary-sigma_scales-string": (_set(["summary", "sigma_scales"], {"clicks": "1"}),
                                    "summary.sigma_scales.clicks", "number"),
    "summary-flagged-dict": (_set(["summary", "flagged_clicks"], {}), "summary.flagged_clicks", "list"),
    "summary-flagged-not-object": (_set(["summary", "flagged_clicks"], [17]), "summary.flagged_clicks[0]", "object"),
    "summary-flagged-line-string": (_set(["summary", "flagged_clicks"], [{"line": "17", "action": "dropped"}]),
                                    "summary.flagged_clicks[0].line", "integer"),
    "summary-flagged-line-0": (_set(["summary", "flagged_clicks"], [{"line": 0, "action": "dropped"}]),
                               "summary.flagged_clicks[0].line", "1-based"),
    "summary-flagged-line-huge": (_set(["summary", "flagged_clicks"], [{"line": _huge, "action": "dropped"}]),
                                  "summary.flagged_clicks[0].line", "out of range"),
    "summary-flagged-action": (_set(["summary", "flagged_clicks"], [{"line": 3, "action": "deleted"}]),
                               "summary.flagged_clicks[0].action", "deleted"),
    "summary-flagged-no-action": (_set(["summary", "flagged_clicks"], [{"line": 3}]),
                                  "summary.flagged_clicks[0].action", "missing"),
    "summary-relabels-object": (_set(["summary", "relabels"], {"plate": [1, 0, 3, 2]}), "summary.relabels", "list"),
    "summary-relabel-object-int": (_set(["summary", "relabels"], [{"object": 1, "frame": 3, "permutation": [1, 0, 2]}]),
                                   "summary.relabels[0].object", "string"),
    "summary-relabel-frame-huge": (_set(["summary", "relabels"],
                                        [{"object": "plate", "frame": _huge, "permutation": [1, 0, 2]}]),
                                   "summary.relabels[0].frame", "out of range"),
    "summary-relabel-frame-negative": (_set(["summary", "relabels"],
                                            [{"object": "plate", "frame": -1, "permutation": [1, 0, 2]}]),
                                       "summary.relabels[0].frame", "non-negative"),
    "summary-relabel-repeated": (_set(["summary", "relabels"],
                                      [{"object": "plate", "frame": 3, "permutation": [1, 1, 3, 2]}]),
                                 "summary.relabels[0].permutation", "permutation"),
    "summary-relabel-float": (_set(["summary", "relabels"],
                                   [{"object": "plate", "frame": 3, "permutation": [1.0, 0, 3, 2]}]),
                              "summary.relabels[0].permutation", "integer"),
    "summary-relabel-missing": (_set(["summary", "relabels"], [{"object": "plate", "frame": 3}]),
                                "summary.relabels[0].permutation", "missing"),
    "summary-unused-markers-int": (_set(["summary", "unused_markers"], 5), "summary.unused_markers", "object"),
    "summary-unused-markers-string": (_set(["summary", "unused_markers"], "12"), "summary.unused_markers",
                                      "object"),
    "summary-unused-marker-id": (_set(["summary", "unused_markers"], {"twelve": "not seen"}),
                                 "summary.unused_markers.twelve", "integer"),
    "summary-unused-marker-why": (_set(["summary", "unused_markers"], {"12": 3}),
                                  "summary.unused_markers.12", "string"),
}


@pytest.mark.parametrize("case", _params(ESTIMATE_CASES))
def test_bad_solution(tmp_path, case):
    mutate, key, words = ESTIMATE_CASES[case]
    d = _solution_dict()
    mutate(d)
    p = tmp_path / "solution.json"
    p.write_text(json.dumps(d))
    with pytest.raises(SceneFormatError) as ei:
        sio.load_solution(p)
    msg = str(ei.value)
    assert "solution.json" in msg and f"'{key}'" in msg and words in msg, msg


def test_summary_with_every_known_key_loads(tmp_path):
    summary = {"recipe": "default", "recipe_source": None, "sigma_scales": {"clicks": 0.97, "rig_corners": 1},
               "flagged_clicks": [{"line": 17, "object": "plate", "frame": 3, "view": "left", "keypoint": 0,
                                   "residual_px": 40.0, "residual_sigmas": 9.1, "action": "dropped"},
                                  {"line": 2, "action": "downweighted"}],
               "relabels": [{"object": "plate", "frame": 3, "permutation": [1, 0, 3, 2]}],
               "input_hash": "ab" * 32, "iterations": 3, "anything": [1, {"x": None}],
               "unused_markers": {"12": "seen by one static camera only"}}
    p = tmp_path / "solution.json"
    sio.save_solution(_estimate({"summary": summary}), p)
    assert sio.load_solution(p).extra["summary"] == summary
    summary["recipe_source"] = "graphs/custom.toml"
    sio.save_solution(_estimate({"summary": summary}), p)
    assert sio.load_solution(p).extra["summary"]["recipe_source"] == "graphs/custom.toml"
    d = json.loads(p.read_text())
    del d["summary"]                       # the loader does not require a summary
    p.write_text(json.dumps(d))
    assert sio.load_solution(p).extra == {}


def test_summary_relabel_length_checked_against_the_spec(tmp_path, scene_files):
    spec = sio.load_scene_spec(write_scene(tmp_path, scene_files) / "scene.json")    # plate: 4 keypoints
    p = tmp_path / "solution.json"
    sio.save_solution(_estimate({"summary": {"relabels": [{"object": "plate", "frame": 3,
                                                          "permutation": [1, 0, 2]}]}}), p)
    sio.load_solution(p)                   # without the spec: a permutation of 0..2 is all it can check
    with pytest.raises(SceneFormatError) as ei:
        sio.load_solution(p, spec)
    msg = str(ei.value)
    assert "'summary.relabels[0].permutation'" in msg and "3 entries" in msg and "4 keypoints" in msg, msg
    sio.save_solution(_estimate({"summary": {"relabels": [{"object": "plate", "frame": 3,
                                                          "permutation": [1, 0, 3, 2]}]}}), p)
    assert sio.load_solution(p, spec).extra["summary"]["relabels"][0]["permutation"] == [1, 0, 3, 2]


def test_ground_truth_huge_frame_is_a_format_error(tmp_path):
    d = sio.estimate_to_json(_estimate({"noise": {}}), sio.GROUND_TRUTH_FORMAT)
    d["rig"]["world_T_left"][str(_huge)] = np.eye(4).tolist()
    p = tmp_path / "ground_truth.json"
    p.write_text(json.dumps(d))
    with pytest.raises(SceneFormatError, match=rf"ground_truth.json: key 'rig.world_T_left.{_huge}':.*out of range"):
        sio.load_ground_truth(p)


def _ann_row(**kw):
    return {"object": "hammer", "frame": 1, "view": "left", "keypoint": 0, "uv": [1.0, 2.0], **kw}


@pytest.mark.parametrize("sep", ["\u2028", "\u2029", "\x85"])
def test_jsonl_unicode_line_separators_inside_strings_are_text(tmp_path, sep):
    p = tmp_path / "annotations.jsonl"
    rows = [_ann_row(note=f"a{sep}b"), _ann_row(frame=2), _ann_row(frame=3, note=sep)]
    p.write_text("".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows), encoding="utf-8")
    ann = sio.load_annotations(p)
    assert ann.frame.tolist() == [1, 2, 3] and ann.line.tolist() == [1, 2, 3]


def test_jsonl_crlf_and_blank_lines(tmp_path):
    p = tmp_path / "annotations.jsonl"
    p.write_bytes(b"\r\n".join(json.dumps(_ann_row(frame=f)).encode() for f in (1, 2)) + b"\r\n\r\n"
                  + json.dumps(_ann_row(frame=3)).encode())
    ann = sio.load_annotations(p)
    assert ann.frame.tolist() == [1, 2, 3] and ann.line.tolist() == [1, 2, 4]


def test_a_utf8_byte_order_mark_is_read_past(tmp_path, scene_files):
    # files saved by some Windows editors begin with one; JSON parsers may ignore it (RFC 8259, 8.1)
    root = write_scene(tmp_path, scene_files)
    for name in ("scene.json", ANN, RIG):
        p = root / name
        p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert sio.load_annotations(root / ANN).line[0] == 1
    assert sio.load_scene_spec(root / "scene.json").objects
    assert len(sio.load_rig_detections(root / RIG).frame_numbers)
    p = root / ANN                                   # a second one, inside the file, is not a mark
    p.write_bytes(p.read_bytes().replace(b"\n", b"\n\xef\xbb\xbf", 1))
    with pytest.raises(SceneFormatError, match=":2:"):
        sio.load_annotations(p)


def test_jsonl_bad_utf8_byte_names_its_line(tmp_path, scene_files):
    root = write_scene(tmp_path, scene_files)
    p = root / ANN
    lines = p.read_bytes().split(b"\n")
    lines[3] = lines[3].replace(b"plate", b"pl\xffate")
    p.write_bytes(b"\n".join(lines))
    with pytest.raises(SceneFormatError) as ei:
        sio.load_scene(root)
    assert ei.value.line == 4 and "annotations.jsonl:4:" in str(ei.value)
    assert "0xff" in str(ei.value) and "\n" not in str(ei.value)


def test_json_bad_utf8_byte_names_its_line(tmp_path, scene_files):
    root = write_scene(tmp_path, scene_files)
    p = root / "scene.json"
    p.write_bytes(p.read_bytes().replace(b'"tiny"', b'"ti\xc3ny"'))
    with pytest.raises(SceneFormatError, match=r"scene.json:3: not UTF-8"):
        sio.load_scene(root)


def test_pixels_near_the_image_edge_are_accepted(tmp_path, scene_files):
    """Clicks/corners just outside the image (tags cut by the border, off-image keypoints) are legitimate;
    the window is [-W, 2W] x [-H, 2H], bounds included."""
    scene_files[ANN][0]["uv"] = [-1280.0, 1440.0]
    scene_files[ANN][1]["uv"] = [2560.0, -720.0]
    scene_files[ANN][2]["sigma_px"] = 1e-4
    scene_files[ANN][4]["sigma_px"] = 1e4
    scene_files[S1][0]["tags"]["0"] = [[-3.5, 1.0], [40.0, -2.0], [45.0, 30.0], [-1.0, 35.0]]
    scene_files[RIG][0]["left"]["3"] = [[1270.0, 700.0], [1290.0, 702.0], [1288.0, 725.0], [1268.0, 722.0]]
    scene_files["scene.json"]["cameras"]["left"]["K"][0][0] = 1.0
    scene_files["scene.json"]["cameras"]["left"]["K"][1][1] = 1e7
    scene = sio.load_scene(write_scene(tmp_path, scene_files))
    assert scene.annotations.uv[:2].tolist() == [[-1280.0, 1440.0], [2560.0, -720.0]]


def test_pixel_bounds_need_the_spec(tmp_path):
    """Without the scene spec a reader cannot know the image size: no bounds."""
    p = tmp_path / "annotations.jsonl"
    p.write_text(json.dumps(_ann_row(uv=[1e6, 1e6])) + "\n")
    assert sio.load_annotations(p).uv.tolist() == [[1e6, 1e6]]


def test_rig_unknown_keys_still_allowed(tmp_path, scene_files):
    scene_files[RIG][0]["exposure_ms"] = 8.0                       # an extension: fine
    scene_files[RIG][0]["left_raw"] = {"3": _quad4}                 # both views present: an extension, not a typo
    scene_files[RIG][2]["comment"] = {"note": "right only"}         # not shaped like tags: fine
    scene_files[RIG][2]["center"] = {}                              # nothing would be lost
    scene = sio.load_scene(write_scene(tmp_path, scene_files))
    assert scene.rig.frame_numbers.tolist() == [100, 101, 105, 106]


def test_rig_extension_key_naming_its_view_is_allowed_when_a_view_is_missing(tmp_path, scene_files):
    row = next(r for r in scene_files[RIG] if "left" in r and "right" in r)
    row.pop("right")                                                 # that image was missing
    row["left_refined"] = copy.deepcopy(row["left"])                 # an extension of the left view
    assert sio.load_scene(write_scene(tmp_path, scene_files)).rig.frame_numbers.size == 4


def test_bad_flags_integers_and_permutations(tmp_path):
    p = tmp_path / "flags.json"
    click = {"line": 1, "object": "hammer", "frame": 1, "view": "left", "keypoint": 0, "residual_px": 9.0,
             "action": "dropped"}
    for clicks, relabels, frames, key in [
            ([{**click, "line": _huge}], [], [], "clicks[0].line"),
            ([{**click, "frame": _huge}], [], [], "clicks[0].frame"),
            ([{**click, "frame": -4}], [], [], "clicks[0].frame"),
            ([{**click, "keypoint": -1}], [], [], "clicks[0].keypoint"),
            ([], [{"object": "plate", "frame": _huge, "permutation": [1, 0, 2]}], [], "relabels[0].frame"),
            ([], [{"object": "plate", "frame": 3, "permutation": [1.0, 0, 2]}], [], "relabels[0].permutation"),
            ([], [{"object": "plate", "frame": 3, "permutation": [1, "0", 2]}], [], "relabels[0].permutation"),
            ([], [], [{"frame": _huge, "reason": "2 corners"}], "frames[0].frame")]:
        p.write_text(json.dumps({"format": "stereobj-ba.flags/1", "clicks": clicks, "relabels": relabels,
                                 "frames": frames}))
        with pytest.raises(SceneFormatError) as ei:
            sio.load_flags(p)
        assert "flags.json" in str(ei.value) and f"'{key}'" in str(ei.value), str(ei.value)


def test_bad_poses(tmp_path):
    labels = PoseLabels(np.array([1, 2, 3]), {"hammer": np.stack([np.eye(4)] * 3), "plate": np.stack([np.eye(4)] * 3)})
    p = tmp_path / "poses.jsonl"
    sio.save_poses(labels, p)
    good = p.read_text().splitlines()
    cases = [
        (2, json.dumps({"frame": 3, "left_T_object": {"hammer": np.eye(4).tolist()}}), "left_T_object"),
        (2, json.dumps({"frame": 3, "left_T_object": {"hammer": _scaled, "plate": np.eye(4).tolist()}}),
         "left_T_object.hammer"),
        (1, json.dumps({"frame": "2", "left_T_object": {}}), "frame"),
        (3, good[0][:-7], None),
    ]
    for i, line, key in cases:
        lines = list(good) + ([] if i < 3 else [""])
        lines[i] = line
        p.write_text("\n".join(lines) + "\n")
        with pytest.raises(SceneFormatError) as ei:
            sio.load_poses(p)
        assert f"poses.jsonl:{i + 1}" in str(ei.value)
        if key:
            assert f"'{key}'" in str(ei.value), str(ei.value)


def test_poses_duplicate_frame_rejected(tmp_path):
    row = {"frame": 5, "left_T_object": {"hammer": np.eye(4).tolist()}}
    p = tmp_path / "poses.jsonl"
    p.write_text(json.dumps(row) + "\n" + json.dumps(row) + "\n")
    with pytest.raises(SceneFormatError, match=r"poses.jsonl:2:.*'frame'"):
        sio.load_poses(p)


def test_bad_flags(tmp_path):
    p = tmp_path / "flags.json"
    for d, key in [({"format": "stereobj-ba.flags/9", "clicks": [], "relabels": [], "frames": []}, "format"),
                   ({"format": "stereobj-ba.flags/1", "clicks": [], "frames": []}, "relabels"),
                   ({"format": "stereobj-ba.flags/1", "clicks": {}, "relabels": [], "frames": []}, "clicks")]:
        p.write_text(json.dumps(d))
        with pytest.raises(SceneFormatError) as ei:
            sio.load_flags(p)
        assert "flags.json" in str(ei.value) and f"'{key}'" in str(ei.value)


def test_flags_bad_action_rejected(tmp_path):
    p = tmp_path / "flags.json"
    p.write_text(json.dumps({"format": "stereobj-ba.flags/1", "relabels": [], "frames": [],
                             "clicks": [{"line": 1, "object": "hammer", "frame": 1, "view": "left",
                                         "keypoint": 0, "residual_px": 9.0, "action": "deleted"}]}))
    with pytest.raises(SceneFormatError, match="action"):
        sio.load_flags(p)


# =========================================================================== atomic writes
def _leftovers(d: Path):
    return sorted(x.name for x in d.iterdir() if x.name.endswith(".tmp"))


def _old_then_fail(tmp_path, monkeypatch, patch):
    """Write a solution, patch something, try to write another one; return (path, old text)."""
    p = tmp_path / "solution" / "solution.json"
    sio.save_solution(_estimate({"summary": {"n": 1}}), p)
    old = p.read_text()
    patch(monkeypatch)
    with pytest.raises(Exception):
        sio.save_solution(_estimate({"summary": {"n": 2}}), p)
    monkeypatch.undo()
    return p, old


def test_atomic_write_dumps_fails(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("disk on fire")
    p, old = _old_then_fail(tmp_path, monkeypatch, lambda m: m.setattr(atomic.json, "dumps", boom))
    assert p.read_text() == old and _leftovers(p.parent) == []
    assert sio.load_solution(p).extra == {"summary": {"n": 1}}


def test_atomic_write_fails_mid_write(tmp_path, monkeypatch):
    real_fdopen = os.fdopen

    class HalfWriter:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, text):
            self.f.write(text[: len(text) // 2])
            self.f.flush()
            raise OSError(28, "No space left on device")

        def __getattr__(self, name):
            return getattr(self.f, name)

    p, old = _old_then_fail(tmp_path, monkeypatch,
                            lambda m: m.setattr(atomic.os, "fdopen", lambda *a, **k: HalfWriter(real_fdopen(*a, **k))))
    assert p.read_text() == old and _leftovers(p.parent) == []


@pytest.mark.parametrize("where", ["fsync", "replace"])
def test_atomic_write_fails_before_rename(tmp_path, monkeypatch, where):
    def boom(*a, **k):
        raise OSError(5, "I/O error")
    p, old = _old_then_fail(tmp_path, monkeypatch, lambda m: m.setattr(atomic.os, where, boom))
    assert p.read_text() == old and _leftovers(p.parent) == []


def test_atomic_write_interrupted(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise KeyboardInterrupt
    p = tmp_path / "poses.jsonl"
    labels = PoseLabels(np.array([1]), {"hammer": np.eye(4)[None]})
    sio.save_poses(labels, p)
    old = p.read_text()
    monkeypatch.setattr(atomic.os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        sio.save_poses(PoseLabels(np.array([2]), {"hammer": np.eye(4)[None]}), p)
    assert p.read_text() == old and _leftovers(tmp_path) == []


def test_nan_is_refused_on_write_and_old_file_kept(tmp_path):
    p = tmp_path / "solution.json"
    good = _estimate({"summary": {}})
    sio.save_solution(good, p)
    old = p.read_text()
    bad = replace(good, world_T_object={"hammer": np.full((4, 4), np.nan)})
    with pytest.raises(ValueError):
        sio.save_solution(bad, p)
    assert p.read_text() == old and _leftovers(tmp_path) == []


def test_atomic_write_success_leaves_no_temp(tmp_path):
    atomic.write_json_atomic(tmp_path / "sub" / "x.json", {"a": 1})
    atomic.write_jsonl_atomic(tmp_path / "sub" / "y.jsonl", [{"a": 1}, {"b": 2}])
    assert json.loads((tmp_path / "sub" / "x.json").read_text()) == {"a": 1}
    assert (tmp_path / "sub" / "y.jsonl").read_text() == '{"a":1}\n{"b":2}\n'
    assert _leftovers(tmp_path / "sub") == []


def test_symmetry_accepts_cad_keypoints_rounded_to_a_millimetre(tmp_path, scene_files):
    """The simulator's 2-fold twinpost, scaled to 0.6, turned 20 deg off its axes and rounded to 1 mm
    (as a CAD export may write it): its symmetry still passes; a wrong swap still fails."""
    from stereobj_ba.frames import rodrigues
    from stereobj_ba.simulate import simulate
    obj = simulate("small", 0).scene.spec.objects["twinpost"]
    perm = obj.symmetry.keypoint_permutations[0].tolist()
    R = rodrigues(np.array([np.radians(20.0), 0.0, 0.0]))
    kps = np.round(0.6 * obj.keypoints @ R.T + 0.0004, 3)
    ok = _load_object(tmp_path / "ok", copy.deepcopy(scene_files), kps.tolist(), [perm])
    assert ok.symmetry.keypoint_permutations.tolist() == [perm]
    wrong = list(range(len(perm)))
    wrong[0], wrong[1] = 1, 0
    e = _symmetry_error(tmp_path / "bad", scene_files, kps.tolist(), [wrong])
    assert "matches no rigid symmetry" in e.reason


def test_every_frame_number_the_readers_accept_has_graph_keys():
    from stereobj_ba import keys
    assert sio.MAX_FRAME < keys.FRAME_STRIDE
    keys.X(sio.MAX_FRAME), keys.R(99, sio.MAX_FRAME, keys.KP_STRIDE - 1)     # within GTSAM's 56-bit index
    assert keys.Q(0, sio.MAX_FRAME) != keys.Q(1, 0)


def test_a_killed_writers_temporaries_are_swept_and_a_live_ones_kept(tmp_path):
    import subprocess
    import sys
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    h = atomic._host()
    try:
        (tmp_path / f".x.json.{dead.pid}-{h}.abc.tmp").write_text("half")
        (tmp_path / f".x.json.{live.pid}-{h}.abc.tmp").write_text("in progress")
        (tmp_path / f".x.json.{dead.pid}-otherhost.abc.tmp").write_text("another host's: its pid is not ours")
        (tmp_path / f".y.json.{dead.pid}-{h}.abc.tmp").write_text("another file's")
        (tmp_path / f".x.json.{dead.pid}-{h}.dir.tmp").mkdir()
        atomic.write_json_atomic(tmp_path / "x.json", {"a": 1}, sweep=True)
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            ["x.json", f".x.json.{live.pid}-{h}.abc.tmp", f".x.json.{dead.pid}-otherhost.abc.tmp",
             f".y.json.{dead.pid}-{h}.abc.tmp"])
    finally:
        live.kill()
        live.wait()


def test_a_failed_write_names_the_file_not_its_temporary_and_a_first_solution_leaves_nothing(tmp_path, monkeypatch):
    import errno

    from stereobj_ba.io import outputs
    real = os.replace

    def full(src, dst):
        if str(dst).endswith("poses.jsonl") and ".tmp" in str(dst):     # the staged copy
            raise OSError(errno.ENOSPC, "No space left on device", str(dst))
        return real(src, dst)

    class R:                                   # just what write_solution reads of a SolveResult
        summary = {"input_hash": "h", "objects_not_solved": {}}
        estimate = _estimate({"summary": {}})
        labels = PoseLabels(np.array([1]), {"hammer": np.eye(4)[None]})
        flags = Flags([], [], [])

    monkeypatch.setattr(atomic.os, "replace", full)
    out = tmp_path / "new" / "solution"
    with pytest.raises(OSError) as e:
        outputs.write_solution(R(), out)
    assert e.value.filename == str(out / "poses.jsonl")
    assert not out.exists() and (tmp_path / "new").exists()

    def last_fails(src, dst):                  # poses.jsonl and flags.json are in place, solution.json is not
        if str(dst) == str(out / "solution.json"):
            raise OSError(errno.EIO, "Input/output error", str(src))
        return real(src, dst)
    monkeypatch.setattr(atomic.os, "replace", real)
    monkeypatch.setattr(outputs.os, "replace", last_fails)
    with pytest.raises(OSError):
        outputs.write_solution(R(), out)
    assert not out.exists()                    # not a poses.jsonl without its solution.json


# --------------------------------------------------------------------------- the writers' directory lock
def test_a_directory_lock_waits_for_its_holder_then_times_out_with_one_line(tmp_path):
    import threading
    import time

    from stereobj_ba.errors import StereoObjBAError
    d = tmp_path / "out"
    held, released, got = threading.Event(), [], []

    def holder():
        with atomic.dir_lock(d):
            held.set()
            time.sleep(0.3)
            released.append(time.monotonic())

    t = threading.Thread(target=holder)
    t.start()
    held.wait()
    with pytest.raises(StereoObjBAError, match=f"{d}: another stereobj-ba process is writing there"):
        with atomic.dir_lock(d, wait_s=0.05):
            pass
    with atomic.dir_lock(d, wait_s=5):
        got.append(time.monotonic())
    t.join()
    assert got[0] >= released[0]                 # it waited for the holder
    assert list(d.iterdir()) == []               # and left nothing in the directory


def test_a_directory_lock_whose_holder_removed_the_directory_makes_it_again(tmp_path):
    import threading

    d = tmp_path / "out"
    held, go = threading.Event(), threading.Event()

    def holder():
        with atomic.dir_lock(d):
            held.set()
            go.wait()
            d.rmdir()                            # a failed first write takes the directory it made

    t = threading.Thread(target=holder)
    t.start()
    held.wait()
    threading.Timer(0.2, go.set).start()
    with atomic.dir_lock(d, wait_s=5):
        assert d.is_dir()
        (d / "x").write_text("written under the lock")
    t.join()
    assert (d / "x").read_text() == "written under the lock"


def test_a_file_system_that_refuses_a_directory_flock_writes_unlocked(tmp_path, monkeypatch):
    # Linux runs flock on NFS as an fcntl lock, which an exclusive lock on a read-only (directory) descriptor
    # cannot take (EBADF): every solve there failed with a bare "Bad file descriptor"
    import errno
    import fcntl

    def refuse(fd, op):
        raise OSError(errno.EBADF, "Bad file descriptor")
    monkeypatch.setattr(fcntl, "flock", refuse)
    d = tmp_path / "out"
    with atomic.dir_lock(d):
        (d / "x").write_text("written unlocked")
    assert (d / "x").read_text() == "written unlocked"

    def broken(fd, op):
        raise OSError(errno.EIO, "Input/output error")
    monkeypatch.setattr(fcntl, "flock", broken)
    with pytest.raises(OSError) as e:            # any other failure is an error, naming the directory
        with atomic.dir_lock(d):
            pass
    assert e.value.filename == str(d)


def test_a_discrete_symmetry_must_list_every_symmetry(tmp_path, scene_files):
    """A square plate's 90 deg turn alone: its 180 and 270 deg turns are symmetries too, and a scorer or
    a relabel that did not know them would call the 180 deg twin 90 deg wrong."""
    sq = [[0.04, 0.0, 0.0], [0.0, 0.04, 0.0], [-0.04, 0.0, 0.0], [0.0, -0.04, 0.0], [0.0, 0.0, 0.02]]
    e = _symmetry_error(tmp_path / "a", copy.deepcopy(scene_files), sq, [[0, 1, 2, 3, 4], [1, 2, 3, 0, 4]])
    assert e.key.endswith("keypoint_permutations") and "[2, 3, 0, 1, 4]" in e.reason
    assert "applying [1] then [1]" in e.reason               # the file's indices (the listed identity counts)
    obj = _load_object(tmp_path / "b", copy.deepcopy(scene_files), sq,
                       [[1, 2, 3, 0, 4], [2, 3, 0, 1, 4], [3, 0, 1, 2, 4]])
    assert len(obj.symmetry.keypoint_permutations) == 3


@pytest.mark.parametrize("where, key", [
    ("object", "symetry"), ("object", "Symmetry"), ("object", "symmetries"), ("continuous", "piont"),
    ("continuous", "Point")])
def test_a_misspelt_symmetry_key_is_refused(tmp_path, scene_files, where, key):
    """A typo would make a symmetric object asymmetric, or put its axis through the origin, silently (a
    required key misspelt is refused as missing already)."""
    o = {"model": "models/thing.ply", "keypoints": _PLATE}
    sym = ({"type": "continuous", "axis": [0, 0, 1], "point": [0.01, 0, 0]} if where == "continuous" else
           {"type": "discrete", "keypoint_permutations": [[1, 0, 3, 2]]})
    if where == "object":
        o[key] = sym
    else:
        real = "point"
        sym[key] = sym.pop(real)
        o["symmetry"] = sym
    scene_files["scene.json"]["objects"]["thing"] = o
    with pytest.raises(SceneFormatError) as ei:
        sio.load_scene_spec(write_scene(tmp_path, scene_files) / "scene.json")
    assert ei.value.key.endswith(key) and "unknown key" in ei.value.reason, str(ei.value)


def test_positions_that_are_not_metres_are_refused(tmp_path, scene_files):
    sf = copy.deepcopy(scene_files)
    sf["scene.json"]["rig"]["left_T_right"][0][3] = 120.0            # a 12 cm baseline in millimetres
    with pytest.raises(SceneFormatError, match="rig.left_T_right.*baseline of 120 m is implausible"):
        sio.load_scene_spec(write_scene(tmp_path / "a", sf) / "scene.json")
    sf = copy.deepcopy(scene_files)
    tag = next(iter(sf["scene.json"]["board"]["tags"]))
    sf["scene.json"]["board"]["tags"][tag]["world_T_tag"][1][3] = 1e200
    with pytest.raises(SceneFormatError, match="world_T_tag.*translation of 1e200 m is implausible"):
        sio.load_scene_spec(write_scene(tmp_path / "b", sf) / "scene.json")


def test_a_rotation_rounded_too_coarsely_says_how_far_off_it_is(tmp_path, scene_files):
    from stereobj_ba.frames import make_T, rodrigues
    T = make_T(rodrigues(np.array([0.3, -0.2, 0.5])), np.array([0.12, 0.0, 0.0]))
    scene_files["scene.json"]["rig"]["left_T_right"] = np.round(T, 4).tolist()
    with pytest.raises(SceneFormatError, match=r"rig.left_T_right.*within 1e-5: off by [0-9.e-]+; write rotations"):
        sio.load_scene_spec(write_scene(tmp_path, scene_files) / "scene.json")


def test_annotations_pickled_before_their_extra_keys_existed_still_save(tmp_path, scene_files):
    # unpickling runs no __post_init__: the missing field read as None and save_annotations failed
    import pickle
    root = write_scene(tmp_path, scene_files)
    ann = sio.load_scene(root).annotations
    old = Annotations.__new__(Annotations)
    old.__setstate__({k: v for k, v in pickle.loads(pickle.dumps(ann)).__dict__.items() if k != "extra"})
    sio.save_annotations(old, tmp_path / "again.jsonl")
    assert sio.load_annotations(tmp_path / "again.jsonl").select(np.ones(len(ann), bool)) == replace(
        ann, extra=None, line=np.arange(1, len(ann) + 1))


@pytest.mark.parametrize("scale", [1000.0, 100.0])
def test_board_positions_in_millimetres_beside_sizes_in_metres_are_refused(tmp_path, scene_files, scale):
    """Under the 1,000 m guard, such a board had failed later as 'no rig frame could be posed' (55.7 px)."""
    sf = copy.deepcopy(scene_files)
    for t in sf["scene.json"]["board"]["tags"].values():
        for r in range(3):
            t["world_T_tag"][r][3] *= scale
    with pytest.raises(SceneFormatError) as ei:
        sio.load_scene_spec(write_scene(tmp_path, sf) / "scene.json")
    assert ei.value.key.startswith("board.tags.") and ei.value.key.endswith(".world_T_tag")
    assert "times their size" in ei.value.reason and "metres" in ei.value.reason


def test_a_marker_size_in_centimetres_is_refused(tmp_path, scene_files):
    """3.5 'm' passed the 5 m tag guard and failed later as 'Levenberg-Marquardt made no step'."""
    sf = copy.deepcopy(scene_files)
    m = next(iter(sf["scene.json"]["markers"]))
    sf["scene.json"]["markers"][m]["size"] = 3.5
    with pytest.raises(SceneFormatError) as ei:
        sio.load_scene_spec(write_scene(tmp_path, sf) / "scene.json")
    assert ei.value.key == f"markers.{m}.size" and "implausible for a marker" in ei.value.reason


def test_a_noisy_tags_folded_quad_is_read_and_a_reversed_one_refused():
    """Noise may fold a tiny tag's quad (simulated detections at 10x the noise did): only an order that
    turns the whole quad round is refused."""
    from stereobj_ba.io.scene_io import _quad_fault
    sq = square(50.0, 60.0, 3.0, 0.3)
    folded = [[0.0, 0.0], [10.0, 0.0], [10.0, -0.4], [0.0, -0.2]]   # an edge-on tag, BR and BL moved by noise
    assert _quad_fault(sq) == "" and _quad_fault(folded) == ""
    assert "counter-clockwise" in _quad_fault(sq[::-1])
    assert "counter-clockwise" in _quad_fault([sq[i] for i in (1, 0, 3, 2)])
