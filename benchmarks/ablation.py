"""The paper's ablation in the Plus setting, resumable, with paired statistics.

    python benchmarks/ablation.py                    # run what is missing, then analyse
    python benchmarks/ablation.py --analyse-only     # the tables from results/ablation.json
    python benchmarks/ablation.py --only stack/cac   # a subset (matches the run name's start)
    python benchmarks/ablation.py --max-runs 1       # one more run, then the analysis
    python benchmarks/ablation.py --compare A/eval_suite_plus.json B/eval_suite_plus.json   # B - A
    python benchmarks/ablation.py --code ../matrix   # train and evaluate a checkout of the recorded commit
    python benchmarks/ablation.py --decisive --code ../pin --runs runs/decisive   # the 8-seed comparison, at 0e565cc
    python benchmarks/ablation.py --analyse-only --commit 5cb0408                 # the matrix's count and chart
    python benchmarks/ablation.py --stage-one --code ../pin1 --runs runs/stage_one   # pretrained/ against scratch

Every run trains `python train.py --setting plus ...` into runs/<name>/ and evaluates it with
`python eval.py --suite plus` on the held-out test seeds; the zero-shot rows train on clean
scenes. Each finished run adds one record per (run, condition) to results/ablation.json (the
per-episode outcomes and the commit included), and a run with records is skipped next time,
so the matrix can go on over days. One run at a time: two 2-thread torch processes on 2 cores
slow each other down.

The analysis (its statistics in benchmarks/paired.py) pairs everything it can: a training seed
gives the same demos and tokenizer to every variant, and every condition runs the same episode
seeds. The headline of cac - other is the mean of the per-seed differences with a Student-t
interval over the training seeds; beside it, a bootstrap over training seeds and episodes, both
resampled jointly for the two variants. The number of seeds is fixed before the first result
(the matrix: 3 per stack variant, 2 for the setting and H_l rows; pick_place's seeds 3-4 were
added because its interval straddled zero, which the protocol no longer allows).
"""
import argparse
import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from checkpoint import git_commit as commit  # noqa: E402
from eval import DIMENSIONS, SUITE  # noqa: E402
from progress import machine_line  # noqa: E402
from paired import fmt_interval, paired_difference, seed_outcomes, seed_t_interval, suite_averages, table  # noqa: E402


def matrix(seeds=3, extra_seeds=5):
    """(name, train.py flags) for every run the issue asks for."""
    runs = []
    for variant in ("cac", "no_gate", "no_latent", "baseline"):
        for s in range(extra_seeds if variant in ("cac", "baseline") else seeds):
            runs.append((f"stack/{variant}/plus/s{s}", ["--task", "stack", "--variant", variant, "--seed", str(s),
                                                         "--setting", "plus"], s < seeds))
    for variant in ("cac", "baseline"):
        for s in range(extra_seeds):
            runs.append((f"pick_place/{variant}/plus/s{s}", ["--task", "pick_place", "--variant", variant,
                                                              "--seed", str(s), "--setting", "plus"], s < seeds))
        for s in range(seeds):
            runs.append((f"stack/{variant}/pure/s{s}", ["--task", "stack", "--variant", variant, "--seed", str(s),
                                                        "--setting", "plus", "--no-summary-adaln"], s < 2))
            runs.append((f"stack/{variant}/zero-shot/s{s}", ["--task", "stack", "--variant", variant,
                                                             "--seed", str(s), "--setting", "clean"], s < 2))
    for h in (20, 30):
        for s in range(2):
            runs.append((f"stack/cac/hl{h}/s{s}", ["--task", "stack", "--variant", "cac", "--seed", str(s),
                                                   "--setting", "plus", "--latent-horizon", str(h)], True))
    # Seed by seed, so that a matrix stopped half way still pairs every variant it reached:
    # the four stack variants first (the paper's main table), then the other rows.
    core = lambda name: name.startswith("stack/") and "/plus/" in name
    return sorted(runs, key=lambda r: (not core(r[0]), int(r[0].rsplit("/s", 1)[1])))


# The robust-latent levers (train.py flags), each a "setting" of its own, chosen on validation
# seeds against the plain plus run ("plus", the recipe as train.py defaults it: with the
# consistency loss for the variants with latent queries) of the same seed; "no-consistency" is
# that loss taken out. A lever on what every variant reads (the perturbed share of the data)
# runs for the baseline too. The levers their rule rejected left train.py; their records stay in
# results/ (benchmarks/lever_table.py), and commit 0e565cc runs each of them.
LEVERS = {"plus": [], "no-consistency": ["--consistency", "0"], "p0.2": ["--plus-p", "0.2"],
          "pretrained": ["--vlm-init", "pretrained"],        # stage one (pretrain.py): pretrained against scratch
          # stage one with one term left out: `python pretrain.py --invariance 0 --out runs/pre/no_invariance`
          # (or --answer 0) in the --code checkout first; without grounding (--ground 0 --mix-from 0) the
          # stage diverges to NaN and gives no VLM to fine-tune (docs/EXPERIMENTS.md, 2026-12-24)
          **{f"pre_no_{t}": ["--vlm-init", f"runs/pre/no_{t}"] for t in ("invariance", "answer")},
          # the warm-start control: `python benchmarks/shrink_perturb.py pretrained runs/pre/shrink_perturb`
          "pre_shrink_perturb": ["--vlm-init", "runs/pre/shrink_perturb"]}
# Rejected on their first seed and gone from the code (results/levers.json): "pre_global_norm" (a
# LayerNorm on the VLM's global token, pretrain.py --global-norm at bda856e, which runs it) and
# "pre_clutter" (a corpus of distractors of random size and colour, pretrain.py --clutter 0.8 at fd8f2f2) and
# "pre_lr0.1" (the parts --vlm-init loads at 0.1 of the LR, train.py --vlm-lr-scale 0.1 at e354b7d).


SHARED = ("plus", "p0.2")     # levers on what every variant reads: the baseline gets them too


def levers(task, seeds=2):
    """(name, train.py flags, required) for the lever runs on one task, seed by seed."""
    runs = []
    for s in range(seeds):
        for lever, flags in LEVERS.items():
            for variant in ("cac", "baseline") if lever in SHARED else ("cac",):
                runs.append((f"{task}/{variant}/{lever}/s{s}", ["--task", task, "--variant", variant, "--seed", str(s),
                                                                 "--setting", "plus", *flags], True))
    return runs


def decisive(seeds=8, other_seeds=5):
    """(name, train.py flags, required) of the robust-latent issue's comparison, run on one
    recorded commit with its defaults: stack and pick_place x {cac, baseline} on 8 training
    seeds, stack {no_gate, no_latent} on 5; seed by seed, so a stopped comparison still pairs."""
    runs = []
    for s in range(seeds):
        for task, variant in [(t, v) for t in ("stack", "pick_place") for v in ("cac", "baseline")] + \
                [("stack", v) for v in ("no_gate", "no_latent") if s < other_seeds]:
            runs.append((f"{task}/{variant}/plus/s{s}", ["--task", task, "--variant", variant, "--seed", str(s),
                                                          "--setting", "plus"], True))
    return runs


def stage_one(seeds=8, scratch_seeds=5):
    """(name, train.py flags, required) of the pretraining issue's comparison, on one recorded
    commit: per task cac and baseline from `pretrained/` on 8 training seeds, and cac from scratch
    on 5 (what the stage buys); seed by seed, so that a stopped comparison still pairs."""
    cells = [("cac", "pretrained"), ("baseline", "pretrained"), ("cac", "plus")]
    return [(f"{task}/{variant}/{kind}/s{s}", ["--task", task, "--variant", variant, "--seed", str(s), "--setting",
                                                "plus", *LEVERS[kind]], True)
            for s in range(seeds) for task in ("stack", "pick_place") for variant, kind in cells
            if kind != "plus" or s < scratch_seeds]


def run_one(name, flags, args, results):
    """Train and evaluate one run; append its records to `results` (saved atomically)."""
    out = os.path.join(args.runs, name.replace("/", "_"))
    trained_at = checkpoint_commits(out)
    if trained_at - {args.commit}:        # resuming another commit's run would mix two codes in one record
        raise SystemExit(f"{out} holds a checkpoint of commit {', '.join(sorted(trained_at))}, not {args.commit}: "
                         "give this commit's study its own --runs folder")
    train = [sys.executable, "train.py", *flags, "--out", out, "--data", args.data, "--eval-episodes", "0",
             *args.train_args.split()]
    if os.path.exists(out):
        train.append("--resume")                 # an interrupted run continues from its checkpoint
    subprocess.run(train, cwd=args.code, check=True)
    ckpt = next(os.path.join(out, d, "ckpt.pt") for d in sorted(os.listdir(out)) if os.path.isdir(os.path.join(out, d)))
    subprocess.run([sys.executable, "eval.py", "--suite", "plus", "--checkpoint", ckpt, "--episodes",
                    str(args.episodes), "--seed", str(args.seed0), "--out", out], cwd=args.code, check=True)
    rec = json.load(open(os.path.join(out, "eval_suite_plus.json")))[0]
    task, variant, kind, seed = name.split("/")
    machine = machine_line(0.3)                    # the matrix spans days and machines: say which
    for cond, c in rec["conditions"].items():
        results.append({"run": name, "task": task, "variant": variant, "kind": kind, "seed": int(seed[1:]),
                        "init": flags[flags.index("--vlm-init") + 1] if "--vlm-init" in flags else "scratch",
                        "condition": cond, "episodes": c["episodes"], "successes": round(c["success"] * c["episodes"]),
                        "outcomes": c["outcomes"], "commit": args.commit, "checkpoint": os.path.relpath(ckpt, args.runs),
                        "train_args": args.train_args, "machine": machine})
    tmp = args.results + ".tmp"
    with open(tmp, "w") as f:
        json.dump(results, f)
    os.replace(tmp, args.results)


def checkpoint_commits(out):
    """The commits that trained the checkpoints in run folder `out` (empty if none)."""
    import torch
    paths = [os.path.join(out, d, "ckpt.pt") for d in (os.listdir(out) if os.path.isdir(out) else [])]
    return {torch.load(p, map_location="cpu", weights_only=True).get("commit", "?") for p in paths if os.path.exists(p)}


def compare(path_a, path_b):
    """Two eval.py --suite plus files (one checkpoint each: out/eval_suite_plus.json or the record
    saved beside the checkpoint): B - A per condition, paired over the episode seeds both ran,
    with a bootstrap interval over episodes. Returns the Markdown."""
    def outcomes(path):
        rec = json.load(open(path))
        conds = (rec[0] if isinstance(rec, list) else rec)["conditions"]
        return {c: {o["seed"]: float(o["success"]) for o in v["outcomes"]} for c, v in conds.items()}
    a, b = outcomes(path_a), outcomes(path_b)
    lines = [f"A = {path_a}", f"B = {path_b}", "", "| condition | A | B | B - A (95% CI) |", "|---|---|---|---|"]
    pairs = {}
    for c in [c for c in a if c in b]:
        seeds = sorted(set(a[c]) & set(b[c]))
        pairs[c] = (np.array([a[c][s] for s in seeds]), np.array([b[c][s] for s in seeds]))
    if all(d in pairs for d in DIMENSIONS):           # the paper's Avg.: the seven dimensions' episodes pooled
        pairs["Avg."] = tuple(np.concatenate([pairs[d][i] for d in DIMENSIONS]) for i in (0, 1))
    for c, (x, y) in pairs.items():
        mean, lo, hi, _ = paired_difference({0: y}, {0: x})
        lines.append(f"| {c} | {x.mean():.0%} | {y.mean():.0%} | {mean:+.1%} [{lo:+.1%}, {hi:+.1%}] |")
    return "\n".join(lines)


def setting_effects(per, rows):
    """What a setting changes, paired over the seeds both ran: each variant's row of another
    setting (paper-pure: no summary in adaLN; zero-shot; H_l; a lever) minus its plus row, and whether cac - baseline moves
    with the setting ((cac - baseline) in it, minus the same in plus): does the summary path
    hide what the latent path adds? Returns Markdown lines."""
    lines = ["", "| task | difference | condition | seeds | difference [seed-level t 95%] | bootstrap 95% |",
             "|---|---|---|---|---|---|"]
    for task, variant, kind in rows:
        plus = (task, variant, "plus")
        if kind == "plus" or plus not in rows:
            continue
        pairs = [(f"{variant}: {kind} - plus", (task, variant, kind), plus, None)]
        base = {k: (task, "baseline", k) for k in (kind, "plus")}
        if variant == "cac" and all(b in rows for b in base.values()):
            pairs.append((f"cac - baseline: {kind} - plus", (task, variant, kind), plus, base))
        for label, a, b, sub in pairs:
            for c in ("Avg.", "Clean"):
                x, y = seed_outcomes(per, a, c), seed_outcomes(per, b, c)
                if sub:                                         # the interaction: subtract baseline in each setting
                    xb, yb = seed_outcomes(per, sub[kind], c), seed_outcomes(per, sub["plus"], c)
                    x = {s: x[s] - xb[s] for s in set(x) & set(xb)}
                    y = {s: y[s] - yb[s] for s in set(y) & set(yb)}
                res, boot = seed_t_interval(x, y), paired_difference(x, y)
                if res:
                    lines.append(f"| {task} | {label} | {c} | {res[3]} | {fmt_interval(res)} | "
                                 f"[{boot[1]:+.1%}, {boot[2]:+.1%}] |")
    return lines if len(lines) > 3 else []


def reference(key):
    """The cac row that (task, variant, kind) is compared with: the same setting (a baseline from the
    pretrained VLM against cac from it); H_l rows against H_l = 10."""
    return key[0], "cac", key[2] if key[2] in ("pure", "zero-shot", "pretrained") else "plus"


def analyse(records):
    """Per (task, variant, kind): mean and spread over training seeds per condition; then cac
    against every other row of the same task, paired. Returns the Markdown."""
    conds = list(SUITE)                                       # Clean, the seven dimensions, the extra rows
    per = {c: table(records, c) for c in conds}
    rows = sorted({k for t in per.values() for k in t})
    commits = sorted({r.get("commit", "?") for r in records})       # the matrix should come from one commit
    lines = [f"records: {len(records)}, from commit(s) {', '.join(commits)}; each cell: the mean over training seeds "
             "+- their standard deviation", "",
             "| task | variant | setting | seeds | " + " | ".join(conds[:8]) + " | Avg. | " + " | ".join(conds[8:]) + " |",
             "|---" * (len(conds) + 5) + "|"]
    for key in rows:
        seed_means = {c: [v.mean() for v in per[c].get(key, {}).values()] for c in conds}
        cell = lambda c: (f"{np.mean(seed_means[c]):.0%} +-{np.std(seed_means[c]):.0%}" if seed_means[c] else "-")
        avg = suite_averages(per, key)
        avg_cell = f"{np.mean(avg):.1%} +-{np.std(avg):.1%}" if avg else "-"
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {len(seed_means['Clean'])} | "
                     + " | ".join(cell(c) for c in conds[:8]) + f" | {avg_cell} | "
                     + " | ".join(cell(c) for c in conds[8:]) + " |")
    lines += ["", "cac minus each other row, paired by training seed: the headline is the seed-level t-interval "
              "(95%), the bootstrap over training seeds and episodes beside it (too narrow with 2-3 seeds).", "",
              "| task | cac vs | setting | condition | seeds | difference [seed-level t 95%] | bootstrap 95% | verdict |",
              "|---|---|---|---|---|---|---|---|"]
    for key in rows:
        task, variant, kind = key
        ref = reference(key)
        if key == ref or ref not in rows:
            continue
        for c in ("Avg.", "Clean"):
            a, b = seed_outcomes(per, ref, c), seed_outcomes(per, key, c)
            res, boot = seed_t_interval(a, b), paired_difference(a, b)
            if res is None:
                continue
            lo, hi, n = res[1], res[2], res[3]
            verdict = (f"{n} training seed(s): too few for a verdict" if n < 3 else   # 2 seeds: 1 degree of freedom
                       "cac better" if lo > 0 else "cac worse" if hi < 0 else "inside the noise")
            lines.append(f"| {task} | {variant} | {kind} | {c} | {n} | {fmt_interval(res)} | "
                         f"[{boot[1]:+.1%}, {boot[2]:+.1%}] | {verdict} |")
    # Where the difference lies: the seed-level t-interval per dimension (** where it misses 0).
    lines += ["", "| task | cac vs | setting | seeds | " + " | ".join(DIMENSIONS) + " |", "|---" * (4 + len(DIMENSIONS)) + "|"]
    for key in rows:
        ref = reference(key)
        if key == ref or ref not in rows:
            continue
        res = [seed_t_interval(seed_outcomes(per, ref, d), seed_outcomes(per, key, d)) for d in DIMENSIONS]
        if any(r is None for r in res):
            continue
        cells = [f"{'**' * (lo > 0 or hi < 0)}{fmt_interval((m, lo, hi), 0)}{'**' * (lo > 0 or hi < 0)}"
                 for m, lo, hi, _ in res]
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {res[0][3]} | " + " | ".join(cells) + " |")
    return "\n".join(lines + setting_effects(per, rows) + ["", failures(records)])


def failures(records):
    """Where the perturbed episodes fail, per (task, variant, kind), the seven dimensions pooled
    over every seed: before the named block was ever lifted (task score 0) or after (0.5:
    lifted, never placed). Returns the Markdown."""
    out = {}
    for r in (r for r in records if r["condition"] in DIMENSIONS):
        acc = out.setdefault((r["task"], r["variant"], r["kind"]), [0, 0, 0])
        for o in r["outcomes"]:
            acc[0] += 1
            acc[1] += (not o["success"]) and o["task_score"] == 0.0
            acc[2] += (not o["success"]) and o["task_score"] == 0.5
    lines = ["| task | variant | setting | episodes (7 dimensions) | failed before lifting the block | "
             "failed after lifting it |", "|---|---|---|---|---|---|"]
    lines += [f"| {k[0]} | {k[1]} | {k[2]} | {n} | {before / n:.1%} | {after / n:.1%} |"
              for k, (n, before, after) in sorted(out.items())]
    return "\n".join(lines)


def mean_interval(outcomes, boots=1000):
    """The mean success of {training seed: outcomes} and its 95% interval, resampling training
    seeds and episodes as paired_difference does (here against nothing)."""
    return paired_difference(outcomes, {s: np.zeros_like(v) for s, v in outcomes.items()}, boots)


def plot(records, path):
    """Per-dimension success with 95% intervals (over training seeds and episodes), one panel
    per task and group: the plus-trained variants (the paper's table, H_l rows included), then
    cac and baseline across the settings. Colour: variant; hatching: setting."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    conds = list(SUITE)
    ticks = conds[:8] + ["Avg."] + conds[8:]
    per = {c: table(records, c) for c in conds}
    keys = sorted({k for c in conds for k in per[c]})
    per["Avg."] = {key: seed_outcomes(per, key, "Avg.") for key in keys}
    variants, hatch = ("cac", "no_gate", "no_latent", "baseline"), {"plus": "", "pure": "//", "zero-shot": "..",
                                                                      "hl20": "\\\\", "hl30": "xx"}
    colour = {v: f"C{i}" for i, v in enumerate(variants)}
    keys.sort(key=lambda k: (k[0], variants.index(k[1]) if k[1] in variants else 9, list(hatch).index(k[2])
                             if k[2] in hatch else 9))
    panels = []
    for task in sorted({k[0] for k in keys}):
        panels.append((f"{task}, plus-trained", [k for k in keys if k[0] == task and (k[2] == "plus" or "hl" in k[2])]))
        other = [k for k in keys if k[0] == task and k[1] in ("cac", "baseline") and k[2] in ("plus", "pure", "zero-shot")]
        if any(k[2] != "plus" for k in other):
            panels.append((f"{task}, by setting", other))
    panels = [(title, rows) for title, rows in panels if rows]     # a lever study may lack a task's plus row yet
    if not panels:
        return
    fig, axes = plt.subplots(len(panels), 1, figsize=(11, 3.2 * len(panels)), squeeze=False)
    for ax, (title, rows) in zip(axes[:, 0], panels):
        width = 0.8 / len(rows)
        for i, key in enumerate(rows):
            stats = [mean_interval(per[c].get(key, {})) or (np.nan,) * 4 for c in ticks]
            mean = np.array([m for m, *_ in stats])
            err = np.clip([[m - lo, hi - m] for m, lo, hi, _ in stats], 0, None).T          # float round-off
            n = len(per["Clean"].get(key, {}))
            ax.bar(np.arange(len(ticks)) + i * width, mean, width, yerr=err, capsize=2, color=colour.get(key[1], "C7"),
                   hatch=hatch.get(key[2], ""), edgecolor="white", label=f"{key[1]} ({key[2]}, {n} seed{'s' * (n > 1)})")
        ax.set_xticks(np.arange(len(ticks)) + 0.4 - width / 2, ticks, fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, ncol=min(len(rows), 5), loc="upper center", bbox_to_anchor=(0.5, -0.1))  # bars reach 1
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    print(f"wrote {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", default=None, help="records (JSON; default results/ablation.json, or levers.json)")
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs"), help="run folders (checkpoints, suite JSON)")
    ap.add_argument("--data", default=os.path.join(ROOT, "data"), help="demo and tokenizer caches")
    ap.add_argument("--episodes", type=int, default=100, help="held-out episodes per condition")
    ap.add_argument("--seed0", type=int, default=None,
                    help="first episode seed (default: the test seeds, 10^6; with --levers the validation seeds, 5*10^5)")
    ap.add_argument("--only", default="", help="run only the runs whose name starts with this")
    ap.add_argument("--max-runs", type=int, default=None, help="stop after this many new runs (the rest next time)")
    ap.add_argument("--extra", action="store_true",
                    help="also the fourth and fifth training seeds (s3, s4) of cac/baseline on both tasks (when intervals straddle 0)")
    ap.add_argument("--code", default=ROOT,
                    help="the checkout whose train.py and eval.py run, and whose commit the records name (the matrix's "
                         "recorded commit, e.g. a `git worktree` of it); this script's matrix and analysis drive it")
    ap.add_argument("--train-args", default="", help="extra train.py flags for every run (e.g. a tiny config in tests)")
    ap.add_argument("--levers", default=None, choices=("stack", "pick_place"),
                    help="the robust-latent levers on TASK instead of the matrix (LEVERS, 2 training seeds)")
    ap.add_argument("--decisive", action="store_true",
                    help="the robust-latent comparison instead of the matrix: 8 seeds of cac and baseline per task, "
                         "5 of stack no_gate and no_latent, at the --code checkout's commit")
    ap.add_argument("--stage-one", action="store_true",
                    help="the pretraining comparison instead of the matrix: 8 seeds of cac and baseline from "
                         "pretrained/ per task, 5 of cac from scratch, at the --code checkout's commit")
    ap.add_argument("--analyse-only", action="store_true", help="skip training; print the analysis")
    ap.add_argument("--commit", dest="basis", default=None,
                    help="the recorded commit whose runs the count and the chart speak for (default: the --code "
                         "checkout's, or the only one on record), e.g. 5cb0408 for the matrix")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"),
                    help="two eval_suite_plus.json files: print B - A per condition, paired; nothing else runs")
    args = ap.parse_args(argv)
    if args.results is None:
        args.results = os.path.join(ROOT, "results", "levers.json" if args.levers else "ablation.json")
    if args.seed0 is None:
        args.seed0 = 5 * 10**5 if args.levers else 10**6          # levers: chosen on validation seeds
    if args.compare:
        print(compare(*args.compare))
        return
    args.code, args.runs, args.data = (os.path.abspath(p) for p in (args.code, args.runs, args.data))  # train runs in code
    args.commit = commit(args.code)
    results = json.load(open(args.results)) if os.path.exists(args.results) else []
    runs = (levers(args.levers) if args.levers else decisive() if args.decisive else stage_one() if args.stage_one
            else matrix())
    done = {r["run"] for r in results if r.get("commit") == args.commit}      # a run is done at this commit
    if not args.analyse_only:
        todo = [(name, flags) for name, flags, required in runs
                if name not in done and name.startswith(args.only) and (required or args.extra)]
        for name, flags in todo[:args.max_runs]:
            print(f"ablation: {name} ({len(done)} runs done)", flush=True)
            run_one(name, flags, args, results)
            done.add(name)
            write_report(args, results, runs, quiet=True)      # a study stopped half way still has its tables
    write_report(args, results, runs)


def write_report(args, results, runs, quiet=False):
    """The analysis per commit (printed unless quiet), results/<name>.md and the chart of the
    commit the count speaks for: this checkout's, or the one commit on record."""
    commits = sorted({r.get("commit") for r in results}, key=lambda c: (c != args.commit, str(c)))   # this checkout first
    basis = args.basis or (commits[0] if commits and (commits[0] == args.commit or len(commits) == 1)
                           else args.commit)
    done = {r["run"] for r in results if r.get("commit") == basis}
    required = [name for name, _, req in runs if req]
    left = [name for name in required if name not in done]
    report = "\n\n".join((f"## records of commit {c}\n\n" if len(commits) > 1 else "")
                         + analyse([r for r in results if r.get("commit") == c]) for c in commits)
    study = ("lever study" if args.levers else "comparison" if args.decisive else "stage-one comparison"
             if args.stage_one else "matrix")
    report += (f"\n\nruns: {len(required) - len(left)} of the {len(required)} the {study} requires (commit {basis}); "
               f"next: {', '.join(left[:4]) or 'none'}{' ...' * (len(left) > 4)}")
    if not quiet:
        print(report)
    with open(os.path.splitext(args.results)[0] + ".md", "w") as f:
        f.write(report + "\n")
    if any(r.get("commit") == basis for r in results):      # one chart per commit: a new study keeps the old one's
        plot([r for r in results if r.get("commit") == basis], f"{os.path.splitext(args.results)[0]}_dimensions_{basis}.png")


if __name__ == "__main__":
    main()
