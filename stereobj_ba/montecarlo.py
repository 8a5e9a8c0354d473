"""Monte Carlo check of the analytic covariance (the paper's method, extended to tag corners).

Measurements are re-sampled from the solved model: every static corner, rig
corner and click is replaced by its prediction at the solution plus noise of
the sigma the covariance used (recipe sigma x estimated scale, through the
lens Jacobian). Each sample is re-solved by the same joint graph; the spread
of the re-solved keypoints around the solution is the Monte Carlo keypoint
RMSE. Samples run in parallel on ``workers`` processes.
"""
from __future__ import annotations

import os
from dataclasses import replace
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from .clickgeom import click_cameras, click_world_points
from .errors import StereoObjBAError
from .covariance import CovarianceReport, _graph_at
from .frames import corner_points, inv_T, se3_log
from .initialize import project_ideal
from .measurements import build_measurements
from .recipe import solved_recipe
from .residuals import residual_rows
from .robust import solved_clicks
from .scene import BOARD, Scene, SceneEstimate


def predicted_ideal(scene: Scene, meas, sol: SceneEstimate, click_rows) -> dict:
    """family -> (rows, (n, 2) ideal-pixel predictions at the solution)."""
    rows = residual_rows(meas, sol, click_rows)
    out = {}
    st = meas.static
    r = rows["static_corners"]
    board = scene.spec.board_corners_world()
    wp = np.array([board[t][c] if tg == BOARD else sol.marker_corners_world[t][c]
                   for t, c, tg in zip(st.tag[r], st.corner[r], st.target[r])]).reshape(-1, 3)
    names = scene.spec.static_cameras
    cTw = np.array([inv_T(sol.world_T_static[names[i]]) for i in st.cam[r]]).reshape(-1, 4, 4)
    K = np.array([scene.camera(names[i]).K for i in st.cam[r]]).reshape(-1, 3, 3)
    out["static_corners"] = (r, _proj(cTw, wp, K))
    rig = scene.spec.rig
    K2 = np.array([scene.camera(rig.left).K, scene.camera(rig.right).K])
    c_T_l = np.array([np.eye(4), inv_T(rig.left_T_right)])
    rc = meas.rig
    r = rows["rig_corners"]
    fi = np.searchsorted(sol.rig_frames, rc.frame[r])
    wp = corner_points(sol.marker_corners_world, rc.tag[r], rc.corner[r])
    out["rig_corners"] = (r, _proj(c_T_l[rc.view[r]] @ inv_T(sol.world_T_left[fi]), wp, K2[rc.view[r]]))
    ck = meas.clicks
    r = rows["clicks"]
    cTw, Kc, _ = click_cameras(scene, sol, ck, r)
    out["clicks"] = (r, _proj(cTw, click_world_points(scene, sol, ck, r), Kc))
    return out


def _proj(cTw, wp, K):
    pc = np.einsum("nij,nj->ni", cTw[:, :3, :3], wp) + cTw[:, :3, 3]
    return project_ideal(pc, K)[0]


def _sample(meas, pred: dict, scales: dict, rng) -> object:
    tables = {"static_corners": meas.static, "rig_corners": meas.rig, "clicks": meas.clicks}
    new = {}
    for fam, tab in tables.items():
        rows, uv = pred[fam]
        z = rng.standard_normal((len(rows), 2))
        noise = np.linalg.solve(tab.sqrt_info[rows], z[..., None])[..., 0] * scales[fam]
        uvn = tab.uv.copy()
        uvn[rows] = uv + noise
        new[fam] = replace(tab, uv=uvn)
    return replace(meas, static=new["static_corners"], rig=new["rig_corners"], clicks=new["clicks"])


_STATE = {}


def _state(scene, sol, recipe, scales, click_rows, pred, meas) -> dict:
    return dict(scene=scene, sol=sol, recipe=recipe, scales=scales, click_rows=click_rows, pred=pred, meas=meas)


def _init_worker(scene, sol, recipe, scales, click_rows, pred, meas, parent: int | None = None):
    """A worker process's state (one per process: the module's _STATE)."""
    from .procs import die_with_parent
    die_with_parent(parent)          # a worker process dies with the command
    _STATE.update(_state(scene, sol, recipe, scales, click_rows, pred, meas))


def _run(seed: int, state: dict | None = None) -> dict:
    """One re-solve; ``state``: in the calling process (workers=1) its own, so that two threads' runs
    do not share the module's (a second thread's scene had replaced the first's mid-run)."""
    from .solve import extract_estimate, optimize
    s = _STATE if state is None else state
    meas = _sample(s["meas"], s["pred"], s["scales"], np.random.default_rng(seed))
    bundle = _graph_at(s["scene"], meas, s["recipe"], s["sol"], s["scales"], s["click_rows"])
    values, _, _, _, status = optimize(bundle, s["recipe"], s["scene"], warm=True)
    est = extract_estimate(s["scene"], values, s["sol"], sorted(s["sol"].marker_corners_world))
    out = {n: se3_log(inv_T(s["sol"].world_T_object[n]) @ T) for n, T in est.world_T_object.items()}
    out[_STATUS] = status
    return out


_STATUS = ("status",)        # a re-solve's LM status, beside its objects' errors (a key no object name is)


def monte_carlo(scene: Scene, solution: SceneEstimate, report: CovarianceReport, n: int, *, workers: int = 2,
                seed: int = 0) -> dict:
    """Re-solve ``n`` re-sampled scenes; per object the Monte Carlo keypoint RMSE beside the analytic one."""
    from .scene import as_estimate, as_scene
    scene, solution = as_scene(scene, "monte_carlo"), as_estimate(solution, "monte_carlo")
    for what, v in (("n", n), ("workers", workers)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise StereoObjBAError(f"monte_carlo: {what} must be a positive integer, got {v!r}")
    recipe = report.recipe if report.recipe is not None else solved_recipe(solution)
    meas, click_rows, _ = solved_clicks(scene, build_measurements(scene, recipe), solution, recipe.outliers.downweight)
    pred = predicted_ideal(scene, meas, solution, click_rows)
    args = (scene, solution, recipe, report.sigma_scales, click_rows, pred, meas)
    seeds = [seed * 100003 + i for i in range(n)]
    workers = max(1, min(workers, os.cpu_count() or 1, n))
    if workers == 1 or mp.current_process().daemon:
        # in this process (also inside a daemonic worker, a multiprocessing Pool's or Dask's, which may not
        # start processes of its own)
        state = _state(*args)
        runs = [_run(s, state) for s in seeds]
    else:
        # an executor (a worker that dies, e.g. killed for memory, is an error, where a Pool would hang);
        # interrupted (Ctrl-C, SIGTERM), its queued chunks are cancelled and its workers stopped at once
        ex = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_init_worker,
                                 initargs=(*args, os.getpid()))
        try:
            runs = list(ex.map(_run, seeds, chunksize=max(1, n // (4 * workers))))
        except BaseException as e:
            procs = list((getattr(ex, "_processes", None) or {}).values())     # CPython's; no public handle
            # a broken pool's own manager thread terminates and joins its workers (and may have taken them
            # off _processes already): it is waited for too, so none outlives the error (seen under load in
            # CI). Taken before shutdown, which drops the executor's handle on it.
            manager = getattr(ex, "_executor_manager_thread", None)
            ex.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.terminate()
            for p in procs:
                p.join(5)
            if manager is not None:
                manager.join(10)
            if isinstance(e, BrokenProcessPool):
                raise StereoObjBAError(f"a Monte Carlo worker process died (killed, e.g. for memory?): try fewer "
                                       f"--workers or samples than {workers} / {n}") from None
            raise
        ex.shutdown()
    # a re-solve that stopped at the iteration cap still counts (its spread is the check's), and is counted
    out = {"samples": n, "objects": {}, "not_converged": sum(r.pop(_STATUS) != "converged" for r in runs)}
    from .covariance import best_move_projector, keypoint_jacobian
    for oname, oc in report.objects.items():
        xi = np.array([r[oname] for r in runs if oname in r])
        # the observable part only: each error less its best move along the unobservable directions, as
        # the analytic keypoint RMSE takes it
        xi = xi @ best_move_projector(scene.spec.objects[oname].keypoints, oc.unobservable).T
        J = keypoint_jacobian(solution.world_T_object[oname], scene.spec.objects[oname].keypoints)
        d = np.einsum("kij,sj->ski", J, xi)
        mc = float(np.sqrt(np.mean(np.sum(d**2, -1))))
        out["objects"][oname] = {"keypoint_rmse_m": mc, "analytic_keypoint_rmse_m": oc.keypoint_rmse_m,
                                 "ratio": mc / oc.keypoint_rmse_m if oc.keypoint_rmse_m > 0 else None}
    mcs = [v["keypoint_rmse_m"] for v in out["objects"].values()]
    ans = [v["analytic_keypoint_rmse_m"] for v in out["objects"].values()]
    out["mean_keypoint_rmse_m"] = float(np.mean(mcs)) if mcs else None
    out["mean_analytic_keypoint_rmse_m"] = float(np.mean(ans)) if ans else None
    return out
