"""One policy for every subtask, measured on chains of five (CALVIN's protocol), resumable.

    python benchmarks/chains_study.py --curve               # choose: chains by training steps (validation seeds)
    python benchmarks/chains_study.py --steps N              # the comparison: cac and baseline, 5 seeds each
    python benchmarks/chains_study.py --analyse-only         # the tables from results/chains.json

Every run trains `python train.py --task all --variant V --seed S [--steps N] <--extra>` into
--runs/<name>/ and runs `python eval.py --chains --chains-n` on its seeds (test seeds from 10^6
for the comparison, validation seeds from 5 * 10^5 for the curve), then
`python eval.py --episodes` on each task's own test episodes (the comparison only). Each
finished run adds one record to --results and is skipped next time at the same commit; a run
of another commit (an older shape, say) neither counts as done nor pairs with this one. Runs
train in --runs/<commit>/, so an old run's checkpoint is never resumed at a new commit. For a
study that spans days, pin one commit: `git worktree add ../pin C`, then `--code ../pin`.
One run at a time.

The comparison follows the statistics protocol: the training seed is the unit, cac and
baseline share each seed's demos, tokenizer and chain seeds, and the headline is the mean of
the per-seed differences with a Student-t interval, for the average length and for the rate
of finishing all five. Five seeds per variant, fixed before the first result.
"""
import argparse
import hashlib
import json
import os
import re
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from paired import fmt_interval, seed_t_interval  # noqa: E402
from checkpoint import git_commit  # noqa: E402
from progress import machine_line  # noqa: E402

# The curve's budgets at today's shape (a step costs ~0.4 of the old shape's, whose 6000 steps reached
# 2.17); the rule below picked 12000 from it at 0e565cc (docs/EXPERIMENTS.md), the comparison's default.
SEEDS, VARIANTS, STEPS, CURVE_STEPS = 5, ("cac", "baseline"), 12000, (4000, 8000, 12000)


def runs(args):
    """(name, train.py flags, chain seed0, also per-task episodes) in the order they run. The
    curve's longest run is the comparison's cac seed 0 (one training, two evaluations)."""
    flags = lambda v, s, n: ["--variant", v, "--seed", str(s), "--steps", str(n)]
    if args.curve:
        return [(f"curve/cac/steps{n}", flags("cac", 0, n), 5 * 10**5, False) for n in CURVE_STEPS]
    return [(f"all/{v}/s{s}", flags(v, s, args.steps), 10**6, True) for s in range(SEEDS) for v in VARIANTS]


def run_one(name, flags, seed0, per_task, args, results):
    recipe = "_" + hashlib.sha1(args.extra.encode()).hexdigest()[:6] if args.extra else ""
    out = os.path.join(args.runs, args.commit, f"{flags[1]}_s{flags[3]}_steps{flags[5]}{recipe}")
    train = [sys.executable, "train.py", "--task", "all", *flags, "--out", out, "--data", args.data,
             "--eval-episodes", "0", *args.extra.split()] + (["--resume"] if os.path.exists(out) else [])
    log = os.path.join(out, "train.log")
    if not (os.path.exists(log) and re.search(r"^trained \d+ steps", open(log).read(), flags=re.M)):
        os.makedirs(out, exist_ok=True)
        with open(log, "a") as f:                   # a resumed run appends; its minutes are its last part's
            subprocess.run(train, cwd=args.code, check=True, stdout=f, stderr=subprocess.STDOUT)
    text, phases = open(log).read(), {}            # minutes as train.py timed them (none where cached)
    for phase, pattern, unit in (("demos", r"^demos: .* in (\d+)s", 60), ("oat", r"^oat: \d+ steps in (\d+)s", 60),
                                 ("policy", r"^trained \d+ steps in ([\d.]+) min", 1)):
        found = re.findall(pattern, text, flags=re.M)
        phases[phase] = float(found[-1]) / unit if found else None
    ckpt = os.path.join(out, f"all_{flags[1]}", "ckpt.pt")
    subprocess.run([sys.executable, "eval.py", "--checkpoint", ckpt, "--chains", str(args.chains), "--seed", str(seed0),
                    "--out", out], cwd=args.code, check=True)
    rec = json.load(open(os.path.join(os.path.dirname(ckpt), f"eval_chains_seed{seed0}.json")))
    tasks = {}
    if per_task:
        subprocess.run([sys.executable, "eval.py", "--checkpoint", ckpt, "--episodes", str(args.episodes),
                        "--out", out], cwd=args.code, check=True)
        tasks = {r["task"]: {"success": r["success"], "ci95": r["ci95"], "episodes": r["episodes"]}
                 for r in json.load(open(os.path.join(out, "eval_clean.json")))}
    results.append({"run": name, "variant": flags[1], "seed": int(flags[3]), "flags": flags, "extra": args.extra,
                    "seed0": seed0, "rates": rec["rates"], "avg_len": rec["avg_len"], "by_kind": rec["by_kind"],
                    "failures": rec.get("failures"),            # each stop's cause by kind (world.tasks.failure)
                    "completed": [r["completed"] for r in sorted(rec["records"], key=lambda r: r["seed"])],
                    "tasks": tasks, "phases_min": phases, "commit": args.commit, "machine": machine_line(0.3)})
    tmp = args.results + ".tmp"
    with open(tmp, "w") as f:
        json.dump(results, f, indent=1)
    os.replace(tmp, args.results)


def analyse(results):
    """The chain table per variant (mean over seeds) and the paired cac - baseline intervals."""
    lines = ["| runs | seeds | 1 | 2 | 3 | 4 | 5 | Avg. Len. | policy minutes |", "|---|---|---|---|---|---|---|---|---|"]
    groups = {}
    for r in results:
        groups.setdefault(r["run"].rsplit("/s", 1)[0] if r["run"].startswith("all/") else r["run"], []).append(r)
    for name, rs in groups.items():
        rates = np.mean([r["rates"] for r in rs], 0)
        lines.append(f"| {name} | {len(rs)} | " + " | ".join(f"{x:.1%}" for x in rates)
                     + f" | {rates.sum():.3f} | {np.mean([r['phases_min']['policy'] for r in rs]):.0f} ({rs[0]['machine'].split(',')[0]}) |")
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
    ap.add_argument("--max-runs", type=int, default=None, help="stop after this many new runs (the rest next time)")
    ap.add_argument("--steps", type=int, default=STEPS, help="policy steps of every comparison run (from the curve)")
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
        todo = [r for r in runs(args) if not any(x["run"] == r[0] and x["flags"] == r[1] and x["extra"] == args.extra
                                                 and x.get("commit") == args.commit for x in results)]
        for name, flags, seed0, per_task in todo[:args.max_runs]:
            print(f"== {name} at {args.commit}", flush=True)
            run_one(name, flags, seed0, per_task, args, results)
    print(report(results))


def report(results):
    """analyse() per commit and recipe: records of different commits, --extra or --steps never pair."""
    groups = {}
    for r in results:
        steps = r["flags"][5] if r["run"].startswith("all/") else "curve"
        groups.setdefault((r.get("commit", "?"), r.get("extra", ""), steps), []).append(r)
    return "\n\n".join(f"## commit {c}" + (f", extra `{e}`" if e else "") + (f", {n} steps" if n != "curve" else
                                                                                ", the curve") + f"\n\n{analyse(rs)}"
                       + (f"\n\n{budget_rule(rs)}" if n == "curve" else "") for (c, e, n), rs in groups.items())


def budget_rule(curve):
    """The plan's rule, fixed before the first run: the comparison trains for the fewest of the
    curve's steps whose average length on the validation chains is within 0.2 of the best."""
    length = {int(r["flags"][5]): sum(r["rates"]) for r in curve}
    if not set(CURVE_STEPS) <= set(length):          # an unfinished curve, or an older plan's steps
        return f"budget: waiting for the curve's {sorted(set(CURVE_STEPS) - set(length))} steps"
    best = max(length.values())
    n = min(s for s, v in length.items() if v >= best - 0.2)
    return (f"budget by the plan's rule (fewest steps within 0.2 of the best {best:.3f}): {n} steps; "
            f"`python benchmarks/chains_study.py --steps {n}`")


if __name__ == "__main__":
    main()
