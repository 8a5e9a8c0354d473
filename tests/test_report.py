"""Reports and evaluation of degenerate scenes: no object solved, no rig frame in common with the
ground truth, no mesh, empty sections. Every page and table comes out whole and never says "nan";
the evaluation dict is strict JSON."""
from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest

import stereobj_ba as sb
from stereobj_ba.covariance import ObjectCovariance
from stereobj_ba.evaluate import evaluate, format_evaluation
from stereobj_ba.report import format_report, html_report
from stereobj_ba.simulate import simulate, write_scene

N_FRAMES = 40


def _no_nan(text: str) -> None:
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]*", "", text)     # the plots' bytes may spell it
    assert not re.search(r"\bnan\b|\binf\b", text, re.IGNORECASE), text


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("report_sim")
    sim = simulate("small", 5, n_frames=N_FRAMES)
    write_scene(sim, d)
    return d, sim.truth


@pytest.fixture(scope="module")
def solved(sim_dir):
    d, truth = sim_dir
    scene = sb.load_scene(d)
    return scene, truth, sb.solve(scene).estimate


@pytest.fixture(scope="module")
def no_objects(tmp_path_factory, sim_dir):
    """The reviewer's case: scene.json (and ground_truth.json) with "objects": {}, no annotations.jsonl."""
    src, _ = sim_dir
    d = tmp_path_factory.mktemp("report_noobj")
    for name in ("scene.json", "ground_truth.json"):
        js = json.loads((src / name).read_text())
        js["objects"] = {}
        (d / name).write_text(json.dumps(js))
    (d / "detections").mkdir()
    for p in (src / "detections").iterdir():
        (d / "detections" / p.name).write_bytes(p.read_bytes())
    scene = sb.load_scene(d)
    sol = sb.solve(scene).estimate
    rep = sb.covariance(scene, sol, frames=[int(f) for f in sol.rig_frames[:2]], rig_sigmas=True)
    return scene, sol, rep


def _valid_page(page: str) -> None:
    assert page.startswith("<!doctype html>") and page.rstrip().endswith("</body></html>")
    _no_nan(page)


def test_html_report_without_objects(no_objects):
    scene, sol, rep = no_objects
    assert not rep.objects and rep.frames and rep.static_cameras
    res = {"rig_corners": np.ones((5, 2)), "clicks": np.zeros((0, 2))}
    page = html_report(rep, scene, sol, res)
    _valid_page(page)
    assert "no object solved" in page and "<table>" not in page
    assert page.count("<img") == 2                     # residuals and the rig trajectory, no object plots
    # nothing at all to plot: no residuals (or only NaN ones), no rig sigmas, no static cameras, no frames
    bare = replace(rep, static_cameras={}, frames=[], rig_translation_sigma_m={}, timings={})
    page = html_report(bare, scene, sol, {"clicks": np.full((3, 2), np.nan), "rig_corners": np.zeros((0, 2))})
    _valid_page(page)
    assert "no object solved" in page and "<img" not in page
    _valid_page(html_report(bare, scene, sol, {}))


def test_text_report_without_objects(no_objects):
    scene, _, rep = no_objects
    text = format_report(rep, scene)
    assert "no object solved" in text and "static camera" in text
    assert "kp RMSE mm" not in text                    # no empty object table
    _no_nan(text)
    bare = replace(rep, static_cameras={}, frames=[], timings={},
                   monte_carlo={"samples": 3, "objects": {}})
    text = format_report(bare, scene)
    assert "static camera" not in text and "time:" not in text and "no object solved" in text
    _no_nan(text)


def test_reports_with_missing_numbers(no_objects, solved):
    """A Monte Carlo ratio of None (analytic RMSE 0), a NaN Monte Carlo RMSE, no expected ADD: '-'."""
    scene, sol, rep = no_objects
    o = ObjectCovariance("thing", np.eye(6) * 1e-8, np.tile(np.eye(3) * 1e-8, (4, 1, 1)), np.zeros((0, 6)), 0.5)
    mc = {"samples": 3, "objects": {"thing": {"keypoint_rmse_m": float("nan"), "analytic_keypoint_rmse_m": 0.0,
                                              "ratio": None}}}
    rep1 = replace(rep, objects={"thing": o}, monte_carlo=mc, frames=[replace(rep.frames[0], keypoint_rmse_m={})])
    text = format_report(rep1, scene)
    _no_nan(text)
    assert "ratio -" in text and "Monte Carlo -" in text
    scene2, _, sol2 = solved
    name = next(iter(scene2.spec.objects))
    rep2 = sb.covariance(scene2, sol2)
    rep2 = replace(rep2, objects={**rep2.objects, name: replace(rep2.objects[name], expected_add_m=None, expected_adds_m=None)})
    page = html_report(rep2, scene2, sol2, {})
    _valid_page(page)
    assert f"<td>{name}</td>" in page and "<td>-</td>" in page


def _strict(ev: dict) -> None:
    json.dumps(ev, allow_nan=False)


def test_evaluate_without_common_rig_frames(solved, tmp_path):
    """ground_truth.json with an empty rig.world_T_left: no label metrics, a dash, strict JSON."""
    scene, truth, sol = solved
    p = tmp_path / "ground_truth.json"
    sb.save_ground_truth(replace(truth, rig_frames=np.zeros(0, np.int64), world_T_left=np.zeros((0, 4, 4))), p)
    gt = sb.load_ground_truth(p)
    assert len(gt.rig_frames) == 0
    ev = evaluate(scene, sol, gt)
    _strict(ev)
    assert ev["objects"] and all("label_keypoint_rmse_mm" not in r for r in ev["objects"].values())
    assert all(np.isfinite(r["keypoint_rmse_mm"]) for r in ev["objects"].values())
    assert ev["rig"]["frames_compared"] == 0 and ev["rig"]["rotation_deg"] == {}
    text = format_evaluation(ev)
    _no_nan(text)
    rows = text.splitlines()[1:1 + len(ev["objects"])]
    assert all(r.split()[-1] == "-" for r in rows), text
    assert "rig frames: 0 of 0 compared" in text
    # the other way round: a solution without rig frames (arrays of any empty shape)
    est = replace(sol, rig_frames=np.array([], np.int64), world_T_left=np.array([]))
    ev = evaluate(scene, est, truth)
    _strict(ev)
    _no_nan(format_evaluation(ev))
    assert all("label_keypoint_rmse_mm" not in r for r in ev["objects"].values())


def test_evaluate_without_mesh_or_objects(solved, tmp_path):
    scene, truth, sol = solved
    name = next(iter(scene.spec.objects))
    no_mesh = replace(scene, root=tmp_path)            # no models/ under it
    ev = evaluate(no_mesh, sol, truth)
    _strict(ev)
    r = ev["objects"][name]
    assert "add_mm" not in r and "adds_mm" not in r and "add_metric" not in r and "label_keypoint_rmse_mm" in r
    with_mesh = evaluate(scene, sol, truth)["objects"]
    for n, row in with_mesh.items():          # both metrics for every object (one schema), ADD-S <= ADD
        assert row["adds_mm"] <= row["add_mm"] + 1e-9
        assert row["add_metric"] == ("add" if scene.spec.objects[n].symmetry.type == "none" else "adds")
    text = format_evaluation(ev)
    _no_nan(text)
    assert text.splitlines()[1].split()[4] == "-"
    # an object not solved, and none at all
    ev = evaluate(scene, replace(sol, world_T_object={}), truth)
    _strict(ev)
    assert ev["mean_keypoint_rmse_mm"] is None
    assert "not solved" in format_evaluation(ev)
    _no_nan(format_evaluation(ev))
    ev["objects"] = {}
    _no_nan(format_evaluation(ev))
    # every float in a normal evaluation is finite
    _strict(evaluate(scene, sol, truth))


def test_add_is_the_mean_over_every_stored_vertex(solved, tmp_path):
    # as the BOP toolkit computes it: each vertex the model file stores counts, duplicates and all (no
    # merging, no subsampling); checked against a hand computation on a model with duplicated vertices
    import shutil

    import trimesh
    scene, truth, sol = solved
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "none")
    obj = scene.spec.objects[name]
    root = tmp_path / "scene"
    shutil.copytree(scene.root, root, ignore=shutil.ignore_patterns("solution"))
    m = trimesh.load(root / obj.model, force="mesh", process=False)
    v = np.concatenate([m.vertices, m.vertices[:3], m.vertices[:3]])       # three vertices stored 3 times
    rng = np.random.default_rng(4)
    v = np.concatenate([v, v[rng.integers(0, len(v), 2500)] + rng.normal(0, 1e-3, (2500, 3))])
    f = np.concatenate([m.faces, len(m.vertices) + np.array([[0, 1, 2], [3, 4, 5]])])
    trimesh.Trimesh(v, f, process=False).export(root / obj.model)
    ev = evaluate(replace(scene, root=root), sol, truth)["objects"][name]
    Te, Tt = sol.world_T_object[name], truth.world_T_object[name]
    d = np.linalg.norm((v @ Te[:3, :3].T + Te[:3, 3]) - (v @ Tt[:3, :3].T + Tt[:3, 3]), axis=1)
    assert ev["add_mm"] == pytest.approx(np.mean(d) * 1e3, rel=1e-9)


def test_a_symmetric_objects_rotation_error_is_the_smallest_over_its_symmetries(solved):
    # the twin nearest in keypoints is the nearest in rotation only for errors under ~90 degrees: beyond,
    # evaluate gave the keypoint twin's angle (176.5 deg where the group's smallest was 109.5)
    from scipy.spatial.transform import Rotation
    scene, truth, sol = solved
    name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "discrete")
    obj, Tg = scene.spec.objects[name], truth.world_T_object[name]
    c = obj.keypoints - obj.keypoints.mean(0)
    # the group's rotations, fitted here with scipy (S c[i] = c[p[i]]), not with the code under test
    group = [np.eye(3)] + [Rotation.align_vectors(c[np.asarray(p)], c)[0].as_matrix()
                           for p in obj.symmetry.keypoint_permutations]
    rng = np.random.default_rng(0)
    worse = 0
    for R in Rotation.random(300, random_state=rng).as_matrix():
        D = np.eye(4)
        D[:3, :3] = R
        est = replace(sol, world_T_object={**sol.world_T_object, name: Tg @ D})
        got = evaluate(scene, est, truth)["objects"][name]["rotation_deg"]
        want = min(np.degrees(Rotation.from_matrix(S.T @ R).magnitude()) for S in group)   # (Tg S)^-1 Tg D
        assert got == pytest.approx(want, abs=1e-4)
        worse += np.degrees(Rotation.from_matrix(R).magnitude()) > want + 1
    assert worse > 30                        # the symmetries did matter in many of the draws


def test_a_body_of_revolution_is_scored_by_its_axis_whatever_its_keypoints():
    """About a continuous symmetry's axis the phase is no error: the rotation error is the angle between
    the axes, and the twin of the truth the one nearest in keypoint distance (closed form, checked on a
    fine grid), or for keypoints all on the axis (any phase fits them; the truth itself scored 179 deg)
    the one nearest in rotation."""
    from types import SimpleNamespace as NS

    from stereobj_ba.evaluate import _axis_rotation, axis_angle_deg, closest_twin
    from stereobj_ba.frames import inv_T, make_T, rodrigues, rotation_angle
    rng = np.random.default_rng(0)
    a = np.array([0.0, 0.0, 1.0])
    for kps in (np.array([[0.01, 0, 0], [0.01, 0, 0.1]]), np.array([[0.0, 0, 0], [0.002, 0, 0.05], [0.03, 0.01, 0.0]])):
        obj = NS(symmetry=NS(type="continuous", axis=a, point=np.array([0.01, 0.0, 0.0])), keypoints=kps)
        for _ in range(4):
            Tt = make_T(rodrigues(rng.standard_normal(3)), rng.standard_normal(3))
            tilt = rodrigues(np.cross(a, rng.standard_normal(3)) * 0.002)
            Te = Tt @ _axis_rotation(obj, rng.uniform(-3, 3)) @ make_T(tilt, rng.standard_normal(3) * 1e-3)
            axes = np.degrees(np.arccos(np.clip((Te[:3, :3] @ a) @ (Tt[:3, :3] @ a), -1, 1)))
            assert axis_angle_deg(obj, Te, Tt) == pytest.approx(axes, abs=1e-6)
            tw = closest_twin(obj, Te, Tt)
            if kps.shape[0] == 2:          # on the axis: nearest in rotation, its error the axes' angle
                assert np.degrees(rotation_angle((inv_T(tw) @ Te)[:3, :3])) == pytest.approx(axes, abs=1e-6)
            else:                          # nearest in keypoint distance
                e = Te[:3, :3] @ kps.T
                d = [np.sum(((Tt @ _axis_rotation(obj, t))[:3, :3] @ kps.T + (Tt @ _axis_rotation(obj, t))[:3, 3:]
                             - e - Te[:3, 3:]) ** 2) for t in np.linspace(-np.pi, np.pi, 20001)]
                got = np.sum((tw[:3, :3] @ kps.T + tw[:3, 3:] - e - Te[:3, 3:]) ** 2)
                assert got <= min(d) * (1 + 1e-9)
            assert axis_angle_deg(obj, Tt, Tt) < 1e-9


def test_an_object_named_with_dollars_is_drawn_as_named(sim_dir, tmp_path):
    # matplotlib read "$...$" in a name as mathtext: "box_$2^$" raised a ValueError (covariance --html
    # exited with a traceback), "$x_1$" was typeset
    import shutil
    src, _ = sim_dir
    d = tmp_path / "scene"
    shutil.copytree(src, d, ignore=shutil.ignore_patterns("solution"))
    s = json.loads((d / "scene.json").read_text())
    old = next(iter(s["objects"]))
    new = "box_$2^$ <&>"
    s["objects"] = {(new if k == old else k): v for k, v in s["objects"].items()}
    (d / "scene.json").write_text(json.dumps(s))
    rows = [json.loads(x) for x in (d / "annotations.jsonl").read_text().splitlines()]
    (d / "annotations.jsonl").write_text("".join(json.dumps({**r, "object": new if r["object"] == old else r["object"]})
                                                 + "\n" for r in rows))
    scene = sb.load_scene(d)
    sol = sb.solve(scene).estimate
    page = html_report(sb.covariance(scene, sol), scene, sol, {})
    _valid_page(page)
    assert "<td>box_$2^$ &lt;&amp;&gt;</td>" in page


def test_a_long_object_name_keeps_the_report_columns_apart(solved):
    # names of 14 or more characters ran into the next column ("frametwin..." in the per-frame table)
    scene, _, sol = solved
    rep = sb.covariance(scene, sol, frames=[int(sol.rig_frames[0])])
    long = "a_rather_long_object_name"
    o = next(iter(rep.objects.values()))
    fc = rep.frames[0]
    rep = replace(rep, objects={long: o}, frames=[replace(fc, keypoint_rmse_m={long: next(iter(fc.keypoint_rmse_m.values()))})])
    text = format_report(rep, scene)
    row = next(ln for ln in text.splitlines() if ln.startswith(long))
    assert row.split()[0] == long and float(row.split()[1]) == pytest.approx(o.keypoint_rmse_m * 1e3, abs=1e-3)
    header = next(ln for ln in text.splitlines() if ln.lstrip().startswith("frame"))
    assert header.split() == ["frame", long]
