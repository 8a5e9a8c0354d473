"""Graph fragments for each factor family, and their composition."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from .. import keys
from ..frames import tag_corners_local, transform_points
from ..measurements import Measurements
from ..recipe import GraphRecipe, Kernel, is_robust
from ..scene import BOARD, LEFT, Scene, SceneEstimate

FIXED_SIGMA = 1e-8   # prior sigma (m, rad) that holds a non-free variable at its initial value


@dataclass
class Fragment:
    """Factors of one family. rows[i] is the measurement-table row of factor i (-1: structural)."""

    family: str
    graph: gtsam.NonlinearFactorGraph
    rows: np.ndarray


@dataclass
class GraphBundle:
    """A composed graph, its values, its fragments, and how to rebuild a measurement family
    with other sigmas (``with_sigma_scales``) without touching the others."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    fragments: list[Fragment]
    offsets: dict[str, int] = field(default_factory=dict)   # family -> index of its first factor in graph
    builders: dict = field(default_factory=dict, repr=False)  # family -> sigma_scale -> Fragment
    sigma_scales: dict = field(default_factory=dict)
    spec_digest: str = ""     # of the scene spec it was built for (cameras, rig, markers): see build_graph's reuse

    def with_fragment(self, frag: Fragment) -> "GraphBundle":
        """The same bundle with one family's fragment replaced (e.g. clicks relabelled or dropped)."""
        frags = [frag if f.family == frag.family else f for f in self.fragments]
        graph, offsets = compose(frags)
        return GraphBundle(graph, self.values, frags, offsets, self.builders, self.sigma_scales, self.spec_digest)

    def with_fragments(self, frags: list[Fragment]) -> "GraphBundle":
        """The same bundle with these fragments (e.g. one more family), composed anew."""
        graph, offsets = compose(frags)
        return GraphBundle(graph, self.values, list(frags), offsets, self.builders, self.sigma_scales,
                           self.spec_digest)

    def with_sigma_scales(self, scales: dict[str, float], force=()) -> "GraphBundle":
        """Rebuild the families whose sigma scale changed (and those in ``force``)."""
        frags = [self.builders[f.family](scales.get(f.family, 1.0))
                 if f.family in self.builders and (f.family in force or
                                                   scales.get(f.family, 1.0) != self.sigma_scales.get(f.family, 1.0))
                 else f for f in self.fragments]
        graph, offsets = compose(frags)
        return GraphBundle(graph, self.values, frags, offsets, self.builders,
                           {**self.sigma_scales, **{k: scales[k] for k in self.builders if k in scales}},
                           self.spec_digest)


def compose(fragments: list[Fragment]):
    graph = gtsam.NonlinearFactorGraph()
    offsets = {}
    for f in fragments:
        offsets[f.family] = graph.size()
        graph.push_back(f.graph)
    return graph, offsets


def _kernel(k: Kernel):
    if k.name == "none":
        return None
    m = gtsam.noiseModel.mEstimator
    return {"huber": m.Huber, "cauchy": m.Cauchy, "tukey": m.Tukey, "geman_mcclure": m.GemanMcClure}[k.name].Create(k.k)


def kernel_weights(kernel: Kernel, u) -> np.ndarray:
    """The weights GTSAM's mEstimator of ``kernel`` gives whitened residual norms u (array), vectorised:
    its weight(u) formulas (Huber min(1, k/|u|), Cauchy k^2/(k^2+u^2), Tukey (1-(u/k)^2)^2 inside k else
    0, Geman-McClure k^4/(k^2+u^2)^2); 1 without a kernel. (Calling weight() per residual cost 1.9 s for
    the 134,000 rig corners of a paperlike scene in one noise estimate.)"""
    u = np.abs(np.asarray(u, float))
    k = float(kernel.k)
    if kernel.name == "none":
        return np.ones_like(u)
    if kernel.name == "huber":
        return np.where(u <= k, 1.0, k / np.maximum(u, 1e-300))
    if kernel.name == "cauchy":
        return k * k / (k * k + u * u)
    if kernel.name == "tukey":
        return np.where(u <= k, (1 - (u / k) ** 2) ** 2, 0.0)
    if kernel.name == "geman_mcclure":
        return k ** 4 / (k * k + u * u) ** 2
    raise ValueError(f"unknown kernel {kernel.name!r}")


def kernel_weight_slopes(kernel: Kernel, u) -> np.ndarray:
    """w'(u) / u of :func:`kernel_weights`, vectorised (0 without a kernel): the curvature of 2 rho(|r|)
    along r is 2 (w + u^2 w'(u)/u), which the reweighted step leaves out (Huber beyond k: -k/u^3; Cauchy
    -2 k^2/(k^2+u^2)^2; Tukey inside k -4 (1-(u/k)^2)/k^2; Geman-McClure -4 k^4/(k^2+u^2)^3)."""
    u = np.abs(np.asarray(u, float))
    k = float(kernel.k)
    if kernel.name == "none":
        return np.zeros_like(u)
    if kernel.name == "huber":
        return np.where(u <= k, 0.0, -k / np.maximum(u, 1e-300) ** 3)
    if kernel.name == "cauchy":
        return -2 * k * k / (k * k + u * u) ** 2
    if kernel.name == "tukey":
        return np.where(u <= k, -4 * (1 - (u / k) ** 2) / (k * k), 0.0)
    if kernel.name == "geman_mcclure":
        return -4 * k ** 4 / (k * k + u * u) ** 3
    raise ValueError(f"unknown kernel {kernel.name!r}")


def row_sqrt_weights(kernel: Kernel | None, S: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """sqrt of the weight a robust model gives each 2-D row of whitened residual S r (S (n, 2, 2), r (n, 2)):
    the factor GTSAM's linearisation multiplies that row's whitened Jacobian by (n,); ones without a
    kernel."""
    if not is_robust(kernel):
        return np.ones(len(residual))
    return np.sqrt(kernel_weights(kernel, np.linalg.norm(np.einsum("nij,nj->ni", S, residual), axis=1)))


def kernel_loss(kernel: Kernel, u) -> np.ndarray:
    """GTSAM's mEstimator loss rho(u) of whitened residual norms u, vectorised (u^2 / 2 without a kernel):
    Huber u^2/2 inside k, k|u| - k^2/2 beyond; Cauchy k^2/2 log(1 + u^2/k^2); Tukey k^2/6 (1 - (1 -
    (u/k)^2)^3) inside k, k^2/6 beyond; Geman-McClure k^2 u^2 / (2 (k^2 + u^2))."""
    u = np.abs(np.asarray(u, float))
    k = float(kernel.k)
    if kernel.name == "none":
        return u * u / 2
    if kernel.name == "huber":
        return np.where(u <= k, u * u / 2, k * u - k * k / 2)
    if kernel.name == "cauchy":
        return k * k / 2 * np.log1p(u * u / (k * k))
    if kernel.name == "tukey":
        return np.where(u <= k, k * k / 6 * (1 - (1 - (u / k) ** 2) ** 3), k * k / 6)
    if kernel.name == "geman_mcclure":
        return k * k * u * u / (2 * (k * k + u * u))
    raise ValueError(f"unknown kernel {kernel.name!r}")


def noise_models(sqrt_info: np.ndarray, kernel: Kernel, sigma_scale: float = 1.0) -> list:
    """One Gaussian (optionally robust) 2-D model per row of sqrt_info (n, 2, 2); sigma_scale multiplies sigma.
    Where every row has the same sqrt_info (a lens without distortion, clicks of one sigma) they share
    one (immutable) model."""
    robust = _kernel(kernel)
    SqrtInfo = gtsam.noiseModel.Gaussian.SqrtInformation
    Robust = gtsam.noiseModel.Robust.Create
    S = np.asarray(sqrt_info, float).reshape(-1, 2, 2) / sigma_scale
    if len(S) == 0:
        return []
    flat = S.reshape(len(S), 4)
    if np.all(flat == flat[0]):
        nm = SqrtInfo(S[0])
        return [Robust(robust, nm) if robust is not None else nm] * len(S)
    out = []
    for s in S:                       # rig corners' ideal sqrt-information differs per corner (the lens)
        nm = SqrtInfo(s)
        out.append(Robust(robust, nm) if robust is not None else nm)
    return out


def _cal(K: np.ndarray) -> gtsam.Cal3_S2:
    return gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])


# --------------------------------------------------------------------------- fragments
def static_fragment(scene: Scene, meas: Measurements, recipe: GraphRecipe, marker_tags, sigma_scale: float = 1.0) -> Fragment:
    """Static cameras: averaged board corners (to known board points) and marker corners."""
    st = meas.static
    keep = (st.target == BOARD) | np.isin(st.tag, list(marker_tags))
    rows = np.flatnonzero(keep)
    cals = [_cal(scene.camera(n).K) for n in scene.spec.static_cameras]
    nms = noise_models(st.sqrt_info[rows], recipe.robust["static_corners"], sigma_scale)
    g = gtsam.NonlinearFactorGraph()
    Factor = gtsam.GenericProjectionFactorCal3_S2
    for r, nm in zip(rows, nms):
        pt = keys.B(st.tag[r], st.corner[r]) if st.target[r] == BOARD else keys.N(st.tag[r], st.corner[r])
        g.add(Factor(st.uv[r], nm, keys.C(int(st.cam[r])), pt, cals[st.cam[r]], False, False))
    # the board's caliper-measured corners: known points
    board = scene.spec.board_corners_world()
    used = sorted({(int(t), int(c)) for t, c, tg in zip(st.tag, st.corner, st.target) if tg == BOARD})
    bn = gtsam.noiseModel.Isotropic.Sigma(3, recipe.noise.board_corner_m)
    for t, c in used:
        g.add(gtsam.PriorFactorPoint3(keys.B(t, c), board[t][c], bn))
    return Fragment("static_corners", g, np.r_[rows, np.full(len(used), -1)])


def rigid_fragment(family: str, pose_key, point_keys, local_keys, local_points: np.ndarray, sigma: float) -> Fragment:
    """Points tied to a rigid body: world point = world_T_body * local point (ReferenceFrameFactor).

    GTSAM's ReferenceFrameFactor(global, trans, local) enforces local = trans * global, so the body-frame
    (CAD) point is its "global" and the world point its "local".
    """
    g = gtsam.NonlinearFactorGraph()
    nm = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
    for pk, lk, lp in zip(point_keys, local_keys, local_points):
        g.add(gtsam.ReferenceFrameFactorPoint3Pose3(lk, pose_key, pk, nm))
        g.add(gtsam.PriorFactorPoint3(lk, lp, nm))
    return Fragment(family, g, np.full(g.size(), -1))


def markers_fragment(scene: Scene, recipe: GraphRecipe, marker_tags) -> Fragment:
    """Each marker: a square of known side (caliper), i.e. a rigid body with its 4 corners."""
    g = gtsam.NonlinearFactorGraph()
    for t in marker_tags:
        fr = rigid_fragment("markers", keys.M(t), [keys.N(t, c) for c in range(4)], [keys.A(t, c) for c in range(4)],
                            tag_corners_local(scene.spec.markers[t]), recipe.noise.rigid_m)
        g.push_back(fr.graph)
    return Fragment("markers", g, np.full(g.size(), -1))


def rig_fragment(scene: Scene, meas: Measurements, recipe: GraphRecipe, frames, marker_tags, sigma_scale: float = 1.0) -> Fragment:
    """Rig tag corners: left camera = world_T_left, right camera through left_T_right."""
    rc = meas.rig
    rows = np.flatnonzero(np.isin(rc.frame, frames) & np.isin(rc.tag, list(marker_tags)))
    return _rig_projection_fragment("rig_corners", scene, rc.frame[rows], rc.view[rows], rc.uv[rows],
                                    noise_models(rc.sqrt_info[rows], recipe.robust["rig_corners"], sigma_scale),
                                    [keys.N(t, c) for t, c in zip(rc.tag[rows], rc.corner[rows])], rows)


def _rig_projection_fragment(family, scene, frame, view, uv, nms, point_keys, rows) -> Fragment:
    rig = scene.spec.rig
    cal = [_cal(scene.camera(rig.left).K), _cal(scene.camera(rig.right).K)]
    body = gtsam.Pose3(rig.left_T_right)
    Factor = gtsam.GenericProjectionFactorCal3_S2
    g = gtsam.NonlinearFactorGraph()
    for f, v, z, nm, pk in zip(frame, view, uv, nms, point_keys):
        if v == LEFT:
            g.add(Factor(z, nm, keys.X(int(f)), pk, cal[0], False, False))
        else:
            g.add(Factor(z, nm, keys.X(int(f)), pk, cal[1], False, False, body))
    return Fragment(family, g, np.asarray(rows))


def clicks_fragment(scene: Scene, meas: Measurements, recipe: GraphRecipe, frames, click_rows=None,
                    sigma_scale: float = 1.0, row_sigma: np.ndarray | None = None) -> Fragment:
    """Keypoint clicks: projection of the keypoint's world point into the clicked view.

    row_sigma: optional (len(click_rows),) extra sigma factor per click (downweighted clicks).
    """
    ck = meas.clicks
    rows = np.flatnonzero(np.isin(ck.frame, frames)) if click_rows is None else np.asarray(click_rows, int)
    S = ck.sqrt_info[rows] if row_sigma is None else ck.sqrt_info[rows] / np.asarray(row_sigma)[:, None, None]
    cont = [o.symmetry.type == "continuous" for o in scene.spec.objects.values()]
    pts = [keys.R(int(o), int(f), int(k)) if cont[o] else keys.K(int(o), int(k))
           for o, f, k in zip(ck.obj[rows], ck.frame[rows], ck.keypoint[rows])]
    return _rig_projection_fragment("clicks", scene, ck.frame[rows], ck.view[rows], ck.uv[rows],
                                    noise_models(S, recipe.robust["clicks"], sigma_scale), pts, rows)


FREE_SIGMA = 1e3   # sigma (rad / m) along a direction a factor leaves free


def _along(d: np.ndarray, sigma_along: float, sigma_across: float):
    """A 6-D Gaussian with sigma_along along direction d and sigma_across across it.

    Built from its square-root information in an orthonormal basis whose first vector is d, so no
    Cholesky of a 1e18-conditioned information matrix is ever taken."""
    d = d / np.linalg.norm(d)
    B, _ = np.linalg.qr(np.c_[d, np.eye(6)])          # B[:, 0] = +-d, orthonormal
    R = np.diag([1.0 / sigma_along] + [1.0 / sigma_across] * 5) @ B[:, :6].T
    return gtsam.noiseModel.Gaussian.SqrtInformation(R)


def objects_fragment(scene: Scene, recipe: GraphRecipe, clicked: dict[int, np.ndarray],
                     phased: dict[int, np.ndarray] | None = None) -> Fragment:
    """Each object: its keypoints tied rigidly to world_T_object by the CAD model.

    A continuous-symmetry object (clicks on rims cannot be told apart around the axis) gets, per
    annotated frame f, its own pose Q_f as that frame's labels say, tied to world_T_object by a
    factor that is rigid except along the rotation about the axis (Log(O^-1 Q_f) = phi_f * twist);
    the gauge about the axis of world_T_object itself is fixed by a prior along that direction only.
    """
    g = gtsam.NonlinearFactorGraph()
    objs = list(scene.spec.objects.values())
    phased = phased or {}
    rigid = gtsam.noiseModel.Isotropic.Sigma(3, recipe.noise.rigid_m)
    for oi, kps in clicked.items():
        obj = objs[oi]
        cad = obj.keypoints[kps]
        if obj.symmetry.type != "continuous":
            fr = rigid_fragment("objects", keys.O(oi), [keys.K(oi, int(k)) for k in kps],
                                [keys.P(oi, int(k)) for k in kps], cad, recipe.noise.rigid_m)
            g.push_back(fr.graph)
            continue
        for k, lp in zip(kps, cad):
            g.add(gtsam.PriorFactorPoint3(keys.P(oi, int(k)), lp, rigid))
        for f in phased.get(oi, []):
            g.push_back(phased_frame_ties(obj, oi, kps, int(f), recipe))
    return Fragment("objects", g, np.full(g.size(), -1))


def phased_frame_ties(obj, oi: int, kps, f: int, recipe: GraphRecipe) -> gtsam.NonlinearFactorGraph:
    """A continuous-symmetry object's frame f: its pose Q_f tied to world_T_object except about the
    axis, and its keypoints R_f,k tied rigidly to Q_f by the CAD points P_k."""
    g = gtsam.NonlinearFactorGraph()
    rigid = gtsam.noiseModel.Isotropic.Sigma(3, recipe.noise.rigid_m)
    g.add(gtsam.BetweenFactorPose3(keys.O(oi), keys.Q(oi, f), gtsam.Pose3(),
                                   _along(obj.symmetry_twist, FREE_SIGMA, recipe.noise.rigid_m)))
    for k in kps:
        g.add(gtsam.ReferenceFrameFactorPoint3Pose3(keys.P(oi, int(k)), keys.Q(oi, f), keys.R(oi, f, int(k)), rigid))
    return g


def phase_prior(obj, oi: int, f: int, value: gtsam.Pose3) -> gtsam.NonlinearFactor:
    """The weak hold on frame f's phase (its clicks, when they can fix it, outweigh this a millionfold)."""
    return gtsam.PriorFactorPose3(keys.Q(oi, f), value, _along(obj.symmetry_twist, PHASE_PRIOR_SIGMA, FREE_SIGMA))


PHASE_PRIOR_SIGMA = 1.0   # rad: a frame's phase that its clicks cannot fix (e.g. only on-axis points) stays put


def gauge_fragment(scene: Scene, recipe: GraphRecipe, values: gtsam.Values, clicked, phased=None) -> Fragment:
    """Fix the arbitrary rotation of each continuous-symmetry object about its axis (at its value),
    and hold each frame's phase weakly (its clicks, when they can, outweigh this a millionfold)."""
    g = gtsam.NonlinearFactorGraph()
    objs = list(scene.spec.objects.values())
    for oi in clicked:
        if objs[oi].symmetry.type == "continuous":
            tw = objs[oi].symmetry_twist
            g.add(gtsam.PriorFactorPose3(keys.O(oi), values.atPose3(keys.O(oi)), _along(tw, recipe.noise.rigid_m,
                                                                                      FREE_SIGMA)))
            for f in (phased or {}).get(oi, []):
                g.add(phase_prior(objs[oi], oi, int(f), values.atPose3(keys.Q(oi, int(f)))))
    return Fragment("gauge", g, np.full(g.size(), -1))


def phased_frames(scene: Scene, meas: Measurements, frames, click_rows=None) -> dict[int, np.ndarray]:
    """continuous-symmetry object index -> its annotated (posed) frames."""
    ck = meas.clicks
    rows = np.flatnonzero(np.isin(ck.frame, frames)) if click_rows is None else np.asarray(click_rows, int)
    objs = list(scene.spec.objects.values())
    return {oi: np.unique(ck.frame[rows][ck.obj[rows] == oi]) for oi, o in enumerate(objs)
            if o.symmetry.type == "continuous" and np.any(ck.obj[rows] == oi)}


def fixed_fragment(values: gtsam.Values, pose_keys) -> Fragment:
    """Hold poses at their values (recipe free.* = false)."""
    g = gtsam.NonlinearFactorGraph()
    nm = gtsam.noiseModel.Isotropic.Sigma(6, FIXED_SIGMA)
    for k in pose_keys:
        g.add(gtsam.PriorFactorPose3(k, values.atPose3(k), nm))
    return Fragment("fixed", g, np.full(g.size(), -1))


# --------------------------------------------------------------------------- values and composition
def square_corners(scene: Scene, world_T_marker: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Each marker's (4, 3) world corners on its square world_T_marker: the graph's N values."""
    return {t: transform_points(T, tag_corners_local(scene.spec.markers[t])[None])[0] for t, T in world_T_marker.items()}


def initial_values(scene: Scene, est: SceneEstimate, world_T_marker: dict[int, np.ndarray],
                   clicked: dict[int, np.ndarray], board_points, phased=None) -> gtsam.Values:
    v = gtsam.Values()
    for i, n in enumerate(scene.spec.static_cameras):
        if n in est.world_T_static:
            v.insert(keys.C(i), gtsam.Pose3(est.world_T_static[n]))
    board = scene.spec.board_corners_world()
    for t, c in board_points:
        v.insert(keys.B(t, c), board[t][c])
    corners = square_corners(scene, world_T_marker)
    for t, T in world_T_marker.items():
        v.insert(keys.M(t), gtsam.Pose3(T))
        local = tag_corners_local(scene.spec.markers[t])
        for c in range(4):
            v.insert(keys.N(t, c), corners[t][c])
            v.insert(keys.A(t, c), local[c])
    for f, T in zip(est.rig_frames, est.world_T_left):
        v.insert(keys.X(int(f)), gtsam.Pose3(T))
    objs = list(scene.spec.objects.items())
    for oi, kps in clicked.items():
        name, obj = objs[oi]
        T = est.world_T_object[name]
        v.insert(keys.O(oi), gtsam.Pose3(T))
        for k, pl in zip(kps, obj.keypoints[kps]):
            v.insert(keys.P(oi, int(k)), pl)
        if obj.symmetry.type != "continuous":
            world = transform_points(T, obj.keypoints[kps][None])[0]
            for k, pw in zip(kps, world):
                v.insert(keys.K(oi, int(k)), pw)
            continue
        for f in (phased or {}).get(oi, []):
            Tf = obj.pose_in_frame(T, est.phases.get(name), int(f))
            v.insert(keys.Q(oi, int(f)), gtsam.Pose3(Tf))
            for k, pw in zip(kps, transform_points(Tf, obj.keypoints[kps][None])[0]):
                v.insert(keys.R(oi, int(f), int(k)), pw)
    return v


# elimination order: known points first, then rig frames (each sees only its markers and
# clicked keypoints), then the small shared core. COLAMD finds about the same order but
# costs 0.2 s on a 2,100-frame scene; this costs 2 ms.
# A continuous-symmetry object's per-frame keypoints and poses go before the rig frames (with the CAD
# points first and the per-frame poses after them, the 1e12-scaled rigid ties cancel badly and GTSAM
# reports an indeterminant system).
_ELIMINATION_RANK = {keys.PHASED_KP: 0, keys.BOARD_PT: 0.5, keys.MARKER_LOCAL: 0.5, keys.KEYPOINT_CAD: 0.5,
                     keys.PHASED: 0.7, keys.RIG: 1, keys.KEYPOINT: 2, keys.MARKER_PT: 2, keys.MARKER: 3,
                     keys.OBJECT: 3, keys.STATIC: 4}


def elimination_ordering(values: gtsam.Values) -> gtsam.Ordering:
    ks = sorted(values.keys(), key=lambda k: (_ELIMINATION_RANK.get(chr(gtsam.Symbol(k).chr()), 5), k))
    o = gtsam.Ordering()
    for k in ks:
        o.push_back(k)
    return o


def clicked_keypoints(scene: Scene, meas: Measurements, frames, click_rows=None) -> dict[int, np.ndarray]:
    """object index -> every keypoint id, for each object with a click in a posed frame.

    All keypoints (not only the clicked ones) get a world Point3, so relabelling a click set
    never needs a new variable."""
    ck = meas.clicks
    rows = np.flatnonzero(np.isin(ck.frame, frames)) if click_rows is None else np.asarray(click_rows, int)
    objs = list(scene.spec.objects.values())
    return {int(o): np.arange(len(objs[int(o)].keypoints)) for o in np.unique(ck.obj[rows])}


def build_graph(scene: Scene, meas: Measurements, recipe: GraphRecipe, est: SceneEstimate,
                world_T_marker: dict[int, np.ndarray], click_rows=None, sigma_scales: dict[str, float] | None = None,
                reuse: dict[str, Fragment] | None = None) -> GraphBundle:
    """The joint graph of a scene around an estimate (usually the sequential pipeline's).

    Args:
        click_rows: rows of meas.clicks to use (default: all in posed frames).
        sigma_scales: family -> factor multiplying that family's sigmas (variance-component estimates).
        reuse: family -> a fragment an earlier build made from the same measurements, frames, markers,
            recipe and sigma scale (the caller checks that), taken instead of building it again.
    """
    scales = sigma_scales or {}
    frames = est.rig_frames
    marker_tags = sorted(world_T_marker)
    clicked = clicked_keypoints(scene, meas, frames, click_rows)
    st = meas.static
    board_points = sorted({(int(t), int(c)) for t, c, tg in zip(st.tag, st.corner, st.target) if tg == BOARD})
    phased = phased_frames(scene, meas, frames, click_rows)
    values = initial_values(scene, est, world_T_marker, clicked, board_points, phased)
    def rigid(sc):       # the recipe with its rigid ties' sigma times sc (solve.optimize relaxes them to get unstuck)
        return replace(recipe, noise=replace(recipe.noise, rigid_m=recipe.noise.rigid_m * sc))

    builders = {
        "static_corners": lambda sc: static_fragment(scene, meas, recipe, marker_tags, sc),
        "rig_corners": lambda sc: rig_fragment(scene, meas, recipe, frames, marker_tags, sc),
        "clicks": lambda sc: clicks_fragment(scene, meas, recipe, frames, click_rows, sc),
        "markers": lambda sc: markers_fragment(scene, rigid(sc), marker_tags),
        "objects": lambda sc: objects_fragment(scene, rigid(sc), clicked, phased),
    }
    used = {f: scales.get(f, 1.0) for f in builders}
    reuse = reuse or {}
    frags = [reuse[f] if f in reuse else builders[f](used[f])
             for f in ("static_corners", "markers", "rig_corners", "clicks", "objects")]
    frags.append(gauge_fragment(scene, recipe, values, clicked, phased))
    fixed = []
    fr = recipe.free
    if not fr.static_cameras:
        fixed += [keys.C(i) for i in range(len(scene.spec.static_cameras))]
    if not fr.markers:
        fixed += [keys.M(t) for t in marker_tags]
    if not fr.rig:
        fixed += [keys.X(int(f)) for f in frames]
    if not fr.objects:
        fixed += [keys.O(o) for o in clicked]
    if fixed:
        frags.append(fixed_fragment(values, fixed))
    graph, offsets = compose(frags)
    return GraphBundle(graph, values, frags, offsets, builders, used, spec_digest(scene))


def spec_digest(scene: Scene) -> str:
    """A digest of the scene's spec (cameras, rig, board, markers, objects): equal specs, equal digests."""
    import hashlib
    import pickle
    return hashlib.sha1(pickle.dumps(scene.spec)).hexdigest()
