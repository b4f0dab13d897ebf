"""The Layout condition taken apart: is it the shifted block or the distractors beside it?

The Layout dimension (world.perturbations.layout_plan) does two things at once: the named block
moves beyond the usual region's edge, and 1-2 test distractors (a ball, a bar) join the scene.
This rolls a checkpoint on the same episode seeds three ways:
- both: the condition as the suite runs it;
- shift: the same shifted block, the distractors left out;
- distractors: the same distractors, the named block left where the clean scene puts it (a
  distractor that would then overlap it is moved to another free spot; the count is printed).
Each episode's draws are those of the full condition (the same rng calls), so the three rows
are paired episode by episode. It also splits `both` and `distractors` by the kinds present.

    python benchmarks/layout_parts.py runs/val/stack_cac_plus_s0/stack_cac/ckpt.pt \
        runs/val/stack_cac_pretrained_s0/stack_cac/ckpt.pt --episodes 100 --seed 500000

Writes results/layout_parts.json (per-episode outcomes, per checkpoint and mode).
"""
import argparse
import collections
import contextlib
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim_ur7e  # noqa: E402
from checkpoint import load_policy  # noqa: E402
from rollout import evaluate, wilson  # noqa: E402
from world import perturbations as P  # noqa: E402

MODES = ("both", "shift", "distractors")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@contextlib.contextmanager
def layout_mode(mode, log=None):
    """Replace layout_plan with one that keeps only `mode`'s part of each draw. log, if given,
    collects (named block's xy, [distractor names], how many were re-placed) per call."""
    full = P.layout_plan

    def plan(rng, split, sev, region, spots, own_xy):
        own = np.array(own_xy, dtype=float).copy()
        taken, xy, placed = full(rng, split, sev, region, list(spots), own_xy)
        base = taken[:len(taken) - len(placed)]             # layout_plan appends one spot per distractor
        dropped = 0
        if mode == "shift":
            placed, taken = [], base
        elif mode == "distractors":              # re-place a distractor that would overlap the unmoved block
            (x0, x1), (y0, y1) = region
            taken, kept = base[:-1] + [(own, 0.03)], []
            for n, w, yaw in placed:
                if np.linalg.norm(w - own) <= 0.10:
                    dropped += 1
                    w = P.free_spot(rng, lambda: np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)]), taken)
                if w is not None:
                    taken.append((w, 0.03))
                    kept.append((n, w, yaw))
            placed, xy = kept, None
        if log is not None:
            log.append((None if xy is None else xy.tolist(), [n for n, _, _ in placed], dropped))
        return taken, xy, placed
    P.layout_plan = plan
    try:
        yield
    finally:
        P.layout_plan = full


def scene_notes(task, mode, seeds):
    """{seed: (distractor names, dropped)} for the episodes `mode` builds (resets only, no rendering)."""
    env, notes = sim_ur7e.UR7eEnv(task, perturb={"layout": 1.0}, render=False), {}
    for s in seeds:
        log = []
        with layout_mode(mode, log):
            env.reset(seed=s)
        notes[s] = (log[-1][1], log[-1][2]) if log else ([], 0)
    env.close()
    return notes


def rate(outs):
    k = sum(o["success"] for o in outs)
    lo, hi = wilson(k, len(outs))
    return f"{k / len(outs):.0%} [{lo:.0%}, {hi:.0%}] of {len(outs)}" if outs else "-"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="train.py checkpoints (or save_pretrained folders)")
    ap.add_argument("--episodes", type=int, default=100, help="Layout episodes per mode")
    ap.add_argument("--seed", type=int, default=500_000, help="first episode seed (validation: 5 x 10^5)")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES, help="which parts to run")
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "layout_parts.json"), help="records")
    args = ap.parse_args(argv)
    if args.seed < 500_000:
        sys.exit("layout_parts: --seed must be a validation or test seed (>= 500000)")
    seeds = range(args.seed, args.seed + args.episodes)
    records = []
    print("| checkpoint | mode | success | by distractors present |\n|---|---|---|---|")
    for path in args.checkpoints:
        policy, ck = load_policy(path)
        task = ck["meta"]["task"]
        for mode in args.modes:
            notes = scene_notes(task, mode, seeds)
            with layout_mode(mode):
                res = evaluate(policy, task, args.episodes, args.seed, {"layout": 1.0}, progress=False)
            outs = res["outcomes"]
            for o in outs:
                o["distractors"], o["dropped"] = notes[o["seed"]]
            by = collections.defaultdict(list)
            for o in outs:
                by["+".join(sorted(o["distractors"])) or "none"].append(o)
            split = "; ".join(f"{k}: {rate(v)}" for k, v in sorted(by.items()))
            dropped = sum(o["dropped"] > 0 for o in outs)
            print(f"| {path} | {mode}{f' ({dropped} re-placed one)' if dropped else ''} | {rate(outs)} | {split} |",
                  flush=True)
            records.append({"checkpoint": path, "task": task, "mode": mode, "seed0": args.seed,
                            "episodes": args.episodes, "success": res["success"], "outcomes": outs})
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(records, f, indent=1)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
