"""Which frames to annotate: the paper's FPS vs the information method, with a simulated annotator.

For each seed: a paperlike scene (shortened to --frames rig frames); one object's clicks are removed,
then a simulated annotator (stereobj_ba.simulate.annotate: every visible keypoint in the left view,
the right view with probability 0.6, click noise of the scene) clicks frames chosen by
- fps: farthest point sampling of the camera positions (the paper's way), or
- information: `suggest_frames(..., method="information")` after each re-solve,
starting from the same 2 FPS frames. After each addition the scene is re-solved and the object's
predicted keypoint RMSE (covariance) and actual RMSE (vs ground truth) recorded. The figure of merit:
how many information-chosen frames reach the RMSE that 20 FPS-chosen frames give.

Secondary figures (the primary one above is unchanged by them):
- the actual keypoint RMSE vs ground truth along both curves (noisy: one realisation of the clicks);
- the information method's prediction (its suggestion's predicted RMSE) vs the re-solve, per step;
- with --oracle, an upper-bound experiment in the exact linearised model at the 2-seed-frame solve
  (suggest.InformationModel): greedy plus exchange (swap) refinement of the whole set, the frames it
  needs to reach the FPS set's RMSE in the same model, a real re-solve of its set of 0.7 x target frames,
  and the same for a clairvoyant oracle that knows which frames the annotator will also click in the
  right view (not available to a real method).

Usage:
    python bench/bench_suggest.py [--seeds 1 2 3 4 5] [--frames 700] [--object bracket] [--target 20] [--oracle]
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import stereobj_ba as sb
from stereobj_ba.scene import Annotations
from stereobj_ba.simulate import annotate, simulate, write_scene
from stereobj_ba.suggest import InformationModel, candidate_frames, suggest_frames


def concat(a: Annotations, b: Annotations) -> Annotations:
    out = Annotations(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in a.__dataclass_fields__))
    return replace(out, line=np.arange(1, len(out) + 1))


def run(scene, sim, name, frames, clicks_for):
    ann = scene.annotations.select(scene.annotations.object != name)
    for f in frames:
        ann = concat(ann, clicks_for(f))
    sc = replace(scene, annotations=ann)
    r = sb.solve(sc)
    rep = sb.covariance(sc, r.estimate)
    ev = sb.evaluate(sc, r.estimate, sim.truth)
    return sc, r, rep.objects[name].keypoint_rmse_m, ev["objects"][name]["keypoint_rmse_mm"] / 1e3, rep


def swap_refine(model, sel, passes=3):
    """Exchange refinement: replace each chosen candidate by the best other one while the set's RMSE drops."""
    sel = list(sel)
    cur = model.rmse(model.state_of(sel))
    for _ in range(passes):
        improved = False
        for j in range(len(sel)):
            rest = sel[:j] + sel[j + 1:]
            avail = np.ones(len(model.cand), bool)
            avail[rest] = False
            s = np.where(avail, model.scores(model.state_of(rest)), np.inf)
            i = int(np.argmin(s))
            if s[i] < cur * (1 - 1e-9) and i != sel[j]:
                sel[j], cur, improved = i, float(s[i]), True
        if not improved:
            break
    return sel, cur


def oracle(sc, r, rep, name, first, fps_order, target, run_set, clicks_for):
    """Upper-bound experiment in the exact linearised model (module docstring)."""
    cand = candidate_frames(sc, r.estimate, name)
    pos = {int(f): i for i, f in enumerate(cand)}
    fps_idx = [pos[f] for f in fps_order[len(first):target] if f in pos]
    m = InformationModel(sc, r.estimate, name, cand, rep)
    # clairvoyant: each frame's information with the right view clicked or not, as the annotator will
    right = np.array([bool(np.any(clicks_for(int(f)).view == 1)) for f in cand])
    mc = InformationModel(sc, r.estimate, name, cand, rep, right_p=1.0)
    m0 = InformationModel(sc, r.estimate, name, cand, rep, right_p=0.0)
    mc.Lam = np.where(right[:, None, None], mc.Lam, m0.Lam)
    n_small = int(round(0.7 * target))
    out = {}
    for lab, mod in (("expected", m), ("clairvoyant", mc)):
        goal = mod.rmse(mod.state_of(fps_idx))
        g, rg = mod.greedy(target - len(first))
        need = next((i + 1 + len(first) for i, x in enumerate(rg) if x <= goal), None)
        # can exchange refinement reach the goal with fewer frames than greedy?
        while need is not None and need - 1 > len(first):
            sel, cur = swap_refine(mod, g[:need - 1 - len(first)])
            if cur > goal:
                break
            need -= 1
        sel, cur = swap_refine(mod, g[:n_small - len(first)])
        _, _, pred, _, _ = run_set(list(first) + [int(cand[i]) for i in sel])
        out[lab] = dict(goal_model=goal, need=need, greedy_small=rg[n_small - len(first) - 1], swap_small=cur,
                        resolve_small=pred, n_small=n_small)
    out["floor_all_clicked"] = m.rmse(m.state_of(range(len(cand))))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--frames", type=int, default=700)
    ap.add_argument("--object", default="bracket")
    ap.add_argument("--target", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("bench/out/suggest"))
    ap.add_argument("--oracle", action="store_true", help="also run the upper-bound experiment (see docstring)")
    ap.add_argument("--right-view-p", type=float, default=None,
                    help="the information method's expected right-view share (default: suggest_frames', the "
                         "share in the scene's clicks so far)")
    ap.add_argument("--min-angle", type=float, default=None,
                    help="the information method's min_angle_deg (default: suggest_frames')")
    args = ap.parse_args()
    results = []
    for seed in args.seeds:
        sim = simulate("paperlike", seed, n_frames=args.frames)
        d = args.out / f"seed{seed}"
        write_scene(sim, d)
        scene = sb.load_scene(d)
        name = args.object
        cache = {}

        def clicks_for(f, seed=seed, sim=sim, name=name, cache=cache):
            if f not in cache:
                cache[f] = annotate(sim, name, [f], np.random.default_rng([seed, f]))
            return cache[f]

        # the two seed frames, and the FPS order, from a solve of the scene without this object's clicks
        # but with the seed frames (FPS needs only camera positions)
        base = replace(scene, annotations=scene.annotations.select(scene.annotations.object != name))
        first = sim.truth.extra["noise"]["annotated_frames"][name][:2]
        sc, r, _, _, rep = run(scene, sim, name, first, clicks_for)
        fps_order = list(first) + [s.frame for s in suggest_frames(sc, r.estimate, name, args.target - 2, "fps",
                                                                    report=rep)]
        curve_fps = {}
        for n in range(2, args.target + 1, 2):
            _, _, pred, act, _ = run(scene, sim, name, fps_order[:n], clicks_for)
            curve_fps[n] = (pred, act)
        goal = curve_fps[args.target][0]
        chosen = list(first)
        curve_info = {}
        sc, r, pred, act, rep = run(scene, sim, name, chosen, clicks_for)
        curve_info[2] = (pred, act)
        orc = oracle(sc, r, rep, name, first, fps_order, args.target,
                     lambda fr: run(scene, sim, name, fr, clicks_for), clicks_for) if args.oracle else None
        pred_of, t_sug = {}, []
        while len(chosen) < args.target and pred > goal:
            t0 = time.perf_counter()
            nxt = suggest_frames(sc, r.estimate, name, 1, "information", report=rep, right_p=args.right_view_p,
                                 **({} if args.min_angle is None else {"min_angle_deg": args.min_angle}))
            t_sug.append(time.perf_counter() - t0)
            if not nxt:
                break
            chosen.append(nxt[0].frame)
            pred_of[len(chosen)] = nxt[0].predicted_keypoint_rmse_m
            sc, r, pred, act, rep = run(scene, sim, name, chosen, clicks_for)
            curve_info[len(chosen)] = (pred, act)
        reached = min((n for n, (p, _) in curve_info.items() if p <= goal), default=None)
        goal_act = curve_fps[args.target][1]
        reached_act = min((n for n, (_, a) in curve_info.items() if a <= goal_act), default=None)
        ratio = [pred_of[n] / curve_info[n][0] for n in pred_of]
        results.append(dict(seed=seed, fps=curve_fps, info=curve_info, fps_frames=fps_order, info_frames=chosen, goal=goal, reached=reached,
                            reached_actual=reached_act, predicted=pred_of, oracle=orc, suggest_s=t_sug))
        print(f"seed {seed}: {args.target} FPS frames -> predicted {goal * 1e3:.3f} mm (actual "
              f"{curve_fps[args.target][1] * 1e3:.3f}); information reaches it with "
              f"{reached if reached else '>' + str(args.target)} frames", flush=True)
        print("   FPS  n: " + "  ".join(f"{n}:{p * 1e3:.3f}" for n, (p, _) in curve_fps.items()))
        print("   info n: " + "  ".join(f"{n}:{p * 1e3:.3f}" for n, (p, _) in curve_info.items()))
        print(f"   frames chosen: FPS {fps_order}; information {chosen}")
        print("   actual RMSE vs ground truth (mm), FPS: " + "  ".join(f"{n}:{a * 1e3:.3f}" for n, (_, a) in curve_fps.items()))
        print("   actual RMSE vs ground truth (mm), info: " + "  ".join(f"{n}:{a * 1e3:.3f}" for n, (_, a) in curve_info.items()))
        print(f"   actual: information reaches FPS-{args.target}'s actual {goal_act * 1e3:.3f} mm with "
              f"{reached_act if reached_act else '>' + str(args.target)} frames")
        print(f"   one-step prediction / re-solve: mean {np.mean(ratio):.3f}, range {min(ratio):.3f}-{max(ratio):.3f}; "
              f"suggest call {np.mean(t_sug):.2f} s (max {max(t_sug):.2f})")
        if orc:
            print(f"   oracle (exact linearised model at the 2-frame solve; all candidates clicked: "
                  f"{orc['floor_all_clicked'] * 1e3:.3f} mm):")
            for lab in ("expected", "clairvoyant"):
                o = orc[lab]
                print(f"     {lab:11s}: FPS-{args.target} in the model {o['goal_model'] * 1e3:.3f} mm, greedy+swap reaches it "
                      f"with {o['need'] or '>' + str(args.target)} frames; {o['n_small']} frames: greedy "
                      f"{o['greedy_small'] * 1e3:.3f}, greedy+swap {o['swap_small'] * 1e3:.3f}, re-solve "
                      f"{o['resolve_small'] * 1e3:.3f} (goal {goal * 1e3:.3f})")
        del base
    need = [r["reached"] or args.target for r in results]
    print()
    print(f"frames needed to reach the keypoint RMSE of {args.target} FPS frames: information "
          f"{', '.join(str(n) for n in need)} (mean {np.mean(need):.1f}; {100 * (1 - np.mean(need) / args.target):.0f}% "
          f"fewer on average, {100 * (1 - max(need) / args.target):.0f}% fewer in the worst scene)")
    if args.oracle:
        for lab in ("expected", "clairvoyant"):
            on = [r["oracle"][lab]["need"] or args.target for r in results]
            ok = sum(r["oracle"][lab]["resolve_small"] <= r["goal"] for r in results)
            print(f"oracle ({lab} right views), frames needed in the model: {', '.join(map(str, on))} (mean "
                  f"{np.mean(on):.1f}; {100 * (1 - np.mean(on) / args.target):.0f}% fewer); its "
                  f"{results[0]['oracle'][lab]['n_small']}-frame set reaches the goal after a re-solve in {ok} of "
                  f"{len(results)} scenes")
    na = [r["reached_actual"] or args.target for r in results]
    print(f"secondary, actual RMSE vs ground truth: information needs {', '.join(map(str, na))} (mean {np.mean(na):.1f})")
    (args.out / "bench_suggest.json").write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
