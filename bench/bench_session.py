"""The live session (iSAM2) against batch re-solves, on paperlike scenes of full length.

For each seed: a paperlike scene (--frames rig frames, 2,100 by default, as the paper's scans); one
object's last --new-frames annotated frames are held back, the rest solved. Then the held-back clicks
are added one at a time:
- session: sb.Session(...).add_click per click (one iSAM2 update), then one settle();
- warm: solve(scene, start=previous) once per added frame (the batch path an annotation tool would take);
- cold: solve(scene) of the final click set.
Figures: the session's set-up time, per-click latency (median / 95th percentile), the batch re-solves'
wall times, how far the session's object is from (a) Gauss-Newton to convergence on exactly the
factors iSAM2 holds and (b) the cold batch solve of the same clicks, and the calibration of the
predicted click ellipses: over every solved frame where the object is in view, the squared
Mahalanobis distance of the true keypoint projection (ground truth, noise-free) from the prediction,
whose mean is 2 for calibrated 2x2 covariances (errors of one object's keypoints are correlated: the
mean over one scene is one draw of its pose error, so read the mean over seeds).

--continuous adds a body of revolution (``cup``) and holds back its frames instead: each new frame's
first click fits that frame's phase about the axis in the session. Its ellipses are checked in its
annotated frames, against the truth in the annotator's phase of each (elsewhere a rim keypoint's place
about the axis is free).

Usage:
    python bench/bench_session.py [--seeds 1 2 3] [--frames 2100] [--object bracket] [--new-frames 2]
                                  [--continuous]
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np

import stereobj_ba as sb
from stereobj_ba import keys
from stereobj_ba.frames import inv_T
from stereobj_ba.graph.build import elimination_ordering
from stereobj_ba.simulate import simulate, write_scene
from stereobj_ba.suggest import candidate_frames

VIEWS = ("left", "right")


def kpw(scene, name, T):
    kp = scene.spec.objects[name].keypoints
    return kp @ T[:3, :3].T + T[:3, 3]


def gauss_newton(graph, values):
    p = gtsam.GaussNewtonParams()
    p.setRelativeErrorTol(1e-14)
    p.setMaxIterations(20)
    p.setLinearSolverType("SEQUENTIAL_CHOLESKY")
    p.setOrdering(elimination_ordering(values))
    return gtsam.GaussNewtonOptimizer(graph, values, p).optimize()


def true_pose(truth, obj, name, f):
    """The object's true pose as frame f's labels fit it (a body of revolution: in the annotator's phase)."""
    phases = truth.extra.get("noise", {}).get("continuous_phase", {}).get(name, {})
    return obj.pose_in_frame(truth.world_T_object[name], {int(k): v for k, v in phases.items()}, int(f))


def calibration(s, scene, truth, name, frames):
    """Mean squared Mahalanobis distance (2 dof) of the true projections from the predictions."""
    rig = scene.spec.rig
    obj = scene.spec.objects[name]
    kp = obj.keypoints
    d2 = []
    for f in frames:
        i = int(np.searchsorted(truth.rig_frames, f))
        for v in VIEWS:
            p = s.predict(name, int(f), v)
            cam = scene.camera(rig.left if v == "left" else rig.right)
            Tc = truth.world_T_left[i] @ (np.eye(4) if v == "left" else rig.left_T_right)
            pc = (inv_T(Tc) @ true_pose(truth, obj, name, f) @ np.c_[kp, np.ones(len(kp))].T).T[:, :3]
            ok = p.visible & ~p.free & (pc[:, 2] > 0)
            r = cam.project(pc[ok]) - p.uv[ok]
            d2 += list(np.einsum("ni,nij,nj->n", r, np.linalg.inv(p.cov[ok]), r))
    return float(np.mean(d2)), len(d2)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--frames", type=int, default=2100)
    ap.add_argument("--object", default="bracket")
    ap.add_argument("--new-frames", type=int, default=2)
    ap.add_argument("--continuous", action="store_true", help="hold back frames of the body of revolution (cup)")
    ap.add_argument("--calibration-frames", type=int, default=60, help="frames per seed for the ellipse check")
    ap.add_argument("--out", type=Path, default=Path("bench/out/session"))
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        sim = simulate("paperlike", seed, n_frames=args.frames, continuous_object=args.continuous)
        d = args.out / f"seed{seed}{'c' if args.continuous else ''}"
        write_scene(sim, d)
        scene = sb.load_scene(d)
        name = next(n for n, o in scene.spec.objects.items() if o.symmetry.type == "continuous") \
            if args.continuous else args.object
        a = scene.annotations
        held = np.unique(a.frame[a.object == name])[-args.new_frames:]
        m = (a.object == name) & np.isin(a.frame, held)
        base = replace(scene, annotations=a.select(~m))
        new = a.select(m)
        r0 = sb.solve(base)
        t = time.perf_counter()
        s = sb.Session(base, r0)
        t_setup = time.perf_counter() - t
        lat, first = [], []
        for i in range(len(new)):
            r = s.add_click(name, int(new.frame[i]), VIEWS[new.view[i]], int(new.keypoint[i]), new.uv[i])
            assert r.how == "incremental", r
            lat.append(r.seconds)
            if i == 0 or new.frame[i] != new.frame[i - 1]:
                first.append(r.seconds)
        o = keys.O(list(scene.spec.objects).index(name))
        gn = gauss_newton(s.isam.getFactorsUnsafe(), s.isam.calculateEstimate()).atPose3(o).matrix()
        dev_update = np.abs(kpw(scene, name, s.world_T_object(name)) - kpw(scene, name, gn)).max()
        t = time.perf_counter()
        s.settle()
        t_settle = time.perf_counter() - t
        dev_settle = np.abs(kpw(scene, name, s.world_T_object(name)) - kpw(scene, name, gn)).max()
        # the batch path: a warm re-solve after each added frame, and a cold one of the final set
        prev, t_warm = r0, []
        for f in held:
            mk = ~((a.object == name) & np.isin(a.frame, held[held > f]))
            t = time.perf_counter()
            prev = sb.solve(replace(scene, annotations=a.select(mk)), start=prev)
            t_warm.append(time.perf_counter() - t)
        t = time.perf_counter()
        cold = sb.solve(scene)
        t_cold = time.perf_counter() - t
        dev_cold = np.abs(kpw(scene, name, s.world_T_object(name)) -
                          kpw(scene, name, cold.estimate.world_T_object[name])).max()
        err_kp = sb.evaluate(scene, s.estimate, sim.truth)["objects"][name]["keypoint_rmse_mm"]
        err_cold = sb.evaluate(scene, cold.estimate, sim.truth)["objects"][name]["keypoint_rmse_mm"]
        vis = candidate_frames(scene, s.estimate, name)
        if args.continuous:           # its annotated frames (elsewhere its rim keypoints are free about the axis)
            vis = np.intersect1d(s.estimate.rig_frames, a.frame[a.object == name])
        pick = vis[np.linspace(0, len(vis) - 1, min(args.calibration_frames, len(vis))).astype(int)]
        nees, n_pred = calibration(s, scene, sim.truth, name, pick)
        t = time.perf_counter()
        s.predict(name, int(pick[0]), "left")
        t_pred = time.perf_counter() - t
        rows.append(dict(setup=t_setup, lat=lat, first=first, settle=t_settle, warm=t_warm, cold=t_cold, dev_update=dev_update,
                         dev_settle=dev_settle, dev_cold=dev_cold, nees=nees, pred=t_pred))
        print(f"seed {seed}: {len(r0.estimate.rig_frames)} frames, {len(new)} clicks added to {name!r}: session set-up "
              f"{t_setup:.2f} s; per click {np.median(lat) * 1e3:.0f} ms median, {np.percentile(lat, 95) * 1e3:.0f} ms "
              f"95th pct; settle {t_settle * 1e3:.0f} ms; warm re-solve {np.mean(t_warm):.2f} s per frame, cold "
              f"{t_cold:.2f} s; predict {t_pred * 1e3:.0f} ms; a new frame's first click "
              f"{', '.join(format(x * 1e3, '.0f') for x in first)} ms", flush=True)
        print(f"   object vs GN on the session's graph: {dev_update * 1e6:.1f} um after the updates, "
              f"{dev_settle * 1e6:.1f} um after settle; vs the cold batch solve {dev_cold * 1e6:.1f} um; "
              f"keypoint RMSE vs truth: session {err_kp:.3f} mm, batch {err_cold:.3f} mm")
        print(f"   ellipses: mean squared Mahalanobis distance of the true projections {nees:.2f} over {n_pred} "
              f"predictions in {len(pick)} frames (2 if calibrated)")
    lat = np.concatenate([r["lat"] for r in rows])
    print()
    print(f"per click: {np.median(lat) * 1e3:.0f} ms median ({np.percentile(lat, 95) * 1e3:.0f} ms 95th pct) against "
          f"{np.mean([np.mean(r['warm']) for r in rows]):.2f} s for a warm batch re-solve and "
          f"{np.mean([r['cold'] for r in rows]):.2f} s cold "
          f"({np.mean([np.mean(r['warm']) for r in rows]) / np.median(lat):.0f}x / "
          f"{np.mean([r['cold'] for r in rows]) / np.median(lat):.0f}x); set-up "
          f"{np.mean([r['setup'] for r in rows]):.2f} s; a new frame's first click "
          f"{np.median(np.concatenate([r['first'] for r in rows])) * 1e3:.0f} ms median")
    print(f"accuracy: max {max(r['dev_update'] for r in rows) * 1e6:.1f} um from GN on the same graph after the "
          f"updates, {max(r['dev_settle'] for r in rows) * 1e6:.1f} um after one settle; "
          f"max {max(r['dev_cold'] for r in rows) * 1e6:.1f} um from the cold batch solve")
    print(f"ellipse calibration: mean squared Mahalanobis distance {np.mean([r['nees'] for r in rows]):.2f} "
          f"(per seed {', '.join(format(r['nees'], '.2f') for r in rows)}; 2 if calibrated)")


if __name__ == "__main__":
    main()
