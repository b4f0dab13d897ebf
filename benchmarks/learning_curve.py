"""Closed-loop success against training steps: evaluate checkpoints of one or more runs on
validation seeds and plot success (with 95% Wilson intervals) by step.

    python benchmarks/learning_curve.py --runs out/stack_cac --episodes 100 --png results/learning_curve.png

Each run folder's ckpt.pt is one point (under a cosine schedule a mid-run snapshot is not the
end of a shorter run, so the end points of runs with different --steps are the fair comparison;
ckpt_step*.pt snapshots that train.py wrote before 2026-12-23 are read too). Results go to --json, one record per checkpoint, with the per-episode
outcomes; choices are made on validation seeds (from 5 * 10^5), never on test seeds.
"""
import argparse
import glob
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import torch  # noqa: E402

import sim_ur7e  # noqa: E402
from eval import refuse_training_seeds  # noqa: E402
from rollout import evaluate  # noqa: E402
from checkpoint import load_policy  # noqa: E402
from world import tasks  # noqa: E402


def commit():
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def checkpoints(run):
    paths = glob.glob(os.path.join(run, "ckpt_step*.pt")) + [os.path.join(run, "ckpt.pt")]
    return [p for p in paths if os.path.exists(p)]


def line_of(r):
    """The line a record belongs to: records that name their VLM init are end points of runs of
    different lengths, one line per (task, init); older ones are a run's snapshots, a line each."""
    if "init" in r:
        return f"{r['task']}, --vlm-init {r['init']}, end points of runs"
    return f"{r['task']}, --steps {r['steps']} --batch-size {r['batch_size']}"


def plot(records, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for label in sorted({line_of(r) for r in records}):
        rs = sorted((r for r in records if line_of(r) == label), key=lambda r: r["step"])
        steps, sr = [r["step"] for r in rs], [100 * r["success"] for r in rs]
        err = [[100 * (r["success"] - r["ci95"][0]) for r in rs], [100 * (r["ci95"][1] - r["success"]) for r in rs]]
        ax.errorbar(steps, sr, yerr=err, marker="o", capsize=3, label=label)
    ax.set_xlabel("policy training step")
    ax.set_ylabel(f"validation success (%), {records[0]['episodes']} episodes")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="*", default=[], help="run folders (out/<task>_<variant>); none: only re-plot --json")
    ap.add_argument("--episodes", type=int, default=100, help="validation episodes per checkpoint")
    ap.add_argument("--seed", type=int, default=tasks.VAL_SEED0, help="first validation seed")
    ap.add_argument("--json", default=os.path.join("results", "learning_curve.json"), help="records (kept, extended)")
    ap.add_argument("--png", default=None, help="write the plot here")
    args = ap.parse_args()
    records = json.load(open(args.json)) if os.path.exists(args.json) else []
    for run in args.runs:
        for path in checkpoints(run):
            policy, ck = load_policy(path)
            meta = ck["meta"]["run"]
            refuse_training_seeds(ck, args.seed, args.episodes, path)
            if any(r["run"] == run and r["step"] == ck["step"] and r["episodes"] == args.episodes for r in records):
                continue
            torch.manual_seed(0)
            res = evaluate(policy, ck["meta"]["task"], args.episodes, args.seed)
            records.append({"run": run, "step": ck["step"], "steps": meta["steps"], "batch_size": meta["batch_size"],
                            "task": ck["meta"]["task"], "init": meta.get("vlm_init", "scratch"), "commit": commit(),
                            "episodes": res["episodes"], "seed0": args.seed, "success": res["success"],
                            "ci95": res["ci95"], "outcomes": res["outcomes"]})
            print(f"{path}: step {ck['step']} of {meta['steps']}: {res['success']:.0%} "
                  f"[{res['ci95'][0]:.0%}, {res['ci95'][1]:.0%}] on {res['episodes']} validation episodes", flush=True)
            os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
            with open(args.json + ".tmp", "w") as f:
                json.dump(records, f, indent=1)
            os.replace(args.json + ".tmp", args.json)
    if args.png:
        plot(records, args.png)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
