"""Keeping the solve's head: symmetric relabelling of click sets and the click outlier test.

No gtsam of their own (the studentized test takes covariance.keypoint_jacobian). Both work on the ideal-pixel click table (measurements.Clicks) and
a current estimate:

- :func:`best_permutations`: for every (object, frame) click set of a
  discretely symmetric object, the keypoint permutation under which the clicks
  fit the current pose best. The contract: under world_T_object * S the point
  labelled i appears where keypoint p[i] was, so an annotator who labelled the
  symmetric twin wrote label i at true keypoint p[i]; reading label i as
  keypoint p[i] undoes it.
- :func:`click_outliers`: the chi-square test of every click's whitened
  residual at a stated confidence, with the click family's scale estimated
  robustly (median) so that the outliers themselves do not inflate it.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .clickgeom import click_cameras, click_world_points
from .errors import StereoObjBAError
from .initialize import project_ideal
from .measurements import Clicks, Measurements
from .scene import Scene, SceneEstimate

RELABEL_MIN_GAIN = 9.0      # whitened chi-square a permutation must gain over the current labels (3 sigma)
CHI2_2_MEDIAN = 2.0 * np.log(2.0)   # median of the chi-square distribution with 2 degrees of freedom


def chi2_2_quantile(p: float) -> float:
    """Quantile of chi-square with 2 dof (an exponential of mean 2): -2 ln(1 - p)."""
    return float(-2.0 * np.log1p(-p))


def chi2_1_quantile(p: float) -> float:
    """Quantile of chi-square with 1 dof: the square of the standard normal's (1 + p) / 2 quantile
    (stdlib, so the solve does not import scipy.stats: 0.3 s)."""
    from statistics import NormalDist
    return float(NormalDist().inv_cdf((1.0 + p) / 2.0) ** 2)


def permutations(obj) -> np.ndarray:
    """(s + 1, n) the identity and the object's listed keypoint permutations."""
    n = len(obj.keypoints)
    perms = [np.arange(n)]
    if obj.symmetry.type == "discrete":
        perms += [np.asarray(p) for p in obj.symmetry.keypoint_permutations]
    return np.array(perms)


def predict_clicks(scene: Scene, est: SceneEstimate, ck: Clicks, rows: np.ndarray, keypoint: np.ndarray,
                   world_T_object: dict | None = None) -> np.ndarray:
    """Ideal-pixel predictions (n, 2) of the given keypoint ids for click rows (nan if behind/unposed)."""
    wp = click_world_points(scene, est, ck, rows, keypoint, world_T_object)
    cTw, K, posed = click_cameras(scene, est, ck, rows)
    out = np.full((len(rows), 2), np.nan)
    pc = np.einsum("nij,nj->ni", cTw[:, :3, :3], wp) + cTw[:, :3, 3]
    ok = posed & np.all(np.isfinite(pc), 1) & (pc[:, 2] > 1e-6)
    if ok.any():
        out[ok] = project_ideal(pc[ok], K[ok])[0]
    return out


def _whitened(ck: Clicks, rows, pred, scale: float = 1.0) -> np.ndarray:
    """(n, 2) click residuals whitened by their sigmas times ``scale`` (nan where unpredicted)."""
    return np.einsum("nij,nj->ni", ck.sqrt_info[rows] / scale, pred - ck.uv[rows])


def _whitened_sq(ck: Clicks, rows, pred, scale: float):
    e = np.sum(_whitened(ck, rows, pred, scale) ** 2, 1)
    return np.where(np.isfinite(e), e, 1e12)


def best_permutations(scene: Scene, est: SceneEstimate, ck: Clicks, rows: np.ndarray, scale: float = 1.0,
                      world_T_object: dict | None = None, min_gain: float = RELABEL_MIN_GAIN) -> dict:
    """(object index, frame) -> permutation to apply to the *current* labels (only where it helps)."""
    out = {}
    for oi, obj in enumerate(scene.spec.objects.values()):
        if obj.symmetry.type != "discrete":
            continue
        r = rows[ck.obj[rows] == oi]
        if len(r) == 0:
            continue
        perms = permutations(obj)
        frames, inv = np.unique(ck.frame[r], return_inverse=True)
        cost = np.zeros((len(perms), len(frames)))
        for j, p in enumerate(perms):
            e = _whitened_sq(ck, r, predict_clicks(scene, est, ck, r, p[ck.keypoint[r]], world_T_object), scale)
            cost[j] = np.bincount(inv, e, minlength=len(frames))
        best = np.argmin(cost, 0)
        for fi, f in enumerate(frames):
            if best[fi] != 0 and cost[0, fi] - cost[best[fi], fi] > min_gain:
                out[(oi, int(f))] = perms[best[fi]]
    return out


def apply_permutations(ck: Clicks, relabels: dict) -> Clicks:
    """Read each relabelled (object, frame) click set's label i as keypoint p[i]."""
    if not relabels:
        return ck
    kp = ck.keypoint.copy()
    for (oi, f), p in relabels.items():
        m = (ck.obj == oi) & (ck.frame == f)
        kp[m] = np.asarray(p)[kp[m]]
    return replace(ck, keypoint=kp)


def solved_clicks(scene: Scene, meas: Measurements, solution: SceneEstimate, downweight: float):
    """The clicks as a solve left them, read back from its summary (flags): its symmetric relabels
    applied, a downweighted click's sigma times ``downweight``.

    Returns (meas with those clicks, rows the solve used: in solved frames minus the dropped ones,
    rows its noise estimate used: minus every flagged one)."""
    summary = solution.extra.get("summary", {})
    names = list(scene.spec.objects)
    relabels = {}
    for r in summary.get("relabels", []):
        if r["object"] not in names:
            continue
        p = np.asarray(r["permutation"], int)
        n_kp = len(scene.spec.objects[r["object"]].keypoints)
        if sorted(p.tolist()) != list(range(n_kp)):
            raise StereoObjBAError(f"solution summary relabels: {r['object']!r} frame {r['frame']}: "
                                   f"{p.tolist()} is not a permutation of its {n_kp} keypoints")
        relabels[(names.index(r["object"]), int(r["frame"]))] = p
    ck = apply_permutations(meas.clicks, relabels)
    placed = [names.index(n) for n in solution.world_T_object if n in names]   # an unplaced object's clicks wait
    rows = np.flatnonzero(np.isin(ck.frame, solution.rig_frames) & np.isin(ck.obj, placed))
    flagged = summary.get("flagged_clicks", [])
    dropped = [c["line"] for c in flagged if c.get("action") == "dropped"]
    down = np.isin(ck.line, [c["line"] for c in flagged if c.get("action") == "downweighted"])
    if down.any():
        f = np.where(down, float(downweight), 1.0)
        ck = replace(ck, sigma_px=ck.sigma_px * f, sqrt_info=ck.sqrt_info / f[:, None, None])
    rows = rows[~np.isin(ck.line[rows], dropped)]
    return replace(meas, clicks=ck), rows, rows[~np.isin(ck.line[rows], [c["line"] for c in flagged])]


def compose(total: dict, new: dict, n_kp: dict) -> dict:
    """Accumulate permutations relative to the file's labels: label i -> total[i], then -> new[total[i]]."""
    out = dict(total)
    for key, p in new.items():
        base = out.get(key, np.arange(n_kp[key[0]]))
        out[key] = np.asarray(p)[base]
    return {k: v for k, v in out.items() if not np.array_equal(v, np.arange(len(v)))}


def click_outliers(scene: Scene, est: SceneEstimate, ck: Clicks, rows: np.ndarray, confidence: float,
                   scale: float | None = None, weight: np.ndarray | None = None, objects_free: bool = True):
    """Chi-square test of each click's studentized residual.

    ``weight`` (over rows) is each click's weight in the fit that gave ``est``: 1 in it, 0 dropped,
    1/downweight^2 downweighted (default: all 1); ``objects_free`` False (recipe free.objects) when the
    fit held the object poses. Each residual is whitened by its own covariance in that fit,
    ``I - 2 w A + J Sigma2 J^T`` (A = J Sigma J^T, J the click's whitened Jacobian on its object's
    parameters, Sigma their covariance from the object's weighted clicks and priors, Sigma2 their
    covariance under these weights; rig poses taken as known; see _residual_covariance): a click the fit
    leans on is not excused for having pulled the fit toward it, and a dropped one is judged against
    the pose without it. In a linear model both give the same statistic, so a click's verdict does not
    flip with its own exclusion. Directions of a residual that the fit all but absorbs (covariance
    eigenvalue below TESTABLE, e.g. along the rim for a continuous object's lone click in a frame, whose
    phase takes it) cannot be tested reliably (dividing by a tiny variance magnifies linearisation
    error); the rest is tested with that many degrees of freedom (2, 1, or 0: never flagged). The
    graph's robust kernel (Huber) weights are left out of the leverages on purpose: with them, a good
    click that a gross one pushed beyond the kernel's knee lost its leverage and was flagged with it
    (the in/out agreement then holds within the knee, not beyond it).

    Returns (flagged mask over rows, studentized squared residuals, robust click scale used). The scale
    (x the recipe's sigmas) is, unless given, sqrt(median(e) / median(chi2_2)) over the clicks tested in
    both directions, so a tenth of gross errors does not inflate it, shrunk toward 1 (the recipe's sigma)
    as if that were SCALE_PRIOR_DOF redundant measurements: scale^2 = (SCALE_PRIOR_DOF + r m) /
    (SCALE_PRIOR_DOF + r), m that median ratio and r the summed residual variances of the clicks in the fit (an
    object of few clicks gives one draw for all its statistics).
    """
    rows = np.asarray(rows, int)
    w = np.ones(len(rows)) if weight is None else np.asarray(weight, float)
    pred = predict_clicks(scene, est, ck, rows, ck.keypoint[rows])
    r = _whitened(ck, rows, pred)                                                # recipe sigmas
    ok = np.all(np.isfinite(r), 1)
    lam, V = np.linalg.eigh(_residual_covariance(scene, est, ck, rows, w, objects_free))
    keep = ok[:, None] & (lam > TESTABLE)
    z = np.einsum("nji,nj->ni", V, np.where(ok[:, None], r, 0.0))                # in C's eigenbasis
    e = np.where(ok, np.sum(np.where(keep, z**2 / np.where(keep, lam, 1.0), 0.0), 1), 1e12)
    dof = np.where(ok, keep.sum(1), 2)
    if scale is None:
        both = ok & (dof == 2)
        med = float(np.median(e[both]) / CHI2_2_MEDIAN) if both.any() else 1.0
        # the median is of as many independent pieces as the fit has redundant measurements (an object of
        # 4 clicks in one view has 2: its 4 statistics are one draw), so with few it is shrunk toward the
        # recipe's sigma, weighted as SCALE_PRIOR_DOF measurements. Else a low draw flagged a good click,
        # the fit without it was tighter still, and the scale fell (5 clicks per object: 0.70, 0.56, 0.31,
        # 3 good clicks flagged and the click sigma estimated 0.18 px where it was 1)
        r = float(np.sum(np.where(ok & (w >= 1.0), lam.sum(1), 0.0)))
        scale = max(float(np.sqrt((SCALE_PRIOR_DOF + r * med) / (SCALE_PRIOR_DOF + r))), 1e-6)
    e = np.where(ok, e / scale**2, e)
    limit = np.where(dof == 2, chi2_2_quantile(confidence), chi2_1_quantile(confidence))
    return (dof > 0) & (e > limit), e, scale


SCALE_PRIOR_DOF = 10.0     # the recipe's click sigma counts as this many redundant measurements in the test's scale
TESTABLE = 0.05            # a residual direction keeping less of its noise's variance than this is not tested
GAUGE_INFO = 1e12           # the prior holding a fixed pose direction (gauge, or free.objects = false), whitened units


def _residual_covariance(scene: Scene, est: SceneEstimate, ck: Clicks, rows: np.ndarray, w: np.ndarray,
                         objects_free: bool = True):
    """(n, 2, 2) covariance of each click's whitened residual in the weighted fit (click_outliers).

    The fit's parameters per object are its pose and, for a continuous-symmetry object, one phase per
    annotated frame (about the axis; the pose's own rotation about it held by the gauge prior, each
    phase by its weak prior), as the graph has them; ``objects_free`` False holds the poses (the phases
    stay free). The priors count as measurements of their own (their information enters Sigma2 too)."""
    from .covariance import keypoint_jacobian  # (covariance imports this module)
    from .graph.build import PHASE_PRIOR_SIGMA
    n = len(rows)
    C = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    wp = click_world_points(scene, est, ck, rows)
    cTw, K, posed = click_cameras(scene, est, ck, rows)
    pc = np.einsum("nij,nj->ni", cTw[:, :3, :3], wp) + cTw[:, :3, 3]
    ok = posed & np.all(np.isfinite(pc), 1) & (pc[:, 2] > 1e-6)
    for oi, obj in enumerate(scene.spec.objects.values()):
        m = np.flatnonzero(ok & (ck.obj[rows] == oi))
        if len(m) == 0 or obj.name not in est.world_T_object:
            continue
        ph = est.phases.get(obj.name) or {}
        continuous = obj.symmetry.type == "continuous" and bool(ph)
        if not objects_free and not continuous:
            continue                                          # nothing of the fit moves: covariance I
        T = est.world_T_object[obj.name]
        body = (wp[m] - T[:3, 3]) @ T[:3, :3]                # the point in the object's frame (its phase included)
        dp = keypoint_jacobian(T, body)
        _, Juv = project_ideal(pc[m], K[m])
        J = ck.sqrt_info[rows[m]] @ Juv @ cTw[m, :3, :3] @ dp                     # (m, 2, 6) on the pose
        P = np.zeros((6, 6))                                                      # prior information
        if not objects_free:
            P += GAUGE_INFO * np.eye(6)
        if continuous:
            tw = obj.symmetry_twist
            frames = np.array(sorted(ph))
            fi = np.searchsorted(frames, ck.frame[rows[m]])
            has = (fi < len(frames)) & (frames[np.minimum(fi, len(frames) - 1)] == ck.frame[rows[m]])
            Jp = np.zeros((len(m), 2, len(frames)))
            Jp[np.flatnonzero(has), :, fi[has]] = J[has] @ tw                     # d / d phase of that frame
            J = np.concatenate([J, Jp], 2)
            u = tw / np.linalg.norm(tw)
            P = np.pad(P + GAUGE_INFO * np.outer(u, u), (0, len(frames)))
            # the graph's phase prior is on Q_f's tangent along the unit twist: information |tw|^2 / sigma^2
            P[6:, 6:] += np.eye(len(frames)) * (tw @ tw) / PHASE_PRIOR_SIGMA**2
        JtJ = np.einsum("nki,nkj->nij", J, J)
        wm = w[m]
        Sig = np.linalg.pinv(np.einsum("n,nij->ij", wm, JtJ) + P, rcond=1e-14, hermitian=True)
        Sig2 = Sig @ (np.einsum("n,nij->ij", wm**2, JtJ) + P) @ Sig
        JSJ = J @ Sig @ np.swapaxes(J, 1, 2)
        C[m] = np.eye(2) - 2 * wm[:, None, None] * JSJ + J @ Sig2 @ np.swapaxes(J, 1, 2)
    return (C + np.swapaxes(C, 1, 2)) / 2
