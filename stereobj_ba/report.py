"""The labeling-error report: a terminal table, and a self-contained HTML page with plots."""
from __future__ import annotations

import base64
import html
import io

import numpy as np

from .covariance import CovarianceReport
from .scene import Scene, SceneEstimate

NO_OBJECT = "no object solved"


def _num(x, fmt: str = ".3f", scale: float = 1.0) -> str:
    """``x * scale`` formatted, or "-" for a missing (None) or non-finite value: never "nan"."""
    if x is None or not np.isfinite(x):
        return "-"
    return f"{x * scale:{fmt}}"


def format_report(rep: CovarianceReport, scene: Scene) -> str:
    src = "the recipe's sigmas (--fixed-sigmas)" if rep.fixed_sigmas else "sigmas estimated from the residuals"
    lines = [f"labeling error of scene '{scene.spec.name}' ({src})", ""]
    w = max([14] + [len(n) + 2 for n in rep.objects])      # the name column: a long name keeps the columns apart
    lines.append(f"{'noise family':<16}{'recipe px':>10}{'estimated px':>14}{'used px':>9}{'coordinates':>14}"
                 f"{'redundancy':>12}")
    for f, n in rep.noise.items():
        if n.measurements == 0:
            continue
        used = n.recipe_sigma_px * rep.sigma_scales[f]
        lines.append(f"{f:<16}{n.recipe_sigma_px:>10.3f}{n.estimated_sigma_px:>14.3f}{used:>9.3f}"
                     f"{n.measurements:>14d}{n.redundancy:>12.1f}")
    lines.append("")
    if not rep.objects:
        lines.append(NO_OBJECT)
    else:
        lines.append(f"{'object':<{w}}{'kp RMSE mm':>11}{'ADD(-S) mm':>11}{'rot 1-sigma deg (x y z)':>25}"
                     f"{'trans 1-sigma mm (x y z)':>26}{'worst dir (world) 1-sigma mm':>31}{'camera : clicks':>17}")
    for name, o in rep.objects.items():
        v, s = o.worst_direction()
        rot = " ".join(f"{x:.3f}" for x in o.sigma_rotation_deg)
        tr = " ".join(f"{x:.3f}" for x in o.sigma_translation_mm)
        add = _num(o.expected_add_bop_m, scale=1e3)
        share = f"{100 * (1 - o.click_share):.0f}% : {100 * o.click_share:.0f}%"
        lines.append(f"{name:<{w}}{_num(o.keypoint_rmse_m, scale=1e3):>11}{add:>11}{rot:>25}{tr:>26}"
                     f"{'[' + ' '.join(f'{x:+.2f}' for x in v) + '] ' + f'{s * 1e3:.3f}':>31}{share:>17}")
        for u in o.unobservable:
            lines.append(f"{'':<{w}}unobservable: tangent [{' '.join(f'{x:+.3f}' for x in u)}] "
                         f"(rotation about the symmetry axis or a direction no click constrains); "
                         f"the numbers above are for the rest")
    if rep.static_cameras:
        lines.append("")
        for n, c in rep.static_cameras.items():
            lines.append(f"static camera {n}: rotation 1-sigma {np.degrees(np.sqrt(np.trace(c[:3, :3]))):.4f} deg, "
                         f"position 1-sigma {np.sqrt(np.trace(c[3:, 3:])) * 1e3:.3f} mm")
    if rep.monte_carlo:
        mc = rep.monte_carlo
        lines.append("")
        stalled = f"; {mc['not_converged']} stopped at the iteration cap" if mc.get("not_converged") else ""
        lines.append(f"Monte Carlo ({mc['samples']} re-solves of re-sampled measurements{stalled}): keypoint RMSE mm")
        if not mc.get("objects"):
            lines.append(f"  {NO_OBJECT}")
        for n, v in mc.get("objects", {}).items():
            lines.append(f"  {n:<{w}} Monte Carlo {_num(v.get('keypoint_rmse_m'), scale=1e3)}   analytic "
                         f"{_num(v.get('analytic_keypoint_rmse_m'), scale=1e3)}   ratio {_num(v.get('ratio'), '.2f')}")
    if rep.frames:
        lines.append("")
        lines.append("per frame, in the left camera (what a network trained on the labels sees): keypoint RMSE mm")
        names = list(rep.objects)
        if not names:
            lines.append(f"  {NO_OBJECT} ({len(rep.frames)} frames asked for)")
        else:
            lines.append(f"{'frame':>7}" + "".join(f"{n:>{w}}" for n in names))
            for fc in rep.frames:
                lines.append(f"{fc.frame:>7}" + "".join(f"{_num(fc.keypoint_rmse_m.get(n), scale=1e3):>{w}}"
                                                        for n in names))
    if rep.timings:
        lines.append("")
        lines.append("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in rep.timings.items()))
    return "\n".join(lines)


# --------------------------------------------------------------------------- HTML
def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


MESH_RGB = np.array([0.72, 0.82, 0.97])     # a light steel blue, under the red ellipses and black marks


def _draw_mesh(ax, scene, obj, left_T_object, cam) -> None:
    """The object's CAD mesh as seen by the camera (painter's algorithm, shaded by facing)."""

    from matplotlib.collections import PolyCollection
    from .io.mesh import load_mesh
    mesh = load_mesh(scene.root, obj.model, keypoints=obj.keypoints)
    if mesh is None:
        return
    v = np.asarray(mesh.vertices) @ left_T_object[:3, :3].T + left_T_object[:3, 3]
    faces = np.asarray(mesh.faces)
    if np.any(v[:, 2] <= 0):
        return
    uv = cam.project(v)
    tri = v[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
    facing = -np.einsum("ij,ij->i", normal, tri.mean(1) / np.linalg.norm(tri.mean(1), axis=1, keepdims=True))
    keep = facing > 0
    order = np.argsort(-tri[keep].mean(1)[:, 2])            # far first
    shade = 0.6 + 0.4 * facing[keep][order]                 # a headlight: faces turned away darken
    rgb = np.outer(shade, MESH_RGB)
    ax.add_collection(PolyCollection(uv[faces[keep][order]], facecolors=rgb, edgecolors=rgb, linewidths=0.3,
                                     zorder=0))                # edges in the face's colour: no seams


def html_report(rep: CovarianceReport, scene: Scene, solution: SceneEstimate, residuals: dict) -> str:
    """A self-contained HTML page (PNG plots embedded) of a covariance report."""
    import matplotlib
    matplotlib.use("Agg")
    # names are drawn as they are: "$" starts no mathtext ("box_$2^$" raised a parse error, "$x_1$" was typeset)
    with matplotlib.rc_context({"text.parse_math": False}):
        return _html_report(rep, scene, solution, residuals)


def _html_report(rep: CovarianceReport, scene: Scene, solution: SceneEstimate, residuals: dict) -> str:
    import matplotlib.pyplot as plt

    from .frames import inv_T

    imgs = []
    names = list(rep.objects)
    if names:                                   # none solved: no object plots, the page says so
        # 1. per-object error bars
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.2), layout="constrained")    # the right y label clear of the left
        x = np.arange(len(names))
        ax[0].bar(x - 0.2, [rep.objects[n].keypoint_rmse_m * 1e3 for n in names], 0.4, label="expected keypoint RMSE")
        ax[0].bar(x + 0.2, [np.nan if rep.objects[n].expected_add_bop_m is None else rep.objects[n].expected_add_bop_m * 1e3
                            for n in names], 0.4,
                  label="expected ADD (ADD-S if symmetric)")
        ax[0].set_xticks(x, names, rotation=20)
        ax[0].set_ylabel("mm")
        ax[0].set_ylim(0, 1.3 * ax[0].get_ylim()[1])          # room for the legend above the bars
        ax[0].legend(fontsize=8)
        ax[0].set_title("labeling error per object")
        tr = np.array([rep.objects[n].sigma_translation_mm for n in names])
        for j, lab in enumerate("xyz"):
            ax[1].errorbar(x + (j - 1) * 0.15, np.zeros(len(names)), yerr=tr[:, j], fmt="o", capsize=4, label=f"t{lab}")
        ax[1].set_xticks(x, names, rotation=20)
        ax[1].set_ylabel("1-sigma translation (mm)")
        ax[1].legend(fontsize=8)
        ax[1].set_title("pose translation uncertainty (object frame)")
        imgs.append(("Per-object error", _png(fig)))

        # 2. keypoint ellipses over a view of each object (the left camera of its most-clicked frame)
        ck = scene.annotations
        rig = scene.spec.rig
        cam = scene.camera(rig.left)
        n = len(names)
        fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 3.4), squeeze=False)
        for ax, name in zip(axes[0], names):
            obj = scene.spec.objects[name]
            sel = (ck.object == name) & (ck.view == 0)
            frames, counts = np.unique(ck.frame[sel], return_counts=True)
            frames = [f for f in frames[np.argsort(-counts)] if solution.rig_pose(int(f)) is not None]
            if not frames:
                ax.set_title(f"{name}: no left-view clicks")
                continue
            f = int(frames[0])
            L = inv_T(solution.rig_pose(f)) @ solution.world_T_object[name]
            _draw_mesh(ax, scene, obj, L, cam)
            kc = obj.keypoints @ L[:3, :3].T + L[:3, 3]
            uvk = cam.project(kc)
            # project each keypoint's world covariance into the image (camera frame -> pixels)
            R_cw = inv_T(solution.rig_pose(f))[:3, :3]
            magnify = 20.0
            for k in range(len(obj.keypoints)):
                S3 = R_cw @ rep.objects[name].keypoints[k] @ R_cw.T
                X, Y, Z = kc[k]
                fx, fy = cam.K[0, 0], cam.K[1, 1]
                Jp = np.array([[fx / Z, 0, -fx * X / Z**2], [0, fy / Z, -fy * Y / Z**2]])
                S2 = Jp @ S3 @ Jp.T
                w, V = np.linalg.eigh(S2)
                t = np.linspace(0, 2 * np.pi, 60)
                e = (V * np.sqrt(np.clip(w, 0, None)) * 2.4477 * magnify) @ np.stack([np.cos(t), np.sin(t)])
                ax.plot(uvk[k, 0] + e[0], uvk[k, 1] + e[1], "r-", lw=1)
            ax.plot(uvk[:, 0], uvk[:, 1], "k+", ms=6)
            ax.invert_yaxis()
            ax.set_aspect("equal")
            ax.set_title(f"{name}, frame {f} (95% ellipses x{magnify:.0f})", fontsize=9)
        imgs.append(("Keypoint error ellipses over the object (left camera)", _png(fig)))

    # 3. residual histograms per family
    fams = {}
    for fam, r in residuals.items():
        r = np.linalg.norm(np.asarray(r, float).reshape(len(r), -1), axis=1) if len(r) else np.zeros(0)
        r = r[np.isfinite(r)]
        if len(r):
            fams[fam] = r
    if fams:
        fig, axes = plt.subplots(1, len(fams), figsize=(3.6 * len(fams), 3), squeeze=False)
        for ax, (fam, r) in zip(axes[0], fams.items()):
            ax.hist(r, bins=60, color="C0")
            ax.set_title(f"{fam} (n={len(r)}, RMS {np.sqrt(np.mean(r**2)):.2f} px)", fontsize=9)
            ax.set_xlabel("residual (px)")
        imgs.append(("Residuals per factor family (raw pixels)", _png(fig)))

    # 4. rig trajectory coloured by pose uncertainty
    fr = np.array([f for f in sorted(rep.rig_translation_sigma_m) if solution.rig_pose(int(f)) is not None], int)
    if len(fr):
        pos = np.array([solution.rig_pose(int(f))[:3, 3] for f in fr])
        sig = np.array([rep.rig_translation_sigma_m[int(f)] for f in fr]) * 1e3
        fig, ax = plt.subplots(figsize=(6, 5), layout="constrained")
        sc = ax.scatter(pos[:, 0], pos[:, 1], c=sig, s=6, cmap="viridis")
        for n_, T in solution.world_T_object.items():
            ax.plot(T[0, 3], T[1, 3], "k^")
            ax.annotate(n_, T[:2, 3], xytext=(3, 3), textcoords="offset points", fontsize=7, clip_on=False)
        plt.colorbar(sc, label="1-sigma position (mm)")
        ax.set_aspect("equal")
        ax.set_xlabel("world x (m)")
        ax.set_ylabel("world y (m)")
        ax.set_title("rig trajectory (top view) coloured by pose uncertainty")
        imgs.append(("Rig trajectory", _png(fig)))

    rows = "".join(
        f"<tr><td>{html.escape(nm)}</td><td>{_num(o.keypoint_rmse_m, scale=1e3)}</td>"
        f"<td>{_num(o.expected_add_bop_m, scale=1e3)}</td>"
        f"<td>{100 * (1 - o.click_share):.0f}% : {100 * o.click_share:.0f}%</td>"
        f"<td>{len(o.unobservable)}</td></tr>" for nm, o in rep.objects.items())
    table = (f"<table><tr><th>object</th><th>expected keypoint RMSE (mm)</th><th>expected ADD(-S) (mm)</th>"
             f"<th>camera/markers : clicks</th><th>unobservable directions</th></tr>{rows}</table>"
             if rows else f"<p><b>{NO_OBJECT}</b>: no object table and no object plots.</p>")
    body = "".join(f"<h2>{html.escape(t)}</h2><img src='{src}'/>" for t, src in imgs)
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>stereobj-ba labeling error: {html.escape(scene.spec.name)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px}}img{{max-width:100%}}</style>
</head><body><h1>Labeling error of scene '{html.escape(scene.spec.name)}'</h1>
<p>{"Recipe sigmas" if rep.fixed_sigmas else "Noise estimated from the residuals"}; pose covariances in the body frame,
tangent [rx, ry, rz, tx, ty, tz] (docs/CONVENTIONS.md).</p>
{table}
{body}</body></html>"""
