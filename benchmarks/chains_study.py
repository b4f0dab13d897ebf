"""One policy for every subtask, measured on chains of five (CALVIN's protocol), resumable.

    python benchmarks/chains_study.py --curve               # choose: chains by training steps (validation seeds)
    python benchmarks/chains_study.py                        # the comparison: cac and baseline, 5 seeds each
    python benchmarks/chains_study.py --analyse-only         # the tables from results/chains.json

Every run trains `python train.py --task all --variant V --seed S [--steps N] <--extra>` into
--runs/<name>/ and runs `python eval.py --chains --chains-n` on its seeds (test seeds from 10^6
for the comparison, validation seeds from 5 * 10^5 for the curve), then
`python eval.py --episodes` on each task's own test episodes (the comparison only). Each
finished run adds one record to --results and is skipped next time. One run at a time.

The comparison follows the statistics protocol: the training seed is the unit, cac and
baseline share each seed's demos, tokenizer and chain seeds, and the headline is the mean of
the per-seed differences with a Student-t interval, for the average length and for the rate
of finishing all five. Five seeds per variant, fixed before the first result.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ablation import fmt_interval, seed_t_interval  # noqa: E402
from checkpoint import git_commit  # noqa: E402
from progress import machine_line  # noqa: E402

SEEDS, VARIANTS, CURVE_STEPS = 5, ("cac", "baseline"), (2000, 4000, 6000)


def runs(args):
    """(name, train.py flags, chain seed0, also per-task episodes) in the order they run."""
    if args.curve:
        return [(f"curve/cac/steps{n}", ["--variant", "cac", "--seed", "0", "--steps", str(n)], 5 * 10**5, False)
                for n in CURVE_STEPS]
    return [(f"all/{v}/s{s}", ["--variant", v, "--seed", str(s)], 10**6, True) for s in range(SEEDS) for v in VARIANTS]


def run_one(name, flags, seed0, per_task, args, results):
    out = os.path.join(args.runs, name.replace("/", "_"))
    train = [sys.executable, "train.py", "--task", "all", *flags, "--out", out, "--data", args.data,
             "--eval-episodes", "0", *args.extra.split()] + (["--resume"] if os.path.exists(out) else [])
    t0 = time.time()
    subprocess.run(train, cwd=args.code, check=True)
    train_min = (time.time() - t0) / 60
    ckpt = os.path.join(out, f"all_{flags[1]}", "ckpt.pt")
    subprocess.run([sys.executable, "eval.py", "--checkpoint", ckpt, "--chains", str(args.chains), "--seed", str(seed0),
                    "--out", out], cwd=args.code, check=True)
    rec = json.load(open(os.path.join(out, "eval_chains.json")))[0]
    tasks = {}
    if per_task:
        subprocess.run([sys.executable, "eval.py", "--checkpoint", ckpt, "--episodes", str(args.episodes),
                        "--out", out], cwd=args.code, check=True)
        tasks = {r["task"]: {"success": r["success"], "ci95": r["ci95"], "episodes": r["episodes"]}
                 for r in json.load(open(os.path.join(out, "eval_clean.json")))}
    results.append({"run": name, "variant": flags[1], "seed": int(flags[3]), "flags": flags, "extra": args.extra,
                    "seed0": seed0, "rates": rec["rates"], "avg_len": rec["avg_len"], "by_kind": rec["by_kind"],
                    "completed": [r["completed"] for r in sorted(rec["records"], key=lambda r: r["seed"])],
                    "tasks": tasks, "train_min": train_min, "commit": args.commit, "machine": machine_line(0.3)})
    tmp = args.results + ".tmp"
    with open(tmp, "w") as f:
        json.dump(results, f, indent=1)
    os.replace(tmp, args.results)


def analyse(results):
    """The chain table per variant (mean over seeds) and the paired cac - baseline intervals."""
    lines = ["| runs | seeds | 1 | 2 | 3 | 4 | 5 | Avg. Len. | minutes to train |", "|---|---|---|---|---|---|---|---|---|"]
    groups = {}
    for r in results:
        groups.setdefault(r["run"].rsplit("/s", 1)[0] if r["run"].startswith("all/") else r["run"], []).append(r)
    for name, rs in groups.items():
        rates = np.mean([r["rates"] for r in rs], 0)
        lines.append(f"| {name} | {len(rs)} | " + " | ".join(f"{x:.1%}" for x in rates)
                     + f" | {rates.sum():.3f} | {np.mean([r['train_min'] for r in rs]):.0f} ({rs[0]['machine'].split(',')[0]}) |")
    by = {v: {r["seed"]: np.array(r["completed"], float) for r in results if r["run"].startswith(f"all/{v}/")}
          for v in VARIANTS}
    if by["cac"] and by["baseline"]:
        length = seed_t_interval(by["cac"], by["baseline"])
        five = seed_t_interval({s: (c == 5).astype(float) for s, c in by["cac"].items()},
                               {s: (c == 5).astype(float) for s, c in by["baseline"].items()})
        lines += ["", f"cac - baseline over {length[3]} paired seeds (Student t): average length "
                  f"{length[0]:+.3f} [{length[1]:+.3f}, {length[2]:+.3f}]; all five done {fmt_interval(five)}"]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--curve", action="store_true", help=f"cac seed 0 at {CURVE_STEPS} steps, validation chains")
    ap.add_argument("--analyse-only", action="store_true", help="skip training; print the tables")
    ap.add_argument("--chains", type=int, default=100, help="chains per run")
    ap.add_argument("--episodes", type=int, default=100, help="per-task test episodes per run (the comparison)")
    ap.add_argument("--extra", default="", help="more train.py flags for every run (the recipe), one string")
    ap.add_argument("--code", default=ROOT, help="checkout that trains and evaluates (default: this one)")
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "chains"), help="run folders")
    ap.add_argument("--data", default=os.path.join(ROOT, "data"), help="demo and tokenizer caches")
    ap.add_argument("--results", default=None, help="records (default results/chains.json, or chains_curve.json)")
    args = ap.parse_args(argv)
    args.results = args.results or os.path.join(ROOT, "results", "chains_curve.json" if args.curve else "chains.json")
    args.commit = git_commit(args.code)
    results = json.load(open(args.results)) if os.path.exists(args.results) else []
    if not args.analyse_only:
        for name, flags, seed0, per_task in runs(args):
            if any(r["run"] == name and r["extra"] == args.extra for r in results):
                continue
            print(f"== {name}", flush=True)
            run_one(name, flags, seed0, per_task, args, results)
    print(analyse(results))


if __name__ == "__main__":
    main()
