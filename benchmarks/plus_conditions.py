"""A picture of the Plus setting: the front camera of two scenes under each perturbation
dimension (the wrist camera for robot_init), drawn from the training and the test ranges.
Run: python benchmarks/plus_conditions.py [--task stack] [--png docs/plus_conditions.png]"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import sim_ur7e as S  # noqa: E402
from world import tasks  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--task", default="stack", choices=S.TASKS, help="which task's scene")
    ap.add_argument("--seed", type=int, default=tasks.TEST_SEED0, help="scene seed (and the perturbation draws)")
    ap.add_argument("--png", default="docs/plus_conditions.png", help="output figure")
    args = ap.parse_args(argv)
    dims = ("clean",) + S.PERTURBATIONS
    fig, axes = plt.subplots(len(dims), 4, figsize=(6.4, 1.75 * len(dims)))
    for row, dim in enumerate(dims):
        for col, (split, seed) in enumerate((("train", args.seed), ("train", args.seed + 1),
                                             ("test", args.seed), ("test", args.seed + 1))):
            env = S.UR7eEnv(args.task, perturb={} if dim == "clean" else {dim: 1.0}, split=split)
            obs, _ = env.reset(seed=seed)    # columns 1 and 3 show one scene, 2 and 4 the next
            env.close()
            ax = axes[row, col]
            ax.imshow(obs["images"][1 if dim == "robot_init" else 0])
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"{split} ranges, seed +{col % 2}", fontsize=7)
            if col == 0:
                ax.set_ylabel(dim if dim != "robot_init" else "robot_init\n(wrist)", fontsize=8)
            if dim == "language":
                words = obs["instruction"].split()
                ax.set_xlabel(" ".join(words[:6]) + "\n" + " ".join(words[6:]), fontsize=5)
    fig.suptitle(f"{args.task}: front camera per perturbation, training vs test ranges", fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(args.png) or ".", exist_ok=True)
    fig.savefig(args.png, dpi=130)
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
