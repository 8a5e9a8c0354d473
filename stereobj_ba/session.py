"""A live annotation session: the solve's graph in iSAM2, clicks added and removed one at a time.

Inside an annotation tool the annotator clicks one keypoint at a time and wants the object's pose,
the predicted position of the next keypoint and its uncertainty ellipse at once. A batch re-solve of a
2,100-frame scene takes ~1 s warm-started (``solve(..., start=...)``), ~3-4 s cold; this keeps the
solve's joint graph in iSAM2 (GTSAM's incremental smoother) and adds each click as one projection
factor, so only the cliques from that frame's rig pose to the root are re-factorised
(``python bench/bench_session.py``).

Example:
    >>> import stereobj_ba as sb
    >>> scene = sb.load_scene("data_samples/small")                      # doctest: +SKIP
    >>> s = sb.Session(scene)                                            # solves it first
    >>> p = s.predict("hammer", frame=40, view="left")                   # where to click, 2x2 px covariances
    >>> r = s.add_click("hammer", 40, "left", 3, p.uv[3] + [0.4, -0.2])  # one factor, ~0.1 s
    >>> r.flagged, r.residual_sigmas, s.world_T_object("hammer")
    >>> s.resolve()                                                      # the full solve (outliers, sigmas)

What the session does per click is what the batch solve does with the same clicks, except three things
that only a full solve re-examines, so ``resolve()`` (a warm-started batch solve) runs them:
- the noise scales stay the solve's;
- the outlier test of a new click is predictive (its residual against the current estimate, with the
  prediction's covariance plus the click noise, chi-square with 2 dof at the recipe's confidence); an
  earlier click is not tested again;
- symmetric click sets are read with the solve's relabels; a new frame's labels are taken as clicked.
A continuous-symmetry object's new frame gets its own pose as the batch graph has it, its phase about
the axis fitted to the frame's first click that fixes it (alone, to within PHASE_FIX_SIGMA: a keypoint
off the axis; that click's test is then its distance from the keypoint's orbit, chi-square with 1 dof).
Clicks before it that cannot (on or by the axis, or flagged) wait for it and are tested and go in with
it (``changed`` lists those whose flag it changed); a frame clicked only on the axis waits for
``resolve()``. So does a click that fits two phases (a rim seen edge-on, whose near and far sides
project alike: another phase within PHASE_RIVAL_CHI2): the next click's phase is fitted with the
frame's unflagged waiting clicks. A click the session cannot add as one factor (the object is not placed yet; a click that
fixes the phase of a frame whose pose no such click fixed, e.g. one a solve posed from its axis alone or
whose clicks were all removed; iSAM2 refusing the update) triggers ``resolve()`` itself, and its result
says so (``how == "re-solved"``); one that no solve could use yet (a frame no solve posed, or an
unplaced object's clicks short of the placement rule, initialize.can_place) is kept for later
(``how == "waiting"``, with ``why``). Removing a click that leaves an object's clicks in the graph short
of that rule re-solves too (the batch solve would not place it from them: e.g. 3 clicks in one view
fit several poses). An edit whose solve fails leaves the session as it was.

Click ids: the scene's annotation rows are 0..n-1, new clicks get n, n+1, ... and keep their ids
through ``resolve()``. ``annotations`` is the current click set (lines 1..n in that order), to save.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from . import keys
from .camera import ideal_sqrt_information
from .covariance import _dims, _joint, keypoint_jacobian
from .errors import StereoObjBAError
from .frames import inv_T
from .graph.build import _cal, noise_models, phase_prior, phased_frame_ties
from .initialize import can_place, fit_phase, placement_rule, points_about_axis, project_ideal
from .scene import Annotations, Scene, SceneEstimate
from .solve import SolveResult, extract_estimate, pose_labels, solve
from .robust import chi2_1_quantile, chi2_2_quantile
from .suggest import rig_pose_jacobian

VIEWS = ("left", "right")
WILDFIRE = 1e-9           # see _adopt


@dataclass(frozen=True)
class ClickPrediction:
    """Where an object's keypoints should be clicked in one frame and view.

    keypoint: (n,) ids; uv: (n, 2) raw pixels; cov: (n, 2, 2) raw px^2, the prediction's covariance
    from the pose uncertainty (add the click noise sigma_px^2 I to judge a click); visible: (n,) in
    the image and in front of the camera (occlusion by the meshes is not checked here);
    free: (n,) a continuous-symmetry object's keypoint off its axis in a frame without its clicks (its
    place around the axis is the annotator's choice: cov leaves that out).
    """

    frame: int
    view: str
    keypoint: np.ndarray
    uv: np.ndarray
    cov: np.ndarray
    visible: np.ndarray
    free: np.ndarray
    sigma_px: float          # the recipe's click noise times the solve's scale (raw px, per axis)
    permutation: np.ndarray | None = None   # the solve read this frame's labels so: label k is keypoint p[k]


@dataclass(frozen=True)
class ClickResult:
    """What adding a click did. how: "incremental" (iSAM2 updates: one, repeated while it moves the object
    CONVERGED_STEP_M or more), "re-solved" (resolve()) or
    "waiting" (kept for a later solve; ``why`` says why). residual_px / residual_sigmas: the click against
    its prediction before it was added (raw px; the predictive test's sqrt(chi2)); flagged: the test put
    it out (dropped) or downweighted it; changed: the ids of other clicks whose flag a re-solve changed, or
    of the waiting clicks of a body of revolution's frame that this click posed (tested then) whose flag
    it changed. A body of revolution's new frame is posed from a click that fixes its phase: a flagged one
    does not (it is tested again once a click does)."""

    id: int
    how: str
    flagged: bool
    residual_px: float | None
    residual_sigmas: float | None
    seconds: float
    why: str | None = None
    changed: tuple = ()


@dataclass
class _Click:
    object: str
    frame: int
    view: int
    keypoint: int
    uv: np.ndarray
    sigma_px: float          # nan: the recipe's
    removed: bool = False
    flagged: bool = False
    factor: int | None = None            # its projection factor's index in iSAM2 (None: not in the graph)
    solved: bool = False                 # the last full solve had it
    waits_for_phase: bool = False        # a continuous object's click in a frame not posed yet (see _WAIT)
    fixes_phase: bool | None = None      # it fixes its frame's phase about the axis (None: not judged yet)
    extra: dict | None = None            # its annotations.jsonl line's keys outside the contract's (kept)


_WAIT = ("a body of revolution's frame is posed from a click that fixes its phase about the axis (a keypoint "
         "off the axis, sigma <= 0.1 rad): this one waits for one (or resolve())")
_WAIT_RIVAL = ("two phases about the axis fit this frame's clicks (a rim seen edge-on: its near and far sides "
               "look alike): this one waits for a click that tells them apart (or resolve())")
PHASE_RIVAL_CHI2 = 3.84   # another phase fitting within this (chi-square 1 dof, 95 %) leaves the frame unposed
PHASE_FIX_SIGMA = 0.1     # rad: a click fixes its frame's phase if it alone gives it this sigma or less
# an edit's iSAM2 update that moved the object's keypoints less than this is not repeated: a Gauss-Newton step
# s from a stale linearisation leaves about c s^2, c ~ 1.5e-5 / um for an object just placed from 4 clicks
# (steps of 3664, 197, 0.19 um), so 50 um leaves well under 0.1 um; a click on a placed object moves it less
CONVERGED_STEP_M = 5e-5
MAX_UPDATES = 6           # iSAM2 updates an edit may take (Gauss-Newton steps) to converge


class Session:
    """A solved scene kept live for an annotation tool (module docstring)."""

    def __init__(self, scene: Scene, result: SolveResult | None = None, recipe=None,
                 relinearize_threshold: float = 0.01):
        """scene: its clicks are the session's first; result: its solve (solve(scene, recipe)), or None to
        solve it here with ``recipe`` (name, path or GraphRecipe; default "default"). A recipe given with a
        result must be the result's."""
        if not isinstance(scene, Scene):
            raise StereoObjBAError(f"Session(scene, ...): scene must be a Scene (load_scene), got {type(scene).__name__}")
        if result is not None and not isinstance(result, SolveResult):
            raise StereoObjBAError(f"Session(scene, result, ...): result must be a SolveResult (solve(scene)), got "
                                   f"{type(result).__name__}; give the recipe by keyword: Session(scene, recipe=...)")
        if not (isinstance(relinearize_threshold, (int, float, np.integer, np.floating))
                and not isinstance(relinearize_threshold, bool) and math.isfinite(relinearize_threshold)
                and relinearize_threshold >= 0):
            raise StereoObjBAError(f"relinearize_threshold must be a non-negative number, got {relinearize_threshold!r}")
        self.scene = scene
        self.relinearize_threshold = float(relinearize_threshold)
        a = scene.annotations
        self._clicks = [_Click(str(a.object[i]), int(a.frame[i]), int(a.view[i]), int(a.keypoint[i]),
                               np.array(a.uv[i], float), float(a.sigma_px[i]), extra=a.extra[i])
                        for i in range(len(a))]
        if result is not None and recipe is not None:
            from .recipe import GraphRecipe, load_recipe
            given = recipe if isinstance(recipe, GraphRecipe) else load_recipe(recipe)
            if given.settings_only() != result.recipe.settings_only():      # the same settings by any name
                raise StereoObjBAError(f"Session: the recipe given is not the one the result was solved with "
                                       f"({result.recipe.name!r}): give one of the two")
        if result is None:
            result = solve(scene, "default" if recipe is None else recipe)
        elif result.bundle is None and result.values is not None:     # e.g. unpickled: its graph did not travel
            self._check_result(result, scene)
            result = solve(scene, result.recipe, start=result)
        self._adopt(result)

    def __reduce__(self):
        raise TypeError("a Session holds a live iSAM2 and cannot be pickled or copied: keep its clicks "
                        "(save_annotations(session.annotations, ...)) and its solve (session.resolve(), a SolveResult "
                        "that pickles), and rebuild with Session(scene_with_those_clicks, result)")

    # ----------------------------------------------------------------- the graph
    def _adopt(self, result: SolveResult, scene: Scene | None = None) -> None:
        """Take a solve (of ``scene``, default the session's) into a new iSAM2 and map every click to its
        factor. All or nothing: if it raises, the session is as it was."""
        scene = self.scene if scene is None else scene
        if result.bundle is None or result.values is None:
            raise StereoObjBAError("a live session needs a joint solve (the sequential recipe builds no graph)")
        self._check_result(result, scene)
        names = list(scene.spec.objects)
        relabels = {(r["object"], int(r["frame"])): np.asarray(r["permutation"]) for r in result.flags.relabels}
        bundle = result.bundle
        # Cholesky, as the batch solve; QR where Cholesky loses a pivot to the stiff ties (an object placed
        # from its first 4 clicks in one view, as covariance.py does; slower, so only then)
        for factorization in ("CHOLESKY", "QR"):
            try:
                isam = self._new_isam(factorization)
                res = isam.update(bundle.graph, result.values)
                break
            except RuntimeError as e:
                err = e
        else:
            raise StereoObjBAError(f"iSAM2 cannot factorise the solve's graph ({str(err).strip().splitlines()[0]})")
        idx = list(res.getNewFactorsIndices())
        live = [i for i, c in enumerate(self._clicks) if not c.removed]
        # lines of the scene the solve read; an unsolved object's clicks wait untested (the flags the solve
        # left it, docs/format-extensions.md, judged a pose its clicks did not determine)
        flagged = {int(d["line"]) for d in result.flags.clicks if not d.get("object_not_solved")}
        lines = scene.annotations.line
        factor = {}
        ck = result.measurements.clicks                 # clicks fragment -> measurement rows -> annotation rows
        frag = next(f for f in bundle.fragments if f.family == "clicks")
        off = bundle.offsets["clicks"]
        for j, row in enumerate(frag.rows):
            factor[live[int(ck.row[row])]] = idx[off + j]
        test_scale = self._robust_scale(result, scene)
        # commit
        self.scene, self.result, self.recipe, self.isam = scene, result, result.recipe, isam
        self._factorization, self._names, self._relabels, self._test_scale = factorization, names, relabels, test_scale
        self._scale = float(result.summary.get("sigma_scales", {}).get("clicks", 1.0))
        self._frames = set(int(f) for f in result.estimate.rig_frames)
        self._markers = sorted(result.initialization.world_T_marker)
        for c in self._clicks:
            c.factor, c.flagged, c.waits_for_phase, c.fixes_phase = None, False, False, None
        for r, i in enumerate(live):
            self._clicks[i].flagged = int(lines[r]) in flagged
            self._clicks[i].factor = factor.get(i)
            self._clicks[i].solved = True
        self._broken = False
        self._estimate = None

    @staticmethod
    def _check_result(result: SolveResult, scene: Scene) -> None:
        from .solve import input_hash
        if result.summary.get("input_hash") != input_hash(scene, result.recipe):
            raise StereoObjBAError("the solve result is not of this scene's clicks and files (its input hash differs): "
                                   "pass the result of solve(scene), or no result")

    def _new_isam(self, factorization: str):
        p = gtsam.ISAM2Params()
        p.setFactorization(factorization)
        p.setRelinearizeThreshold(_thresholds(self.relinearize_threshold))
        p.relinearizeSkip = 1
        # back-substitution stops where the change is below the wildfire threshold: GTSAM's default 1e-3
        # (m, rad) is the size of our whole error budget
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(WILDFIRE)
        p.setOptimizationParams(gn)
        return gtsam.ISAM2(p)

    def _robust_scale(self, result: SolveResult, scene: Scene) -> float:
        """The click scale the batch outlier test judges with (robust.click_outliers: the median of the
        studentized residuals of the solve's final fit), so the predictive test agrees with it."""
        out = result.recipe.outliers
        ck = result.measurements.clicks                 # in the solve's labels (its relabels applied)
        fallback = float(result.summary.get("sigma_scales", {}).get("clicks", 1.0))
        if not out.enabled or len(ck) == 0:
            return fallback
        from .robust import click_outliers
        rows = np.flatnonzero(np.isin(ck.frame, result.estimate.rig_frames))
        if len(rows) == 0:
            return fallback
        flagged = {int(d["line"]) for d in result.flags.clicks}
        was = np.isin(ck.line[rows], list(flagged))
        w = np.where(was, 0.0 if out.action == "dropped" else out.downweight ** -2, 1.0)
        _, _, scale = click_outliers(scene, result.estimate, ck, rows, out.confidence, weight=w,
                                     objects_free=result.recipe.free.objects)
        return float(scale)

    def _solve_scene(self) -> Scene:
        return replace(self.scene, annotations=self.annotations)

    def resolve(self) -> SolveResult:
        """The full solve of the current clicks (warm-started from the session's), taken as the new graph.
        If it fails (a StereoObjBAError), the session is as it was."""
        scene = self._solve_scene()
        r = solve(scene, self.recipe, start=self.result)
        self._adopt(r, scene)
        return r

    # ----------------------------------------------------------------- reading
    @property
    def annotations(self) -> Annotations:
        """The current clicks, in id order without the removed ones, lines 1..n."""
        cs = [c for c in self._clicks if not c.removed]
        n = len(cs)
        extra = np.empty(n, object)
        extra[:] = [c.extra for c in cs]
        return Annotations(np.array([c.object for c in cs], dtype=str) if cs else np.zeros(0, "U1"),
                           np.array([c.frame for c in cs], np.int64), np.array([c.view for c in cs], np.int8),
                           np.array([c.keypoint for c in cs], np.int64),
                           np.array([c.uv for c in cs], float).reshape(-1, 2),
                           np.array([c.sigma_px for c in cs], float), np.arange(1, n + 1, dtype=np.int64), extra)

    @property
    def estimate(self) -> SceneEstimate:
        """Every pose as the session has it now."""
        if self._estimate is None:
            self._estimate = extract_estimate(self.scene, self.isam.calculateEstimate(), self.result.estimate,
                                              self._markers)
        return self._estimate

    def world_T_object(self, name: str) -> np.ndarray | None:
        oi = self._object_index(name)
        k = keys.O(oi)
        return self.isam.calculateEstimatePose3(k).matrix() if self.isam.valueExists(k) else None

    def left_T_object(self, name: str, frame: int) -> np.ndarray | None:
        """The label of one object in one frame (None: not placed, or the frame not solved)."""
        T = self.world_T_object(name)
        if not _is_int(frame):
            raise StereoObjBAError(f"frame must be an integer, got {frame!r}")
        if T is None or int(frame) not in self._frames:
            return None
        return inv_T(self.isam.calculateEstimatePose3(keys.X(int(frame))).matrix()) @ T

    def labels(self):
        return pose_labels(self.estimate, self.scene.spec.objects)

    def click_state(self, click_id: int) -> dict:
        """One click as add_click takes it (object, frame, view, keypoint, uv, sigma_px: None for the recipe's,
        extra: its line's other keys or None) and where it stands (in_graph, flagged)."""
        c = self._click(click_id)
        return {"object": c.object, "frame": c.frame, "view": VIEWS[c.view], "keypoint": c.keypoint,
                "uv": c.uv.tolist(), "sigma_px": None if not np.isfinite(c.sigma_px) else float(c.sigma_px),
                "extra": None if c.extra is None else dict(c.extra),
                "in_graph": c.factor is not None, "flagged": c.flagged}

    # ----------------------------------------------------------------- predicting
    def _object_index(self, name: str) -> int:
        if not isinstance(name, str) or name not in self.scene.spec.objects:
            raise StereoObjBAError(f"unknown object {name!r} (scene.json lists {sorted(self.scene.spec.objects)})")
        return self._names.index(name)

    def _view(self, view) -> int:
        if view not in VIEWS:
            raise StereoObjBAError(f"view must be 'left' or 'right', got {view!r}")
        return VIEWS.index(view)

    def _pose_key(self, oi: int, frame: int):
        """The pose a click of object oi in frame is projected through (a continuous object's phased
        frame has its own), and whether that frame's phase is known."""
        name = self._names[oi]
        obj = self.scene.spec.objects[name]
        if obj.symmetry.type == "continuous":
            q = keys.Q(oi, int(frame))
            # a frame's own pose holds its phase only while a click that fixes it is in the graph (else only
            # a 1-rad prior holds it)
            if self.isam.valueExists(q):
                return q, self._phase_fixed(oi, int(frame))
            return keys.O(oi), False
        return keys.O(oi), True

    def _off_axis(self, oi: int, keypoint: int) -> bool:
        obj = self.scene.spec.objects[self._names[oi]]
        a = obj.symmetry.axis / np.linalg.norm(obj.symmetry.axis)
        return bool(np.linalg.norm(np.cross(obj.keypoints[keypoint] - obj.symmetry.point, a)) > 1e-6)

    def _phase_fixed(self, oi: int, frame: int) -> bool:
        """Whether a continuous object's frame has a click in the graph that fixes its phase."""
        name = self._names[oi]
        for x in self._clicks:
            if not x.removed and x.factor is not None and x.object == name and x.frame == frame:
                if x.fixes_phase is None:          # judged at the frame's pose now, as it is in the graph
                    Q = self.isam.calculateEstimatePose3(keys.Q(oi, frame)).matrix()
                    x.fixes_phase = self._phase_information(oi, x, Q) >= PHASE_FIX_SIGMA ** -2
                if x.fixes_phase:
                    return True
        return False

    def _ideal_click(self, c: "_Click", scale: float):
        """A click's ideal pixel (2,) and its sqrt information (2, 2) with its sigma times ``scale`` (the
        graph's ``_scale`` or the outlier test's ``_test_scale``)."""
        cam = self._camera(c.view)
        z = cam.to_ideal(c.uv[None])
        return z[0], ideal_sqrt_information(cam, z, np.array([self._base_sigma(c.sigma_px) * scale]))[0]

    def _phase_information(self, oi: int, c: "_Click", pose: np.ndarray, dphi: np.ndarray | None = None) -> float:
        """1 / sigma^2 (rad^-2) of a frame's phase from click c alone, the frame at ``pose`` (or with its
        d uv / d phase given): how far the click can fix the phase (none on the axis)."""
        S = self._ideal_click(c, self._test_scale)[1]
        out = self.recipe.outliers
        if c.flagged and out.action == "downweighted":     # in the graph with 1 / downweight^2 of it
            S = S / out.downweight
        if dphi is None:
            obj = self.scene.spec.objects[c.object]
            _, JO, front, _ = self._project(c.frame, c.view, pose, obj.keypoints[[c.keypoint]])
            if not front[0]:
                return 0.0
            dphi = (JO @ obj.symmetry_twist)[0]
        return float(np.sum((S @ dphi) ** 2))

    def _camera(self, view: int):
        rig = self.scene.spec.rig
        return self.scene.camera(rig.left if view == 0 else rig.right)

    def _cam_T_world(self, frame: int, view: int):
        """(cam_T_world, world_T_left, cam_T_left) of a solved frame's view, at the current estimate."""
        Tl = self.isam.calculateEstimatePose3(keys.X(int(frame))).matrix()
        cTl = np.eye(4) if view == 0 else inv_T(self.scene.spec.rig.left_T_right)
        return cTl @ inv_T(Tl), Tl, cTl

    def _project(self, frame: int, view: int, T: np.ndarray, local: np.ndarray, cam_T_world=None):
        """Object points (n, 3) at pose T into a frame's view: ideal px (n, 2), d uv / d xi of T (n, 2, 6)
        (right perturbation), in front (n,), and the world points (n, 3). cam_T_world: the view's, if at
        hand (else :meth:`_cam_T_world`'s)."""
        cTw = self._cam_T_world(frame, view)[0] if cam_T_world is None else cam_T_world
        wp = local @ T[:3, :3].T + T[:3, 3]
        pc = wp @ cTw[:3, :3].T + cTw[:3, 3]
        front = pc[:, 2] > 1e-9
        uv, Juv = project_ideal(np.where(front[:, None], pc, 1.0), self._camera(view).K)
        return uv, Juv @ cTw[:3, :3] @ keypoint_jacobian(T, local), front, wp

    def _predict_ideal(self, oi: int, frame: int, view: int, kps: np.ndarray, phase: float | None = None):
        """Ideal-pixel predictions (n, 2), their covariances (n, 2, 2), in-front flags (n,), the camera and,
        with ``phase``, d uv / d phase (n, 2).

        phase: a continuous object's frame not in the graph yet, at this phase about the axis from
        world_T_object (the covariance is then world_T_object's and the rig frame's)."""
        cam = self._camera(view)
        pk = keys.O(oi) if phase is not None else self._pose_key(oi, frame)[0]
        xk = keys.X(int(frame))
        T = self.isam.calculateEstimatePose3(pk).matrix()
        cTw, Tl, cTl = self._cam_T_world(frame, view)
        obj = self.scene.spec.objects[self._names[oi]]
        local = obj.keypoints[kps] if phase is None else points_about_axis(obj, obj.keypoints[kps], np.array([phase]))[0]
        uv, JO, front, wp = self._project(frame, view, T, local, cTw)             # JO: d uv / d xi_O
        n = len(wp)
        JX = rig_pose_jacobian(wp, np.broadcast_to(Tl, (n, 4, 4)), np.broadcast_to(cTl, (n, 4, 4)),
                               np.broadcast_to(cam.K, (n, 3, 3)), np.eye(2))                   # d uv / d xi_X
        J = np.concatenate([JO, JX], 2)
        S = _joint(self.isam, [pk, xk], [_dims(pk), _dims(xk)])
        # d uv / d phase: along the twist at the pose used (Exp(phase tw) and Exp(d tw) commute)
        dphi = None if obj.symmetry.type != "continuous" else JO @ obj.symmetry_twist
        return uv, J @ S @ np.swapaxes(J, 1, 2), front, cam, dphi

    def _fit_phase(self, oi: int, c: "_Click", kp: int, z: np.ndarray, S: np.ndarray):
        """(phase, rival or None): the phase about the axis (rad) that puts keypoint kp nearest the click z
        (ideal px, sqrt information S), fitted with the frame's unflagged clicks that wait for its phase
        (initialize.fit_phase), and another phase that fits them as well (PHASE_RIVAL_CHI2), if any."""
        clicks = [(c.view, kp, z, S)]
        for w in self._clicks:
            if w.waits_for_phase and not w.removed and not w.flagged and (w.object, w.frame) == (c.object, c.frame):
                clicks.append((w.view, w.keypoint, *self._ideal_click(w, self._test_scale)))
        T = self.isam.calculateEstimatePose3(keys.O(oi)).matrix()
        cTw = np.array([self._cam_T_world(c.frame, v)[0] for v, *_ in clicks])
        K = np.array([self._camera(v).K for v, *_ in clicks])
        return fit_phase(self.scene.spec.objects[self._names[oi]], T, cTw, K, np.array([x[1] for x in clicks]),
                         np.array([x[2] for x in clicks]), np.array([x[3] for x in clicks]),
                         rival_chi2=PHASE_RIVAL_CHI2)

    def _insert_phased_frame(self, oi: int, frame: int, phase: float, g: gtsam.NonlinearFactorGraph,
                             vals: gtsam.Values) -> None:
        """A continuous object's new frame as the batch graph has it (build.phased_frame_ties, phase_prior),
        its pose at ``phase`` about the axis from world_T_object."""
        obj = self.scene.spec.objects[self._names[oi]]
        kps = [k for k in range(len(obj.keypoints)) if self.isam.valueExists(keys.P(oi, k))]
        Q = obj.pose_in_frame(self.isam.calculateEstimatePose3(keys.O(oi)).matrix(), {frame: phase}, frame)
        vals.insert(keys.Q(oi, frame), gtsam.Pose3(Q))
        for k in kps:
            vals.insert(keys.R(oi, frame, k), Q[:3, :3] @ obj.keypoints[k] + Q[:3, 3])
        g.push_back(phased_frame_ties(obj, oi, kps, frame, self.recipe))
        g.add(phase_prior(obj, oi, frame, gtsam.Pose3(Q)))

    def predict(self, name: str, frame: int, view: str = "left") -> ClickPrediction:
        """Predicted click positions of every keypoint of ``name`` in one frame and view (raw px), with
        their covariances: the uncertainty ellipses an annotation tool draws."""
        oi = self._object_index(name)
        v = self._view(view)
        if not isinstance(frame, (int, np.integer)) or isinstance(frame, bool):
            raise StereoObjBAError(f"frame must be an integer, got {frame!r}")
        frame = int(frame)
        if not self.isam.valueExists(keys.O(oi)):
            raise StereoObjBAError(f"object {name!r} is not placed yet: click "
                                   f"{placement_rule(self.scene.spec.objects[name])}")
        if frame not in self._frames:
            raise StereoObjBAError(f"frame {frame} is not a solved rig frame")
        obj = self.scene.spec.objects[name]
        kps = np.arange(len(obj.keypoints))
        try:
            uv_i, cov_i, front, cam, _ = self._predict_ideal(oi, frame, v, kps)
        except RuntimeError as e:          # iSAM2 gives no joint marginal of the pose and the frame
            from .covariance import _wrap
            raise _wrap(e, self.scene, [self._pose_key(oi, frame)[0], keys.X(frame)]) from None
        D = cam.raw_from_ideal_jacobian(uv_i)
        uv = cam.project_normalized((uv_i - cam.K[:2, 2]) / cam.K[[0, 1], [0, 1]])
        cov = D @ cov_i @ np.swapaxes(D, 1, 2)
        inside = front & (uv[:, 0] >= -0.5) & (uv[:, 1] >= -0.5) & (uv[:, 0] <= cam.width - 0.5) & \
            (uv[:, 1] <= cam.height - 0.5)
        _, phased = self._pose_key(oi, frame)
        free = np.zeros(len(kps), bool)
        if obj.symmetry.type == "continuous" and not phased:
            free = np.array([self._off_axis(oi, int(k)) for k in kps])
        perm = self._relabels.get((name, frame))
        if perm is not None:               # in the frame's labels as the solve reads them (add_click's)
            uv, cov, inside, free = uv[perm], cov[perm], inside[perm], free[perm]
        return ClickPrediction(frame, view, kps, uv, cov, inside, free, self._base_sigma() * self._scale, perm)

    def _base_sigma(self, sigma_px: float = float("nan")) -> float:
        """A click's own sigma (px), else the recipe's (nan: the recipe's)."""
        return float(self.recipe.noise.click_px if not np.isfinite(sigma_px) else sigma_px)

    # ----------------------------------------------------------------- editing
    def _click(self, click_id: int) -> _Click:
        if not _is_int(click_id):
            raise StereoObjBAError(f"a click id is an integer, got {click_id!r}")
        if not 0 <= int(click_id) < len(self._clicks) or self._clicks[int(click_id)].removed:
            raise StereoObjBAError(f"no click with id {click_id} in this session")
        return self._clicks[int(click_id)]

    def _check_click(self, name: str, frame, view: str, keypoint, uv, sigma_px) -> tuple:
        """A click's arguments checked (StereoObjBAError naming what is wrong): (oi, view index, frame, keypoint, uv)."""
        oi = self._object_index(name)
        v = self._view(view)
        obj = self.scene.spec.objects[name]
        if not (_is_int(frame) and _is_int(keypoint)):
            raise StereoObjBAError(f"frame and keypoint must be integers, got {frame!r} and {keypoint!r}")
        frame, keypoint = int(frame), int(keypoint)
        if not 0 <= keypoint < len(obj.keypoints):
            raise StereoObjBAError(f"object {name!r} has keypoints 0..{len(obj.keypoints) - 1}, got {keypoint}")
        from .io.scene_io import MAX_FRAME
        if not 0 <= frame <= MAX_FRAME:
            raise StereoObjBAError(f"frame must be a frame number in [0, {MAX_FRAME:,}], got {frame}")
        uv = _pixel(uv)
        cam = self._camera(v)
        if not np.all(np.isfinite(uv)) or not (-cam.width <= uv[0] <= 2 * cam.width and
                                               -cam.height <= uv[1] <= 2 * cam.height):
            raise StereoObjBAError(f"click {uv.tolist()} is not a pixel of the {cam.width}x{cam.height} {view} image")
        if not np.all(np.isfinite(cam.normalize(uv[None]))):
            raise StereoObjBAError(f"click {cam.beyond_fold(uv)}")
        from .io.scene_io import SIGMA_RANGE_PX
        if sigma_px is not None and not (isinstance(sigma_px, (int, float, np.integer, np.floating))
                                         and not isinstance(sigma_px, bool) and np.isfinite(sigma_px)
                                         and SIGMA_RANGE_PX[0] <= sigma_px <= SIGMA_RANGE_PX[1]):
            raise StereoObjBAError(f"sigma_px must be within [{SIGMA_RANGE_PX[0]:g}, {SIGMA_RANGE_PX[1]:g}] px, "
                                   f"got {sigma_px!r}")
        return oi, v, frame, keypoint, uv

    def _placeable(self, name: str, in_graph: bool = False) -> bool:
        """Whether the object's clicks in posed frames (in_graph: only its unflagged ones in the graph) meet
        the placement rule (initialize.can_place: what a solve needs to place it)."""
        cs = [x for x in self._clicks if not x.removed and x.object == name and x.frame in self._frames
              and (not in_graph or (x.factor is not None and not x.flagged))]

        def label(x):                      # in the solve's labels, as _add_factor reads it
            perm = self._relabels.get((x.object, x.frame))
            return x.keypoint if perm is None else int(perm[x.keypoint])
        return can_place(self.scene.spec.objects[name], [x.frame for x in cs], [x.view for x in cs],
                         [label(x) for x in cs])

    def add_click(self, name: str, frame: int, view: str, keypoint: int, uv, sigma_px: float | None = None,
                  extra: dict | None = None) -> ClickResult:
        """Add one click (raw pixels) and update the poses; see the module docstring for what is tested.
        extra: keys of the click's annotations.jsonl line outside the contract's, kept as they are (an undo
        of remove_click passes click_state()'s "sigma_px" and "extra" back)."""
        import time
        t0 = time.perf_counter()
        oi, v, frame, keypoint, uv = self._check_click(name, frame, view, keypoint, uv, sigma_px)
        if extra is not None and not isinstance(extra, dict):
            raise StereoObjBAError(f"extra must be a dict of the line's other keys, got {type(extra).__name__}")
        for i, c in enumerate(self._clicks):
            if not c.removed and (c.object, c.frame, c.view, c.keypoint) == (name, frame, v, keypoint):
                raise StereoObjBAError(f"object {name!r} keypoint {keypoint} in frame {frame} ({view}) is already "
                                       f"clicked (id {i}): move_click or remove_click it")
        c = _Click(name, frame, v, keypoint, uv, float("nan") if sigma_px is None else float(sigma_px),
                   extra=None if not extra else dict(extra))
        self._clicks.append(c)
        cid = len(self._clicks) - 1
        self._estimate = None
        if frame not in self._frames:      # not a posed rig frame: it waits for a solve that poses it
            return ClickResult(cid, "waiting", False, None, None, time.perf_counter() - t0,
                               f"frame {frame} is not a rig frame the solve posed")
        if not self.isam.valueExists(keys.O(oi)) and not self._placeable(name):    # no solve could place it yet
            return ClickResult(cid, "waiting", False, None, None, time.perf_counter() - t0,
                               f"{name!r} is not placed yet: it needs "
                               f"{placement_rule(self.scene.spec.objects[name])}")
        before = {i: x.flagged for i, x in enumerate(self._clicks) if not x.removed and i != cid}
        snap = {i: (x.flagged, x.factor, x.waits_for_phase, x.fixes_phase)
                for i, x in enumerate(self._clicks) if not x.removed}
        T0 = self._keypoints_now(oi)
        try:
            done = self._add_factor(c, oi)
            if done is not None and done is not _WAIT and done is not _WAIT_RIVAL:
                self._converge(oi, T0)
        except RuntimeError:               # iSAM2 refused the update: its state is not to be trusted
            self._broken = True
            done = None
        if done is _WAIT or done is _WAIT_RIVAL:
            return ClickResult(cid, "waiting", False, None, None, time.perf_counter() - t0, done)
        flushed = tuple(i for i, f in before.items() if self._clicks[i].flagged != f)   # waiting ones it took in
        if done is not None and (c.flagged or flushed) and self._doubted(name, frame):
            done = None                    # the object's pose, not the clicks, is likely wrong: a full solve
        if done is None:
            try:
                self.resolve()
            except StereoObjBAError:
                c.removed = True           # the click that broke the solve is not kept
                if self._broken:
                    self.resolve()         # and the session is rebuilt without it
                else:                      # the factors this call put in go out again
                    self._undo(snap)
                raise
            c = self._clicks[cid]
            changed = tuple(i for i, f in before.items() if self._clicks[i].flagged != f)
            return ClickResult(cid, "re-solved", c.flagged, None, None, time.perf_counter() - t0, None, changed)
        r_px, r_sig = done
        return ClickResult(cid, "incremental", c.flagged, r_px, r_sig, time.perf_counter() - t0, None, flushed)

    def _undo(self, snap: dict) -> None:
        """Take out the projection factors put in since ``snap`` (click index -> its flagged, factor,
        waits_for_phase, fixes_phase then) and restore those states. A new keypoint's or frame's ties stay:
        they hold their variables exactly and change no other estimate."""
        new = [x.factor for i, x in enumerate(self._clicks)
               if i in snap and x.factor is not None and x.factor != snap[i][1]]
        try:
            if new:
                self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), new)
        except RuntimeError:
            self._broken = True
        for i, (flagged, factor, waits, fixes) in snap.items():
            x = self._clicks[i]
            x.flagged, x.factor, x.waits_for_phase, x.fixes_phase = flagged, factor, waits, fixes
        self._estimate = None
        if self._broken:
            self.resolve()

    def _insert_factor(self, factor) -> int:
        """Put a factor (as iSAM2 held it before) back; its new index."""
        g = gtsam.NonlinearFactorGraph()
        g.push_back(factor)
        return int(list(self.isam.update(g, gtsam.Values()).getNewFactorsIndices())[-1])

    def _doubted(self, name: str, frame: int) -> bool:
        """More likely a wrong pose or a wrong reading of the labels than so many bad clicks: three or more
        of the object's clicks flagged since its last solve and at least a quarter of its clicks (e.g. it
        was placed with a mistake among its first clicks), or at least half of one frame's new clicks (e.g.
        a symmetric object's frame clicked in its twin's labels, which a solve relabels)."""
        mine = [x for x in self._clicks if not x.removed and x.object == name]
        new = sum(1 for x in mine if x.flagged and not x.solved)
        here = [x for x in mine if x.frame == frame and not x.solved]
        bad_here = sum(1 for x in here if x.flagged)
        return (new >= 3 and new >= 0.25 * len(mine)) or (bad_here >= 3 and bad_here >= 0.5 * len(here))

    def _add_factor(self, c: _Click, oi: int):
        """One projection factor (and, for a new keypoint, its rigid tie) into iSAM2; None if the click
        needs a solve. Returns (residual px, residual sigmas) against the prediction."""
        obj = self.scene.spec.objects[c.object]
        if not self.isam.valueExists(keys.O(oi)):
            return None
        _, phased = self._pose_key(oi, c.frame)
        cont = obj.symmetry.type == "continuous"
        new_frame = cont and not self.isam.valueExists(keys.Q(oi, c.frame))     # its pose from this click
        kp = c.keypoint
        perm = self._relabels.get((c.object, c.frame))
        if perm is not None:
            kp = int(perm[kp])
        point = keys.R(oi, c.frame, kp) if cont else keys.K(oi, kp)
        if cont and not new_frame and not self.isam.valueExists(point):
            return None
        rig = self.scene.spec.rig
        cam = self._camera(c.view)
        z, S = self._ideal_click(c, self._scale)                   # the graph's noise
        S_test = self._ideal_click(c, self._test_scale)[1]
        phase, rival = self._fit_phase(oi, c, kp, z, S_test) if new_frame else (None, None)
        # the predictive test: the residual against the current estimate, with the prediction's covariance
        pred, P, front, _, dphi = self._predict_ideal(oi, c.frame, c.view, np.array([kp]), phase)
        if not front[0]:
            return None
        if cont and not phased:
            fixes = self._phase_information(oi, c, None, dphi[0]) >= PHASE_FIX_SIGMA ** -2
            if fixes and not new_frame:
                return None                # the frame's pose is at a phase no click fixed: a solve re-fits it
            if new_frame and not fixes:
                c.waits_for_phase = True   # on (or by) the axis: the frame waits for a click that fixes its phase
                return _WAIT
        r = z - pred[0]
        Sinv = np.linalg.inv(S_test)
        Ci = np.linalg.inv(P[0] + Sinv @ Sinv.T)
        d2 = float(r @ Ci @ r)
        dof = 2
        if new_frame:
            # the phase was fitted to this click: only its distance from the keypoint's orbit is tested
            d2 = max(d2 - float(dphi[0] @ Ci @ r) ** 2 / float(dphi[0] @ Ci @ dphi[0]), 0.0)
            dof = 1
        D = cam.raw_from_ideal_jacobian(pred)[0]
        r_px = float(np.linalg.norm(D @ r))
        out = self.recipe.outliers
        c.flagged = bool(out.enabled and d2 > (chi2_2_quantile if dof == 2 else chi2_1_quantile)(out.confidence))
        if c.flagged and new_frame:
            c.waits_for_phase = True       # not the click to pose its frame from: tested again once one does
            return r_px, math.sqrt(d2)
        if rival is not None:              # it is on the orbit, but at which of two phases: wait for another
            c.waits_for_phase = True
            return _WAIT_RIVAL
        if c.flagged and out.action == "dropped":
            return r_px, math.sqrt(d2)
        if c.flagged:
            S = S / out.downweight
        # the click that poses its frame fixes its phase; any other is judged when asked, as it is in the
        # graph (a downweighted one gives less; a waiting one is judged at the pose its frame got)
        c.fixes_phase = True if new_frame else None
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        if new_frame:                      # the frame's pose about the axis, its keypoints and their ties
            self._insert_phased_frame(oi, c.frame, phase, g, vals)
        elif not self.isam.valueExists(point):        # a keypoint not clicked before: its rigid tie first
            T = self.isam.calculateEstimatePose3(keys.O(oi)).matrix()
            local = obj.keypoints[kp]
            nm = gtsam.noiseModel.Isotropic.Sigma(3, self.recipe.noise.rigid_m)
            g.add(gtsam.ReferenceFrameFactorPoint3Pose3(keys.P(oi, kp), keys.O(oi), point, nm))
            g.add(gtsam.PriorFactorPoint3(keys.P(oi, kp), local, nm))
            vals.insert(keys.P(oi, kp), local)
            vals.insert(point, T[:3, :3] @ local + T[:3, 3])
        nm = noise_models(S[None], self.recipe.robust["clicks"])[0]
        args = (z, nm, keys.X(c.frame), point, _cal(cam.K), False, False)
        if c.view == 1:
            args = args + (gtsam.Pose3(rig.left_T_right),)
        g.add(gtsam.GenericProjectionFactorCal3_S2(*args))
        res = self.isam.update(g, vals)
        c.factor = int(list(res.getNewFactorsIndices())[-1])
        if new_frame:                      # the frame's clicks that waited for its pose, tested now
            for w in self._clicks:
                if w.waits_for_phase and not w.removed and (w.object, w.frame) == (c.object, c.frame):
                    w.waits_for_phase = False
                    if self._add_factor(w, oi) is None:
                        return None
        return r_px, math.sqrt(d2)

    def _keypoints_now(self, oi: int) -> np.ndarray | None:
        """The object's keypoints in the world (n, 3) at the current estimate (None: not placed)."""
        k = keys.O(oi)
        if not self.isam.valueExists(k):
            return None
        T = self.isam.calculateEstimatePose3(k).matrix()
        return self.scene.spec.objects[self._names[oi]].keypoints @ T[:3, :3].T + T[:3, 3]

    def _converge(self, oi: int, before: np.ndarray | None) -> None:
        """Repeat iSAM2 updates (each one Gauss-Newton step, relinearised) while the last moved the object's
        keypoints by CONVERGED_STEP_M or more, at most MAX_UPDATES in all. One step from a stale
        linearisation leaves a weakly placed object (just placed, or its first click in a new frame or
        view) far from the optimum of the graph: 0.2 mm where the batch solve's own error was 0.66 mm
        (its first step was 3.7 mm)."""
        for _ in range(MAX_UPDATES - 1):
            now = self._keypoints_now(oi)
            if before is None or now is None or np.max(np.linalg.norm(now - before, axis=1)) < CONVERGED_STEP_M:
                break
            self.isam.update()
            before = now
        self._estimate = None

    def settle(self, updates: int = 1) -> None:
        """More iSAM2 steps without new clicks (relinearise, re-solve), e.g. while the tool is idle: each
        update is one Gauss-Newton step from where the last left off. An edit already repeats its own while
        its object moves 50 um or more (CONVERGED_STEP_M); what is left is the rig frames' and markers'
        relinearisation (bench/bench_session.py: 0.3-2.9 um from the optimum of the same graph, before
        and after one settle alike)."""
        if not _is_int(updates) or updates < 0:
            raise StereoObjBAError(f"updates must be a non-negative integer, got {updates!r}")
        for _ in range(int(updates)):
            self.isam.update()
        self._estimate = None

    def _frame_clicked(self, name: str, frame: int) -> bool:
        return any(not x.removed and x.object == name and x.frame == frame for x in self._clicks)

    def remove_click(self, click_id: int) -> str:
        """Take a click out; "incremental" or "re-solved" (iSAM2 refused, e.g. the object lost its pose; or
        the object's clicks left in the graph no longer meet the placement rule, so a solve takes it out as
        the batch solve of the same clicks would). All or nothing."""
        return self._remove(self._click(click_id), keep_relabel=False, short_ok=False)

    def _remove(self, c: _Click, keep_relabel: bool, short_ok: bool) -> str:
        """remove_click's work. keep_relabel: the frame's relabel stays even if this was its last click;
        short_ok: an object left short of the placement rule is not re-solved ("short" then; a move's add
        follows at once)."""
        oi = self._names.index(c.object)
        relabel = self._relabels.get((c.object, c.frame))
        old = None if c.factor is None else self.isam.getFactorsUnsafe().at(c.factor)
        c.removed = True
        self._estimate = None
        if not keep_relabel and not self._frame_clicked(c.object, c.frame):
            # the frame's click set is gone: the solve's relabel of it no longer applies to new clicks
            self._relabels.pop((c.object, c.frame), None)
        if c.factor is None:
            return "incremental"
        T0 = self._keypoints_now(oi)
        placed = False                     # the object's clicks left in the graph still place it (or it has none)
        try:
            self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [c.factor])
            c.factor = None
            placed = not self.isam.valueExists(keys.O(oi)) or self._placeable(c.object, in_graph=True)
            if placed:
                self._converge(oi, T0)
        except RuntimeError:
            self._broken = True
        if not self._broken and placed:
            return "incremental"
        if not self._broken and short_ok:
            return "short"
        try:
            self.resolve()
        except StereoObjBAError:
            self._put_back(c, relabel, old, rebuild=self._broken)
            raise
        return "re-solved"

    def _put_back(self, c: _Click, relabel, factor, rebuild: bool) -> None:
        """A removed click back as it was (a failed edit): its frame's relabel, and its factor (``factor``,
        as iSAM2 held it) back into the graph, or the graph rebuilt with it (``rebuild``)."""
        c.removed = False
        if relabel is not None:
            self._relabels[(c.object, c.frame)] = relabel
        if rebuild:
            self.resolve()
        elif factor is not None:
            c.factor = self._insert_factor(factor)
        self._estimate = None

    def move_click(self, click_id: int, uv) -> ClickResult:
        """Move a click to other pixels (remove and add: it gets a new id; its sigma_px, its line's other
        keys and its frame's reading of a symmetric object's labels go with it). All or nothing: if the
        add fails, the click is back as it was."""
        c = self._click(click_id)
        sigma = None if not np.isfinite(c.sigma_px) else c.sigma_px
        self._check_click(c.object, c.frame, VIEWS[c.view], c.keypoint, uv, sigma)
        old = None if c.factor is None else self.isam.getFactorsUnsafe().at(c.factor)
        relabel = self._relabels.get((c.object, c.frame))
        # the object left short of the placement rule for a moment is not re-solved: the add follows
        import time
        t0 = time.perf_counter()
        before = {i: x.flagged for i, x in enumerate(self._clicks) if not x.removed and i != click_id}
        how = self._remove(c, keep_relabel=True, short_ok=True)
        try:
            r = self.add_click(c.object, c.frame, VIEWS[c.view], c.keypoint, uv, sigma, extra=c.extra)
            if how == "short" and r.how != "re-solved" and not self._placeable(c.object, in_graph=True):
                self.resolve()             # the moved click did not go in (flagged, or waiting): a solve judges
                changed = tuple(i for i, f in before.items() if not self._clicks[i].removed
                                and self._clicks[i].flagged != f)
                r = replace(r, how="re-solved", flagged=self._clicks[r.id].flagged, changed=changed, why=None,
                            seconds=time.perf_counter() - t0)
        except StereoObjBAError:           # a re-solved removal rebuilt the graph without it: again with it
            self._put_back(c, relabel, old, rebuild=how == "re-solved")
            raise
        return replace(r, how="re-solved" if how == "re-solved" else r.how)

    def click_ids(self) -> list[int]:
        """The ids of the current clicks, in the order of ``annotations``."""
        return [i for i, c in enumerate(self._clicks) if not c.removed]


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _pixel(uv) -> np.ndarray:
    """A click's (u, v) as a float array (2,), else StereoObjBAError."""
    try:
        a = np.asarray(uv, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (2,) or isinstance(uv, (str, bytes, dict)):
        raise StereoObjBAError(f"a click is a pixel (u, v): two numbers, got {uv!r}")
    return a


def _thresholds(rig: float):
    """iSAM2's relinearization thresholds per variable kind: the objects, their keypoints and the markers'
    corners always (the 1e-6 m rigid ties make a stale linearization cost tens of microns: measured
    20 um against LM on the same graph at 0.01), the rig frames and static cameras beyond ``rig``."""
    m = gtsam.ISAM2ThresholdMap()
    for ch, dim, th in ((keys.OBJECT, 6, 0.0), (keys.PHASED, 6, 0.0), (keys.KEYPOINT, 3, 0.0),
                        (keys.KEYPOINT_CAD, 3, 0.0), (keys.PHASED_KP, 3, 0.0), (keys.MARKER, 6, rig),
                        (keys.MARKER_PT, 3, rig), (keys.MARKER_LOCAL, 3, rig), (keys.BOARD_PT, 3, rig),
                        (keys.RIG, 6, rig), (keys.STATIC, 6, rig)):
        m.insert((ch, np.full(dim, th)))
    return m

