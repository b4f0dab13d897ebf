"""The paper's real-robot experiment on its own robot: a UR7e, pick-and-place and stacking,
50 demonstrations a task (CAC-VLA, real-world section: CAC 64% / 52% against pi0.5's 16% / 36%,
25 trials each, one run each).

    python benchmarks/fifty_demos.py --validate       # the recipe's step budget, on validation seeds
    python benchmarks/fifty_demos.py                  # the table: 2 tasks x {cac, baseline} x inits x 5 seeds
    python benchmarks/fifty_demos.py --analyse-only   # print it from results/fifty_demos.json

Each run is `python train.py --demos 50 --steps STEPS ...` (one recipe for both variants, as
the paper fine-tunes both "with the same demonstrations ... and task-specific training
settings"), then `python eval.py` on 200 clean test episodes: Full SR for pick_place,
Stacking SR for stack, the Task Score beside both. Training seed s draws its own 50 demos
(world.tasks.training_seeds), and every cell of seed s shares them: the pairs are exact.
The run order is seed by seed, so a stopped table still pairs; a rerun skips the runs on record
and resumes an interrupted one from its checkpoint. One run at a time: two 2-thread torch
processes on 2 cores spin-wait on each other.

The headline is the seed-level t-interval of the per-seed differences (cac - baseline per task
and init; pretrained - scratch for cac), the seed count fixed in advance (SEEDS).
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
from paired import fmt_interval, seed_t_interval  # noqa: E402
from checkpoint import git_commit  # noqa: E402
from progress import machine_line  # noqa: E402
from world.tasks import TEST_SEED0, VAL_SEED0  # noqa: E402

DEMOS, SEEDS, EPISODES = 50, 5, 200
TASKS, VARIANTS, INITS = ("pick_place", "stack"), ("cac", "baseline"), ("scratch", "pretrained")
METRIC = {"stack": "Stacking SR", "pick_place": "Full SR"}
# The step budget is the recipe's one choice, made on validation seeds by the rules written in
# docs/EXPERIMENTS.md before their first results: round one's candidates; round two's, which
# runs seed 0 first and seed 1 only past a gate (GATE_POINTS over round one's best on the same
# seed-0 runs); and the budget chosen (None: not yet).
ROUND_ONE, ROUND_TWO, GATE_POINTS = (1000, 2000), (6000,), 0.10
CANDIDATE_STEPS, VAL_SEEDS, VAL_EPISODES = ROUND_ONE + ROUND_TWO, 2, 100
STEPS = 2000            # the rule's choice (docs/EXPERIMENTS.md, 2026-12-24): round one's best; 6000 missed its gate


def table_runs(steps, seeds=SEEDS, inits=INITS):
    """(name, train.py flags) of the table, seed by seed."""
    return [(f"{task}/{variant}/{init}/s{s}", ["--task", task, "--variant", variant, "--seed", str(s),
                                               "--demos", str(DEMOS), "--steps", str(steps), "--vlm-init", init])
            for s in range(seeds) for init in inits for task in TASKS for variant in VARIANTS]


def validation_runs(records=()):
    """(name, train.py flags) of the step-budget choice: round one's candidates on both tasks,
    variants and validation seeds, then round two's seed-0 runs, and their seed-1 runs only for a
    candidate that passed the gate on the records so far."""
    run = lambda n, s: [(f"steps{n}/{task}/{variant}/s{s}", ["--task", task, "--variant", variant, "--seed", str(s),
                                                            "--demos", str(DEMOS), "--steps", str(n)])
                        for task in TASKS for variant in VARIANTS]
    runs = [r for s in range(VAL_SEEDS) for n in ROUND_ONE for r in run(n, s)]
    runs += [r for n in ROUND_TWO for r in run(n, 0)]
    return runs + [r for n in ROUND_TWO if gate(records, n) for s in range(1, VAL_SEEDS) for r in run(n, s)]


def gate(records, n):
    """Round two's gate: candidate n's mean clean success over its 4 seed-0 runs beats round one's
    best mean over the same 4 seed-0 runs by GATE_POINTS. False while any of them is missing."""
    seed0 = lambda m: [r["success"] for r in records if r["steps"] == m and r["seed"] == 0]
    if any(len(seed0(m)) < len(TASKS) * len(VARIANTS) for m in (*ROUND_ONE, n)):
        return False
    return np.mean(seed0(n)) >= max(np.mean(seed0(m)) for m in ROUND_ONE) + GATE_POINTS - 1e-9


def run_one(name, flags, args, records):
    """Train (timed) and evaluate one run; append its record to `records` and save them atomically."""
    out = os.path.join(args.runs, name.replace("/", "_"))
    resumed = os.path.exists(out)     # then train_minutes covers only the resumed part
    train = [sys.executable, "train.py", *flags, "--out", out, "--data", args.data, "--eval-episodes", "0",
             *args.train_args.split()] + (["--resume"] if resumed else [])
    t0 = time.time()
    subprocess.run(train, cwd=args.code, check=True)
    minutes = (time.time() - t0) / 60
    ckpt = next(os.path.join(out, d, "ckpt.pt") for d in sorted(os.listdir(out)) if os.path.isdir(os.path.join(out, d)))
    subprocess.run([sys.executable, "eval.py", "--checkpoint", ckpt, "--episodes", str(args.episodes),
                    "--seed", str(args.seed0), "--out", out], cwd=args.code, check=True)
    with open(os.path.join(out, "eval_clean.json")) as f:
        row = json.load(f)[0]
    parts, given = name.split("/"), train[2:]
    def last(flag, default):          # the value train.py used: its last occurrence (--train-args may override)
        at = [i for i, a in enumerate(given) if a == flag]
        return given[at[-1] + 1] if at else default
    records.append({"run": name, "task": row["task"], "variant": row["variant"], "seed": int(parts[-1][1:]),
                    "init": last("--vlm-init", "scratch"), "steps": int(last("--steps", 0)),
                    "demos": int(last("--demos", 1000)), "episodes": row["episodes"],
                    "seed0": args.seed0, "success": row["success"], "task_score": row["task_score"],
                    "outcomes": [bool(o["success"]) for o in row["outcomes"]], "train_minutes": round(minutes, 2),
                    "resumed": resumed, "commit": git_commit(args.code), "train_args": args.train_args, "machine": machine_line(0.3)})
    tmp = args.results + ".tmp"
    with open(tmp, "w") as f:
        json.dump(records, f, indent=0)
    os.replace(tmp, args.results)


def outcomes(records, **match):
    """{training seed: 0/1 outcomes} of the records that match every key=value."""
    return {r["seed"]: np.array(r["outcomes"], float) for r in records if all(r[k] == v for k, v in match.items())}


def minutes(records):
    """The mean train.py minutes of the runs that trained from step 0 (a resumed run's record
    times only its remainder); '-' if every run was resumed."""
    whole = [r["train_minutes"] for r in records if not r.get("resumed")]
    return f"{np.mean(whole):.1f}" if whole else "-"


def analyse(records):
    """The table (per cell: mean success over seeds with its t-interval, Task Score, train.py
    minutes of the unresumed runs) and the paired differences at the table's step budget; returns Markdown."""
    lines = ["| task | init | variant | steps | seeds | success | task score | train.py min |",
             "|---|---|---|---|---|---|---|---|"]
    key = lambda r: (r["task"], r["init"], r["variant"], r["steps"])
    for task, init, variant, steps in sorted({key(r) for r in records}, key=lambda c: (c[0], c[1] != "scratch", c[3], c[2])):
        rs = [r for r in records if key(r) == (task, init, variant, steps)]
        per_seed = outcomes(rs)
        level = seed_t_interval(per_seed, {s: np.zeros(1) for s in per_seed})        # the mean and its t-interval
        lines.append(f"| {task} | {init} | {variant} | {steps} | {len(rs)} | {METRIC[task]} "
                     f"{fmt_interval(level).replace('+', '')} | {np.mean([r['task_score'] for r in rs]):.2f} | "
                     f"{minutes(rs)} |")
    lines += ["", "| comparison | steps | seeds | difference (t-interval over seeds) |", "|---|---|---|---|"]
    for steps in sorted({r["steps"] for r in records}):
        for task in TASKS:
            pairs = [(f"{init}: cac - baseline", dict(init=init, variant="cac"), dict(init=init, variant="baseline"))
                     for init in INITS] + [("cac: pretrained - scratch", dict(init="pretrained", variant="cac"),
                                            dict(init="scratch", variant="cac"))]
            for label, a, b in pairs:
                d = seed_t_interval(outcomes(records, task=task, steps=steps, **a),
                                    outcomes(records, task=task, steps=steps, **b))
                if d:
                    lines.append(f"| {task}, {label} | {steps} | {d[3]} | {fmt_interval(d)} |")
    return "\n".join(lines)


def summary(records):
    """README's compact table at each step budget on record: per task and init, cac and baseline
    (the mean over seeds, with the seed count), cac - baseline with its seed-level t-interval, and
    on the pretrained row cac's pretrained - scratch; -> Markdown."""
    lines = ["| task | init | steps | cac | baseline | cac - baseline (t 95%, seeds) | cac: pretrained - scratch |",
             "|---|---|---|---|---|---|---|"]
    def rate(**match):                 # the mean over seeds, with their count
        o = outcomes(records, **match)
        return f"{np.mean([v.mean() for v in o.values()]):.1%} ({len(o)})" if o else "-"

    def gap(a, b):                     # a - b, the seed-level t-interval, with the seed count
        d = seed_t_interval(outcomes(records, **a), outcomes(records, **b))
        return f"{fmt_interval(d)}, {d[3]}" if d else "-"
    for steps in sorted({r["steps"] for r in records}):
        for task in TASKS:
            for init in INITS:
                if not outcomes(records, task=task, init=init, steps=steps):
                    continue
                at = dict(task=task, steps=steps)
                lines.append(f"| {task} | {init} | {steps} | {rate(**at, init=init, variant='cac')} | "
                             f"{rate(**at, init=init, variant='baseline')} | "
                             f"{gap(dict(at, init=init, variant='cac'), dict(at, init=init, variant='baseline'))} | "
                             + (gap(dict(at, init=init, variant="cac"), dict(at, init="scratch", variant="cac"))
                                if init == "pretrained" else "") + " |")
    return "\n".join(lines)


def readme_block(val, test):
    """README's block: one line of the step budget's validation (mean clean success by budget, the
    rule's choice), then the test table (summary) once `test` has records; -> Markdown."""
    steps, means = choose_steps(val)
    seeds = lambda n: len({r["seed"] for r in val if r["steps"] == n})
    line = ("*Validation (`--validate`, results/fifty_demos_validation.json; scratch, 100 clean episodes a run from "
            "seed 5 x 10^5): mean success " + ", ".join(f"{m:.1%} at {n} steps ({seeds(n)} seed{'s' * (seeds(n) > 1)})"
                                                        for n, m in means.items())
            + (f"; the rule picks {steps}" if steps else "; the rule has not picked yet (runs still to come)")
            + "".join(f" ({n} missed its gate: +{100 * GATE_POINTS:.0f} points over round one's best on seed 0)"
                      for n in ROUND_TWO if steps and not gate(val, n)) + ".*")
    table = summary(test) + ("\n\n*Success (Full SR / Stacking SR, training seeds), 200 clean test episodes a run "
                             "from seed 10^6: `python benchmarks/fifty_demos.py` (results/fifty_demos.json; "
                             "`--analyse-only` adds the Task Score and minutes).*") if test else \
        "*The 5-seed table on test seeds is still to run.*"
    return line + "\n\n" + table


def choose_steps(records):
    """The validation rule (docs/EXPERIMENTS.md): among the candidates with all their runs (every
    task, variant and validation seed; a round-two candidate that failed its gate has only seed 0's
    and does not compete), the highest mean clean success; a tie goes to fewer steps.
    -> (steps, {steps: mean over every run on record})."""
    full = len(TASKS) * len(VARIANTS) * VAL_SEEDS
    means = {n: np.mean([r["success"] for r in records if r["steps"] == n]) for n in CANDIDATE_STEPS
             if any(r["steps"] == n for r in records)}
    complete = {n: m for n, m in means.items() if sum(r["steps"] == n for r in records) >= full}
    have = {x["run"] for x in records}
    pending = [name for name, _ in validation_runs(records) if name not in have]
    if pending:                                  # the choice is made once every run the rules ask for is in
        return None, means
    return max(complete, key=lambda n: (round(complete[n], 4), -n)), means


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--validate", action="store_true", help="the step-budget choice on validation seeds instead")
    ap.add_argument("--steps", type=int, default=STEPS, help="the table's train.py --steps (default: the validated choice)")
    ap.add_argument("--seeds", type=int, default=SEEDS, help="training seeds per cell (fixed in advance: 5)")
    ap.add_argument("--inits", nargs="+", default=list(INITS), choices=INITS, help="VLM inits (train.py --vlm-init)")
    ap.add_argument("--episodes", type=int, default=None, help=f"clean episodes per run (default {EPISODES}; "
                                                               f"--validate {VAL_EPISODES})")
    ap.add_argument("--results", default=None, help="records (default results/fifty_demos[_validation].json)")
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "fifty"), help="run folders")
    ap.add_argument("--data", default=os.path.join(ROOT, "data"), help="demo and tokenizer caches")
    ap.add_argument("--code", default=ROOT, help="the checkout whose train.py and eval.py run (its commit is recorded)")
    ap.add_argument("--train-args", default="", help="extra train.py flags for every run (a tiny config in tests)")
    ap.add_argument("--max-runs", type=int, default=None, help="stop after this many new runs (the rest next time)")
    ap.add_argument("--analyse-only", action="store_true", help="print the table from the records; train nothing")
    args = ap.parse_args(argv)
    args.results = args.results or os.path.join(ROOT, "results", "fifty_demos_validation.json" if args.validate
                                                else "fifty_demos.json")
    args.episodes = args.episodes or (VAL_EPISODES if args.validate else EPISODES)
    args.seed0 = VAL_SEED0 if args.validate else TEST_SEED0
    records = json.load(open(args.results)) if os.path.exists(args.results) else []
    if not args.analyse_only:
        if not args.validate and args.steps is None:
            raise SystemExit("no step budget chosen yet: run --validate first (or pass --steps)")
        done = 0
        while args.max_runs is None or done < args.max_runs:     # the gate can add runs as records come
            runs = validation_runs(records) if args.validate else table_runs(args.steps, args.seeds, args.inits)
            have = {r["run"] for r in records}
            todo = [(n, f) for n, f in runs if n not in have]
            if not todo:
                break
            print(f"fifty_demos: run {done + 1}, {len(todo)} to go: {todo[0][0]}", flush=True)
            run_one(*todo[0], args, records)
            done += 1
    if args.validate:
        steps, means = choose_steps(records)
        print("validation, mean clean success by --steps: " + ", ".join(f"{n}: {m:.1%}" for n, m in means.items())
              + f"; the rule picks {steps}")
    print(analyse(records))


if __name__ == "__main__":
    main()
