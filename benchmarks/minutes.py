"""What a time budget buys: `train.py --minutes M` for several budgets, each evaluated on 100
validation episodes, plotted as success against minutes of policy training.

    python benchmarks/minutes.py --task stack --budgets 6 10 15 22
    python benchmarks/minutes.py --add-run out/stack_cac/ckpt.pt          # a fixed-steps run as a point
    python benchmarks/minutes.py --plot-only --commit <sha> [<sha> ...] --png results/minutes.png

The demos and the tokenizer are built once first (a one-step run into a scratch folder), so
every budget finds them cached and spends its minutes on the policy: the x axis is policy
minutes on this machine, and each record also keeps the steps those minutes bought, which is
what carries over to another machine (train.py's --forecast and --minutes read this file to
say what success a budget's steps should give). Runs go one after the other, never two at
once, and a finished (task, seed, budget, recipe) is skipped when the script runs again.
Choices are made on validation seeds (from 5 * 10^5); test seeds are never used here.
"""
import argparse
import hashlib
import json
import os
import re
import shlex
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import torch  # noqa: E402

import sim_ur7e  # noqa: E402
from checkpoint import git_commit, load_policy  # noqa: E402
from eval import refuse_training_seeds  # noqa: E402
from rollout import evaluate  # noqa: E402
from progress import machine_line  # noqa: E402
from runtime import recipe_of  # noqa: E402
from world import tasks  # noqa: E402


def train(task, seed, minutes, extra, runs, data):
    """One train.py run; returns (checkpoint path, train.py's log)."""
    recipe = hashlib.sha1(shlex.join(extra).encode()).hexdigest()[:6]       # one folder per recipe and budget
    out = os.path.join(runs, f"{task}_s{seed}_{recipe}_{minutes:g}min")
    cmd = [sys.executable, "train.py", "--task", task, "--seed", str(seed), "--eval-episodes", "0", "--data", data,
           "--out", out] + (["--minutes", f"{minutes:g}", "--resume"] if minutes else ["--steps", "1"])
    os.makedirs(out, exist_ok=True)
    with open(out + ".log", "w") as log:
        if subprocess.run(cmd + extra, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT).returncode:
            raise SystemExit(f"{shlex.join(cmd + extra)} failed; see {out}.log")
    return os.path.join(out, f"{task}_cac", "ckpt.pt"), open(out + ".log").read()


def measure(args, minutes, records):
    path, log = train(args.task, args.seed, minutes, shlex.split(args.extra), args.runs, args.data)
    policy_min = float(re.search(r"^trained \d+ steps in ([\d.]+) min", log, flags=re.M).group(1))
    record(args, path, minutes, policy_min, records)


def add_run(args, path, records):
    """A fixed-steps run (train.py without --minutes) as its own point of the curve: its policy
    minutes are the mean step time its log.jsonl recorded, times its steps."""
    with open(os.path.join(os.path.dirname(path), "log.jsonl")) as f:
        last = [json.loads(line) for line in f][-1]
    record(args, path, None, last["step_ms"] * last["step"] / 6e4, records)


def record(args, path, minutes, policy_min, records):
    """Evaluate the checkpoint on the validation episodes and append its record (written atomically)."""
    policy, ck = load_policy(path)
    run = ck["meta"]["run"]
    refuse_training_seeds(ck, args.episodes_seed, args.episodes, path)
    torch.manual_seed(0)
    res = evaluate(policy, run["task"], args.episodes, args.episodes_seed)
    rec = {"task": run["task"], "seed": run["seed"], "budget_min": minutes, "steps": run["steps"],
           "policy_min": policy_min, "recipe": recipe_of(run), "episodes": res["episodes"], "seed0": args.episodes_seed,
           "success": res["success"], "ci95": res["ci95"], "outcomes": res["outcomes"],
           "checkpoint": os.path.relpath(path, args.runs), "commit": ck.get("commit") or git_commit(),
           "machine": machine_line()}
    budget = "fixed steps" if minutes is None else f"--minutes {minutes:g}"
    print(f"{rec['task']} seed {rec['seed']}, {budget}: {run['steps']} steps in {policy_min:.1f} min -> "
          f"{res['success']:.0%} [{res['ci95'][0]:.0%}, {res['ci95'][1]:.0%}]", flush=True)
    records.append(rec)
    tmp = args.json + ".tmp"
    with open(tmp, "w") as f:
        json.dump(records, f, indent=1)
    os.replace(tmp, args.json)


def plot(records, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.6))
    groups = sorted({(r["task"], r["seed"], json.dumps(r["recipe"], sort_keys=True)) for r in records})
    recipes = [json.loads(g[2]) for g in groups]
    differ = sorted(k for k in set().union(*recipes) if len({json.dumps(r.get(k)) for r in recipes}) > 1)
    for task, seed, recipe in groups:
        said = ", ".join(f"{k} {json.loads(recipe).get(k)}" for k in differ)          # what tells the curves apart
        rs = sorted((r for r in records if (r["task"], r["seed"], json.dumps(r["recipe"], sort_keys=True))
                     == (task, seed, recipe)), key=lambda r: r["policy_min"])
        x, y = [r["policy_min"] for r in rs], [100 * r["success"] for r in rs]
        err = [[100 * (r["success"] - r["ci95"][0]) for r in rs], [100 * (r["ci95"][1] - r["success"]) for r in rs]]
        label = f"{task}, training seed {seed}" + (f", {said}" if said else "")
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
        for r in rs:
            ax.annotate(f"{r['steps']}", (r["policy_min"], 100 * r["success"]), textcoords="offset points",
                        xytext=(4, -11), fontsize=7)
    ax.set_xlabel(f"minutes of policy training (labels: steps)\n{records[0]['machine'].split(',')[0]}", fontsize=8)
    ax.set_ylabel(f"validation success (%), {records[0]['episodes']} ep.")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="stack", choices=sim_ur7e.TASKS, help="task to train")
    ap.add_argument("--budgets", type=float, nargs="*", default=[6, 10, 15, 22], help="--minutes of each run")
    ap.add_argument("--seed", type=int, default=0, help="training seed (demos, init)")
    ap.add_argument("--extra", default="", help="more train.py arguments, e.g. a model shape, quoted")
    ap.add_argument("--episodes", type=int, default=100, help="validation episodes per budget")
    ap.add_argument("--episodes-seed", type=int, default=tasks.VAL_SEED0, help="first validation seed")
    ap.add_argument("--runs", default="runs/minutes", help="run folders")
    ap.add_argument("--data", default="data", help="demo and tokenizer cache")
    ap.add_argument("--json", default=os.path.join(ROOT, "results", "minutes.json"), help="records (kept, extended)")
    ap.add_argument("--png", default=None, help="write the figure here")
    ap.add_argument("--plot-only", action="store_true", help="train nothing; re-plot --json")
    ap.add_argument("--add-run", nargs="+", default=[], metavar="CKPT",
                    help="train nothing; add these fixed-steps checkpoints (train.py without --minutes) as points")
    ap.add_argument("--commit", nargs="+", default=None,
                    help="plot only the records trained at these commits (one recipe, one machine)")
    args = ap.parse_args()
    records = json.load(open(args.json)) if os.path.exists(args.json) else []
    for path in args.add_run:
        add_run(args, os.path.abspath(path), records)
    if not args.plot_only and not args.add_run:
        args.runs, args.data = os.path.abspath(args.runs), os.path.abspath(args.data)
        path, _ = train(args.task, args.seed, 0, shlex.split(args.extra), args.runs, args.data)   # the caches
        recipe = recipe_of(json.loads(torch.load(path, map_location="cpu", weights_only=True)["config"])["run"])
        for m in args.budgets:
            if any((r["task"], r["seed"], r["budget_min"], r["recipe"]) == (args.task, args.seed, m, recipe)
                              for r in records):
                print(f"--minutes {m:g}: measured already")
                continue
            measure(args, m, records)
    shown = [r for r in records if args.commit is None or r["commit"] in args.commit]
    if args.png and shown:
        plot(shown, args.png)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
