"""Where the Layout condition's failures lie: success by the side of the usual block region the
named block was moved to (world.perturbations.layout_plan: nearer the robot, farther, or to its right).

    python benchmarks/layout_sides.py results/suite_plus_val_pick_place_baseline_s0.json \
        results/suite_plus_val_pick_place_cons3_s0.json

Each file is an `eval.py --suite plus` record; the scenes are rebuilt from the episode seeds
(a reset, no rendering), so files that share seeds share scenes. Prints one row per file and
side with the episodes, the success and the failures' final phases.
"""
import argparse
import collections
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim_ur7e  # noqa: E402
from rollout import wilson  # noqa: E402
from world import scene  # noqa: E402


def side_of(env, seed):
    """'near', 'far', 'right' or 'inside': where the named block sits after a Layout reset."""
    env.reset(seed=seed)
    x, y = env.block_pose(env.target)[0][:2]
    (x0, x1), y0 = scene.BLOCK_X, scene.BLOCK_Y[0]
    return "near" if x < x0 else "far" if x > x1 else "right" if y < y0 else "inside"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("suites", nargs="+", help="eval_suite_plus.json files (one checkpoint each)")
    args = ap.parse_args(argv)
    envs, sides = {}, {}
    print("| file | variant | side | episodes | success (95% CI) | failures' final phase |\n|---|---|---|---|---|---|")
    for path in args.suites:
        rec = json.load(open(path))[0]
        env = envs.setdefault(rec["task"], sim_ur7e.UR7eEnv(rec["task"], perturb={"layout": 1.0}, render=False))
        by = collections.defaultdict(list)
        for o in rec["conditions"]["Layout"]["outcomes"]:
            key = (rec["task"], o["seed"])
            sides[key] = sides.get(key) or side_of(env, o["seed"])
            by[sides[key]].append(o)
        for side, outs in sorted(by.items()):
            k = sum(o["success"] for o in outs)
            lo, hi = wilson(k, len(outs))
            phases = collections.Counter(o["phase"] for o in outs if not o["success"])
            print(f"| {os.path.basename(path)} | {rec['variant']} | {side} | {len(outs)} | {k / len(outs):.0%} "
                  f"[{lo:.0%}, {hi:.0%}] | {', '.join(f'{p} {n}' for p, n in phases.most_common()) or '-'} |")


if __name__ == "__main__":
    main()
