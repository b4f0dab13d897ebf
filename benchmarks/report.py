"""Render the result tables of README (and of docs/EXPERIMENTS.md) from results/*.json, so that no figure there is typed by hand.

    python benchmarks/report.py           # rewrite every block between its markers in README.md and docs/EXPERIMENTS.md
    python benchmarks/report.py --check   # exit 1 if either differs from the rendering (a test runs this)

A block sits between `<!-- report:NAME -->` and `<!-- /report:NAME -->`; NAME is a key of
BLOCKS below. Each block names the results file and the command behind it.
"""
import argparse
import json
import os
import re
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
from ablation import decisive, reference, stage_one  # noqa: E402
from paired import fmt_interval, paired_difference, seed_outcomes, seed_t_interval, suite_averages, table  # noqa: E402
from eval import DIMENSIONS, SUITE  # noqa: E402

README = os.path.join(ROOT, "README.md")
METRIC = {"stack": "Stacking SR", "pick_place": "Full SR"}


def load(name):
    with open(os.path.join(ROOT, "results", name)) as f:
        return json.load(f)


# The commit of each task's default run: pick_place's default changed after f763f09 (its
# consistency weight), stack's did not.
DEFAULT_AT = {"stack": "f763f09", "pick_place": "faaafff"}


def clean_table():
    """Today's default from nothing, each task's run at DEFAULT_AT on 200 held-out test episodes
    (results/pipeline.json; the newest record of that commit and task)."""
    records = load("pipeline.json")
    lines = ["| task | variant | trained at | train.py from nothing | test episodes | success (95% Wilson CI) |",
             "|---|---|---|---|---|---|"]
    for task in sorted(DEFAULT_AT):
        r = [r for r in records if r["commit"] == DEFAULT_AT[task] and r["task"] == task][-1]
        k = round(r["success"] * r["episodes"])
        lines.append(f"| {task} | cac | {r['commit']} | {r['train_min']:.1f} min ({r['machine'].split(',')[0]}) | "
                     f"{r['episodes']} | {METRIC[task]} {r['success']:.1%} [{r['ci95'][0]:.1%}, {r['ci95'][1]:.1%}] "
                     f"({k}/{r['episodes']}) |")
    return "\n".join(lines) + ("\n\n*`python benchmarks/pipeline.py --revs HEAD --tasks stack pick_place` (results/"
                               "pipeline.json): a clean checkout, `python train.py --task T --eval-episodes 0`, then "
                               "`python eval.py --episodes 200` on the test seeds.*")


MATRIX_COMMIT = "5cb0408"      # the ablation matrix of the previous default shape
DECISIVE_COMMIT = "0e565cc"    # the eight-seed comparison at today's recipe (ablation.py --decisive)


def matrix(commit=MATRIX_COMMIT):
    records = [r for r in load("ablation.json") if r["commit"] == commit]
    per = {c: table(records, c) for c in SUITE}
    return per, sorted({k for t in per.values() for k in t})


def planned_seeds(runs=decisive, parts=2):
    """{cell: seeds} that a comparison (its plan, e.g. ablation.decisive) fixed before its first
    result; a cell is the first `parts` of a run's name (task, variant[, kind])."""
    out = {}
    for name, _, _ in runs():
        cell = tuple(name.split("/")[:parts])
        out[cell] = out.get(cell, 0) + 1
    return out


def plus_table(commit=MATRIX_COMMIT, variants=("cac", "baseline")):
    """`variants`, plus-trained, at `commit`: the mean over training seeds (results/ablation.json)."""
    per, rows = matrix(commit)
    cols = ["Clean", *DIMENSIONS]
    planned = planned_seeds() if commit == DECISIVE_COMMIT else {}
    lines = ["| task | variant | seeds | " + " | ".join(cols) + " | Avg. |", "|---" * (len(cols) + 4) + "|"]
    for key in rows:
        if key[1] not in variants or key[2] != "plus" or not seed_outcomes(per, key, "Avg."):
            continue
        cell = lambda c: f"{np.mean([v.mean() for v in per[c][key].values()]):.0%}"
        avg = np.mean([v.mean() for v in seed_outcomes(per, key, "Avg.").values()])
        n = len(per["Clean"][key])
        seeds = f"{n} of {planned[key[:2]]}" if planned.get(key[:2], n) != n else f"{n}"
        lines.append(f"| {key[0]} | {key[1]} | {seeds} | " + " | ".join(cell(c) for c in cols) + f" | **{avg:.1%}** |")
    return "\n".join(lines) + ("\n\n*`results/ablation.json` (test seeds, 100 episodes per condition and training "
                               f"seed): `python benchmarks/ablation.py --analyse-only --commit {commit}`.*")


def decisive_table():
    """The comparison at DECISIVE_COMMIT, every variant; "k of n" while seeds are still to come."""
    if not matrix(DECISIVE_COMMIT)[1]:
        return f"*No run of the comparison at {DECISIVE_COMMIT} is recorded yet.*"
    return plus_table(DECISIVE_COMMIT, ("cac", "no_gate", "no_latent", "baseline"))


def targets_lines():
    """The robust-latent targets against cac's means at DECISIVE_COMMIT: every dimension >= 80%, the
    average >= 90%, clean and grounding >= 95%, and cac - baseline's seed-level interval above -1 point."""
    per, rows = matrix(DECISIVE_COMMIT)
    mark = lambda ok: "met" if ok else "missed"
    lines = []
    for task in sorted({k[0] for k in rows}):
        key = (task, "cac", "plus")
        if key not in rows or not seed_outcomes(per, key, "Avg."):
            continue
        # rounded, so that rates of whole episodes meet a bar exactly (0.93, 0.97, 0.95 -> 0.95, not 0.9499...)
        mean = lambda c: round(float(np.mean([v.mean() for v in per[c][key].values()])), 9)
        low = min(DIMENSIONS, key=mean)
        avg = round(float(np.mean(suite_averages(per, key))), 9)
        gap = seed_t_interval(seed_outcomes(per, (task, "baseline", "plus"), "Avg."), seed_outcomes(per, key, "Avg."))
        level = (f"cac - baseline's lower end {-gap[2]:+.1%} (> -1 point: {mark(-gap[2] > -0.01)}"
                 + ("; a gain whose interval clears zero" if -gap[2] > 0 else "") + ")" if gap and gap[3] > 1
                 else "cac - baseline: one seed, no interval")
        bars = min(mean("Clean"), mean("Grounding")) >= 0.95      # shown to 0.1%: 94.7% must not read as 95%
        n, planned = len(per["Clean"][key]), planned_seeds()[task, "cac"]
        status = f" (provisional: {n} of the {planned} seeds fixed in advance)" if n < planned else ""
        lines.append(f"- {task}{status}, cac over {n} seed(s): average {avg:.1%} (>= 90%: "
                     f"{mark(avg >= 0.9)}); lowest dimension {low.lower()} {mean(low):.1%} (>= 80%: "
                     f"{mark(mean(low) >= 0.8)}); clean {mean('Clean'):.1%} and grounding {mean('Grounding'):.1%} "
                     f"(>= 95%: {mark(bars)}); {level}.")
    return "The targets, read from the same records:\n\n" + "\n".join(lines)


def comparison_table(commit=MATRIX_COMMIT):
    """cac minus every other row at `commit`, paired by training seed. At DECISIVE_COMMIT a row
    is marked as a verdict only once all its planned seeds are in."""
    per, rows = matrix(commit)
    planned = planned_seeds() if commit == DECISIVE_COMMIT else {}
    lines = ["| task | cac minus | setting | seeds | Avg. [seed-level t 95%] | bootstrap 95% | Clean [t 95%] | "
             "dimensions whose t-interval misses zero |", "|---|---|---|---|---|---|---|---|"]
    name = {"plus": "plus", "pure": "paper-pure", "zero-shot": "zero-shot", "hl20": "plus", "hl30": "plus"}
    for key in rows:
        ref = reference(key)
        if key == ref or ref not in rows:
            continue
        pair = lambda c: (seed_outcomes(per, ref, c), seed_outcomes(per, key, c))
        avg, boot, clean = seed_t_interval(*pair("Avg.")), paired_difference(*pair("Avg.")), seed_t_interval(*pair("Clean"))
        dims = [(d, seed_t_interval(*pair(d))) for d in DIMENSIONS]
        miss = ", ".join(f"{d.lower()} {m:+.0%} [{lo:+.0%}, {hi:+.0%}]" for d, (m, lo, hi, _) in dims if lo > 0 or hi < 0)
        if avg[3] < 3:                      # one degree of freedom: an interval, but no verdict to mark
            miss = "- (too few seeds)"
        waiting = avg[3] < planned.get(key[:2], 0)        # fewer seeds than fixed in advance: no verdict yet
        if waiting and avg[3] >= 3:
            miss = "- (seeds still to come)"
        strong = "**" if (avg[1] > 0 or avg[2] < 0) and avg[3] >= 3 and not waiting else ""
        row = f"`{key[1]}`" + (f", H_l = {key[2][2:]}" if key[2].startswith("hl") else "")
        seeds = f"{avg[3]} of {planned[key[:2]]}" if waiting else f"{avg[3]}"
        lines.append(f"| {key[0]} | {row} | {name[key[2]]} | {seeds} | {strong}{fmt_interval(avg)}{strong} | "
                     f"[{boot[1]:+.1%}, {boot[2]:+.1%}] | {fmt_interval(clean)} | {miss or 'none'} |")
    return "\n".join(lines)


def params_line():
    """Parameter counts of the default model, built here (no results file: the code is the source)."""
    import torch
    from expert import CACPolicy, PolicyConfig
    from oat import OAT, OATConfig
    from vlm import VLMConfig
    from world import tasks
    torch.manual_seed(0)
    p = CACPolicy(PolicyConfig(vlm=VLMConfig(vocab=tuple(tasks.instruction_vocabulary()))))
    n = lambda m: sum(x.numel() for x in m.parameters())
    cac = sum(n(layer.cac) for layer in p.expert.layers)
    return (f"Parameters of the default model (width {p.cfg.vlm.width}, {p.cfg.vlm.layers} layers; rendered by "
            f"`python benchmarks/report.py` from the code): policy {n(p) / 1e6:.2f}M = VLM {n(p.vlm) / 1e6:.2f}M + "
            f"expert {n(p.expert) / 1e6:.2f}M (CAC modules {cac / 1e6:.2f}M) + phi_c {n(p.phi_c) / 1e3:.1f}k; "
            f"OAT tokenizer {n(OAT(OATConfig())) / 1e6:.2f}M.")


SPEED_BEFORE = "39735e1"        # the last commit at the previous default shape, timed beside today's


def speed_pairs(newest=True):
    """The default pipeline from nothing before and after the recipe change, each pair timed side by
    side: on one host, one run after the other (results/pipeline.json; pipeline.py's side_by_side).
    Returns [(the newer commit's record, SPEED_BEFORE's record)], with newest only each task's last."""
    records, pairs = load("pipeline.json"), []
    for old in [r for r in records if r["commit"] == SPEED_BEFORE and r.get("side_by_side")]:
        new = [r for r in records if r["task"] == old["task"] and r["commit"] != SPEED_BEFORE
               and r.get("side_by_side") == old["side_by_side"]]
        pairs += [(new[-1], old)] if new else []
    return [p for i, p in enumerate(pairs) if not newest or all(q[1]["task"] != p[1]["task"] for q in pairs[i + 1:])]


def speed_table():
    """The ratio of train.py's wall time per side-by-side pair (README), one line per task."""
    pairs = speed_pairs()
    lines = [f"{new['task']}: {new['train_min']:.1f} min at {new['commit']} against {old['train_min']:.1f} at "
             f"{SPEED_BEFORE}, **{new['train_min'] / old['train_min']:.2f}x**" for new, old in pairs]
    machines = "; ".join(sorted({r["machine"].split(",")[0] for p in pairs for r in p}))
    return ("; ".join(lines) + f" ({machines}, 2 cores; each pair timed one run after the other on one host: `python "
            f"benchmarks/pipeline.py --revs {SPEED_BEFORE} HEAD --tasks stack pick_place`, results/pipeline.json).")


def speed_history_table():
    """The side-by-side pairs behind the ratios, phase by phase (docs/EXPERIMENTS.md)."""
    from pipeline import table as pipeline_table
    return pipeline_table([r for p in speed_pairs(newest=False) for r in p]) + (
        "\n\n*Minutes; held-out = 200 test episodes; the probe is the machine's fp32 matmul rate after the run.*")


def shape_cost_line():
    """What the small shape (5cb0408 -> DECISIVE_COMMIT) did to the plus average, paired over the
    training seeds both commits ran, per task and variant (results/ablation.json)."""
    old, new = matrix(MATRIX_COMMIT)[0], matrix(DECISIVE_COMMIT)[0]
    parts = []
    for task in ("pick_place", "stack"):
        for variant in ("cac", "baseline"):
            key = (task, variant, "plus")
            res = seed_t_interval(seed_outcomes(new, key, "Avg."), seed_outcomes(old, key, "Avg."))
            if res and res[3] > 1:
                dims = sorted((seed_t_interval(seed_outcomes(new, key, d), seed_outcomes(old, key, d))[0], d)
                              for d in DIMENSIONS)[:3]                          # the three largest drops
                most = ", ".join(f"{d.lower()} {100 * m:+.0f}" for m, d in dims if m <= -0.01)
                parts.append(f"{task} {variant} {fmt_interval(res)} ({res[3]} seeds" + (f"; most: {most})" if most else ")"))
    return ("Plus average at " + DECISIVE_COMMIT + " minus " + MATRIX_COMMIT + ", paired by training seed (Student t, "
            "95%): " + ", ".join(parts) + ". *Rendered by `python benchmarks/report.py` from results/ablation.json "
            "(test seeds, 100 episodes per condition).*")


def decisive_comparison_table():
    """cac minus the other variants at DECISIVE_COMMIT (the README verdict's table)."""
    runs = {r["run"] for r in load("ablation.json") if r["commit"] == DECISIVE_COMMIT}
    if not runs:
        return f"*No run of the comparison at {DECISIVE_COMMIT} is recorded yet.*"
    table = comparison_table(DECISIVE_COMMIT)
    rows = len(table.splitlines()) - 2
    # The protocol counts the intervals: one that misses zero among many is a lead, not a finding.
    count = (f" The table holds {rows * (2 + len(DIMENSIONS))} intervals ({rows} comparison{'s' * (rows != 1)} x the average, clean "
             f"and {len(DIMENSIONS)} dimensions): at 95% about one in twenty misses zero by chance, so a single "
             f"dimension's miss is a lead, not a finding; the verdict is the average's row.")
    return table + (f"\n\n*{len(runs)} of the {len(decisive())} runs recorded (`python benchmarks/ablation.py "
                    f"--decisive --analyse-only --commit {DECISIVE_COMMIT}`).{count}*")


# CAC-VLA's CALVIN D-D table: success after 1..5 instructions, average length.
PAPER_CALVIN = {"CAC-VLA": [0.915, 0.846, 0.783, 0.729, 0.671], "pi0.5": [0.898, 0.797, 0.722, 0.644, 0.578]}


def chains_verdict(length, five):
    """What the finished comparison resolves: on which side of zero each seed-level interval of
    cac - baseline lies, and whether a gap the size of the paper's CALVIN lead fits in it. That
    lead is CAC-VLA over pi0.5, not over this baseline, so it is a scale to read the interval by."""
    paper = (sum(PAPER_CALVIN["CAC-VLA"]) - sum(PAPER_CALVIN["pi0.5"]),
             PAPER_CALVIN["CAC-VLA"][4] - PAPER_CALVIN["pi0.5"][4])
    words = []
    for (mean, lo, hi, _), gain, what, f in ((length, paper[0], "average length", "{:+.3f}"),
                                            (five, paper[1], "rate of finishing all five", "{:+.1%}")):
        side = ("above zero: cac leads" if lo > 0 else "below zero: cac trails" if hi < 0
                else f"across zero: no difference is resolved (cac between {f.format(lo)} and {f.format(hi)})")
        fits = "within" if lo <= gain <= hi else "outside"
        words.append(f"on the {what} the interval lies {side}, and a lead the size of the paper's "
                     f"({f.format(gain)}) is {fits} it")
    return ("Read against the paper's lead of CAC-VLA over pi0.5 on CALVIN: " + "; ".join(words) + ".")


CHAINS_COMMIT = "cf6d8c9"      # the chain comparison README reports (EXPERIMENTS has every record)


def chains_table(commits=(CHAINS_COMMIT,)):
    """Chains of five on the test chains (results/chains.json, benchmarks/chains_study.py): the mean
    over training seeds per commit and variant, beside the paper's CALVIN rows; where both variants
    ran, cac - baseline paired by seed (Student t) on the average length and on the rate of finishing
    all five, marked provisional until the seed count fixed in advance is in."""
    from chains_study import SEEDS
    groups = {}
    for r in [r for r in load("chains.json") if commits is None or r["commit"] in commits]:
        groups.setdefault((f"{r['commit']}, {r['flags'][5]} steps", r["variant"]), []).append(r)
    lines = ["| policy | trained at | seeds | 1 | 2 | 3 | 4 | 5 | Avg. Len. | subtasks in chains: basket / "
             "onto a block / table | own test episodes: pick_place / stack |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for (commit, variant), rs in sorted(groups.items()):
        rates = np.mean([r["rates"] for r in rs], 0)
        own = " / ".join(f"{np.mean([r['tasks'][t]['success'] for r in rs]):.0%}" for t in ("pick_place", "stack"))
        kinds = " / ".join(f"{np.mean([r['by_kind'][k][0] for r in rs]):.0%}" if all(k in r.get("by_kind", {}) for r in rs)
                           else "-" for k in ("pick_place", "stack", "unstack"))     # each kind's successes over its tries
        seeds = f"{len(rs)}" + (f" of {SEEDS}" if len(rs) < SEEDS else "")
        lines.append(f"| {variant}, `--task all` | {commit} | {seeds} | " + " | ".join(f"{x:.1%}" for x in rates)
                     + f" | **{rates.sum():.3f}** | {kinds} | {own} |")
    for name, rates in PAPER_CALVIN.items():
        lines.append(f"| paper: {name} (CALVIN D->D) | - | - | " + " | ".join(f"{x:.1%}" for x in rates)
                     + f" | {sum(rates):.3f} | - | - |")
    pairs = []
    for commit in sorted({c for c, _ in groups}):
        done = {v: {r["seed"]: np.array(r["completed"], float) for r in groups.get((commit, v), [])}
                for v in ("cac", "baseline")}
        length = seed_t_interval(done["cac"], done["baseline"])            # None where no seed is shared
        if length is None or length[3] < 2:
            continue
        five = seed_t_interval(*({s: (d >= 5).astype(float) for s, d in done[v].items()} for v in ("cac", "baseline")))
        status = f" (provisional: {length[3]} of the {SEEDS} seeds fixed in advance)" if length[3] < SEEDS else ""
        by_seed = ", ".join(f"{(done['cac'][s] - done['baseline'][s]).mean():+.2f}"
                            for s in sorted(set(done["cac"]) & set(done["baseline"])))
        means = {v: [d.mean() for d in done[v].values()] for v in ("cac", "baseline")}    # per-seed lengths
        spans = " and ".join(f"{min(m):.2f}-{max(m):.2f} for {v}" for v, m in means.items())
        pairs.append(f"At {commit}, cac minus baseline over {length[3]} paired training seeds{status}: average "
                     f"length {length[0]:+.3f} [{length[1]:+.3f}, {length[2]:+.3f}] (by seed {by_seed}), all five "
                     f"done {five[0]:+.1%} [{five[1]:+.1%}, {five[2]:+.1%}] (Student t, 95%). Seed to seed the "
                     f"average length spans {spans}." + ("" if status else " " + chains_verdict(length, five)))
    return "\n".join(lines) + "\n\n" + "".join(p + " " for p in pairs) + (
        "*100 chains per run from test seed 10^6 (`python eval.py --chains 100`), and 100 of each task's own test "
        "episodes; `python benchmarks/chains_study.py` (results/chains.json).*")


# The chain levers in the order tried, each scored on seed 0 by 100 validation chains against the
# reference recipe's seed 0 (docs/EXPERIMENTS.md holds each round's rule: pass at reference + 0.3).
CHAIN_LEVERS = (("2000 demos", "demos2000"), ("displaced starts", "displace"), ("the pretrained VLM", "pretrained"),
                ("DAgger", "dagger"), ("varied starts", "varied"), ("a third layer", "layers3"),
                ("foresight", "foresight"))
CHAIN_REFERENCE = "chains_diagnosis_val_fd8f2f2_s0.json"
SECOND_SEEDS = {"demos2000": "chains_reference_val_8cdcc54_s1.json"}   # lever -> the reference's own seed 1


def chain_levers_line():
    """One line: every chain lever's seed-0 average length beside the reference's, whether it
    reached the gate (reference + 0.3), and a second seed where one was run."""
    first = lambda d: d[0] if isinstance(d, list) else d
    ref = first(load(CHAIN_REFERENCE))
    cells = []
    for label, name in CHAIN_LEVERS:
        d = first(load(f"chains_lever_{name}_val_s0.json"))
        cell = f"{label} {d['avg_len']:.2f}{'' if d['avg_len'] < ref['avg_len'] + 0.3 else ' (passed)'}"
        if name in SECOND_SEEDS:                    # a second seed, against the reference's same seed
            d1, r1 = first(load(f"chains_lever_{name}_val_s1.json")), first(load(SECOND_SEEDS[name]))
            cell += f" (seed 1: {d1['avg_len']:.2f} against {r1['avg_len']:.2f})"
        cells.append(cell)
    return (f"Levers on seed 0, 100 validation chains, against the recipe's {ref['avg_len']:.2f} (gate +0.3): "
            + ", ".join(cells) + " (results/chains_lever_*; the rules: EXPERIMENTS).")


PRETRAINED = "pretrain_pretrained.json"       # pretrain.py --eval of the committed pretrained/


def pretrain_table():
    """The stage's own benchmark: grounding and questions on held-out scenes, pretrained against untrained."""
    r = load(PRETRAINED)
    conds = list(r["pretrained"])
    row = lambda name, key, who, fmt: f"| {name} | " + " | ".join(fmt(r[who][c][key]) for c in conds) + " |"
    cm, pct = (lambda v: f"{v:.1f}"), (lambda v: f"{v:.0%}")
    lines = ["| held-out scenes | " + " | ".join(conds) + " |", "|---|" + "---|" * len(conds),
             row("grounding error (cm), pretrained", "ground_cm", "pretrained", cm),
             row("the same, untrained", "ground_cm", "untrained", cm),
             row("questions right, pretrained", "answer_acc", "pretrained", pct),
             row("the commonest answer's share", "answer_majority", "pretrained", pct)]
    return "\n".join(lines) + (f"\n\n*`python pretrain.py --eval` (results/{PRETRAINED}, at {r['commit']}): {r['scenes']} "
                               "scenes a condition, half stack and half pick_place, each plus dimension at its test "
                               "slices; grounding: the mean error over the two objects the scene's instruction names "
                               "(`language`: an instruction of its test wordings); figure: results/pretrain_pretrained.png.*")


# Stage one's variants on validation (ablation.LEVERS), each paired with scratch ("plus") on its seeds.
PRE_KINDS = {"pretrained": "pretrained/ (the shipped recipe)", "pre_global_norm": "+ global token normalised",
             "pre_no_invariance": "no invariance term", "pre_no_answer": "no question term",
             "pre_shrink_perturb": "shrunk and perturbed (warm-start control)",
             "pre_lr0.1": "its parts at 0.1 of the LR",
             "pre_clutter": "a corpus of varied clutter"}


def pretrain_val_table():
    """Validation pairs of cac from each stage-one VLM against scratch (ablation.py --levers: the
    PRE_KINDS runs and `plus`, the same training seeds and episodes; the scratch path is the same
    code at every commit named)."""
    records = [r for r in (load("levers.json") if os.path.exists(os.path.join(ROOT, "results", "levers.json")) else [])
               if r["variant"] == "cac" and r["kind"] in ("plus", *PRE_KINDS)]
    per = {c: table(records, c) for c in SUITE}
    cols = ["Clean", *DIMENSIONS, "Avg.", "Unseen words", "Grounding"]
    lines = ["| task (cac) | init | seeds | " + " | ".join(cols) + " |", "|---|---|---|" + "---|" * len(cols)]
    notes, commits = [], set()
    for task in sorted({r["task"] for r in records}):
        old = (task, "cac", "plus")
        for kind, label in PRE_KINDS.items():
            new = (task, "cac", kind)
            both = set(seed_outcomes(per, old, "Avg.")) & set(seed_outcomes(per, new, "Avg."))    # paired seeds only
            if not both:
                continue
            commits |= {r["commit"] for r in records if r["task"] == task and r["kind"] in ("plus", kind)
                        and r["seed"] in both}
            mean = lambda key, c: np.mean([v.mean() for s, v in seed_outcomes(per, key, c).items() if s in both])
            cell = lambda c: f"{mean(old, c):.0%} -> {mean(new, c):.0%}"
            lines.append(f"| {task} | {label} | {', '.join(f's{s}' for s in sorted(both))} | "
                         + " | ".join(f"**{cell(c)}**" if c == "Avg." else cell(c) for c in cols) + " |")
            a, b = (seed_outcomes(per, (task, "cac", k), "Avg.") for k in (kind, "plus"))
            if len(both) > 1:
                boot = paired_difference(a, b)
                notes.append(f"{task}, {label} - scratch, Avg.: {fmt_interval(seed_t_interval(a, b))} over "
                             f"{boot[3]} paired seeds (bootstrap over seeds and episodes [{boot[1]:+.1%}, {boot[2]:+.1%}])")
    if len(lines) == 2:
        return "*No validation pair of pretrained and scratch is recorded yet.*"
    return "\n".join(lines) + "\n\n" + "".join(n + "; " for n in notes) + (
        f"*scratch -> pretrained; validation seeds (5 x 10^5), 100 episodes per condition, at {', '.join(sorted(commits))}: "
        "`python benchmarks/ablation.py --levers TASK --only TASK/cac/KIND` (KIND: `plus` for scratch, or a stage-one "
        "lever; results/levers.json).*")


STAGE_ONE_COMMIT = "fc171b7"   # the pretraining comparison (ablation.py --stage-one)
STAGE_ONE_CELLS = {("cac", "pretrained"): "cac, pretrained/", ("baseline", "pretrained"): "baseline, pretrained/",
                   ("cac", "plus"): "cac, scratch"}


def stage_one_table():
    """The pretraining comparison at STAGE_ONE_COMMIT on test seeds: per task cac and baseline from
    pretrained/ and cac from scratch ("k of n" while seeds are to come), the two paired differences
    (seed-level t) and the issue's targets for cac from pretrained/."""
    records = [r for r in load("ablation.json") if r["commit"] == STAGE_ONE_COMMIT]
    command = f"`python benchmarks/ablation.py --stage-one --analyse-only --commit {STAGE_ONE_COMMIT}`"
    if not records:
        return f"*No run of the stage-one comparison at {STAGE_ONE_COMMIT} is recorded yet ({command}).*"
    per = {c: table(records, c) for c in SUITE}
    planned = planned_seeds(stage_one, parts=3)
    cols = ["Clean", *DIMENSIONS, "Avg.", "Grounding"]
    mean = lambda key, c: float(np.mean([v.mean() for v in seed_outcomes(per, key, c).values()]))
    lines = ["| task | cell | seeds | " + " | ".join(cols) + " |", "|---|---|---|" + "---|" * len(cols)]
    verdicts = []
    for task in sorted({r["task"] for r in records}):
        for (variant, kind), label in STAGE_ONE_CELLS.items():
            key = (task, variant, kind)
            n = len(seed_outcomes(per, key, "Avg."))
            if n:
                lines.append(f"| {task} | {label} | {n} of {planned[key]} | "
                             + " | ".join(f"**{mean(key, c):.1%}**" if c == "Avg." else f"{mean(key, c):.0%}"
                                          for c in cols) + " |")
        verdicts.append(stage_one_verdict(task, per, planned, mean))
    return "\n".join(lines) + "\n\n" + " ".join(v for v in verdicts if v) + (
        f" *{len({r['run'] for r in records})} of the {len(stage_one())} runs recorded: test seeds, 100 episodes per "
        f"condition, at {STAGE_ONE_COMMIT} ({command}; results/ablation.json).*")


def stage_one_verdict(task, per, planned, mean):
    """One task's paired differences and targets (cac from pretrained/: average >= 90%, every dimension
    >= 80%, clean and grounding >= 95%, cac - baseline's lower end > -1 point, pretrained - scratch's > 0)."""
    cac = (task, "cac", "pretrained")
    if not seed_outcomes(per, cac, "Avg."):
        return ""
    mark = lambda ok: "met" if ok else "missed"
    parts = []
    for other, name, bar, say in (((task, "baseline", "pretrained"), "cac - baseline", -0.01, "-1 point"),
                                  ((task, "cac", "plus"), "pretrained - scratch", 0.0, "0")):
        res = seed_t_interval(seed_outcomes(per, cac, "Avg."), seed_outcomes(per, other, "Avg."))
        if res:
            waiting = res[3] < min(planned[cac], planned[other])
            judged = "" if np.isnan(res[1]) else f"; lower end > {say}: {mark(res[1] > bar)}"
            parts.append(f"{name} {fmt_interval(res)} ({res[3]} paired seed{'s' * (res[3] != 1)}"
                         f"{', provisional' if waiting else ''}{judged})")
    low = min(DIMENSIONS, key=lambda d: mean(cac, d))
    avg = round(mean(cac, "Avg."), 9)          # rates of whole episodes meet a bar exactly
    early = " (provisional)" if len(seed_outcomes(per, cac, "Avg.")) < planned[cac] else ""
    parts.append(f"targets for cac from pretrained/{early}: average >= 90% {mark(avg >= 0.9)}, lowest dimension "
                 f"({low.lower()} {mean(cac, low):.0%}) >= 80% {mark(round(mean(cac, low), 9) >= 0.8)}, clean and "
                 f"grounding >= 95% {mark(round(min(mean(cac, 'Clean'), mean(cac, 'Grounding')), 9) >= 0.95)}")
    return f"**{task}**: " + "; ".join(parts) + "."


def fifty_table():
    """The fifty-demonstration experiment: its validation and, once it has runs, its test table."""
    import fifty_demos as FD
    exists = lambda name: os.path.exists(os.path.join(ROOT, "results", name))
    return FD.readme_block(load("fifty_demos_validation.json") if exists("fifty_demos_validation.json") else [],
                           load("fifty_demos.json") if exists("fifty_demos.json") else [])


BLOCKS = {"clean": clean_table, "comparison": comparison_table, "params": params_line,
          "speed": speed_table, "speed_history": speed_history_table, "shape_cost": shape_cost_line,
          "decisive": decisive_table, "targets": targets_lines,
          "decisive_comparison": decisive_comparison_table, "chains": lambda: chains_table() + "\n\n" + chain_levers_line(),
          "chains_history": lambda: chains_table(commits=None), "pretrain": pretrain_table,
          "pretrain_val": pretrain_val_table, "stage_one": stage_one_table, "fifty": fifty_table}
# Which blocks each document must hold: README today's figures, EXPERIMENTS the tables of the
# history that README only sums up (the first matrix, the speed pairs, the targets, every chain run, stage one's
# validation).
EXPERIMENTS = os.path.join(ROOT, "docs", "EXPERIMENTS.md")
HISTORY = {"comparison", "speed_history", "targets", "chains_history", "pretrain_val"}
DOCS = {README: set(BLOCKS) - HISTORY, EXPERIMENTS: HISTORY}


def render(text):
    """README text with every block re-rendered; KeyError for a block that BLOCKS lacks."""
    def fill(m):
        return f"<!-- report:{m.group(1)} -->\n{BLOCKS[m.group(1)]()}\n<!-- /report:{m.group(1)} -->"
    return re.sub(r"<!-- report:(\w+) -->\n(?:.*?\n)?<!-- /report:\1 -->", fill, text, flags=re.S)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="do not write; exit 1 if a document differs from the rendering")
    ap.add_argument("--readme", default=None, help="render only this Markdown file (default: README.md and "
                                                   "docs/EXPERIMENTS.md)")
    args = ap.parse_args(argv)
    stale = []
    for path in [args.readme] if args.readme else list(DOCS):
        text = open(path).read()
        out = render(text)
        missing = DOCS.get(path, set()) - set(re.findall(r"<!-- report:(\w+) -->", text))
        if missing:
            raise SystemExit(f"{path} lacks the block(s) {sorted(missing)}")
        if out == text:
            continue
        stale.append(path)
        if not args.check:
            with open(path, "w") as f:
                f.write(out)
    if args.check:
        for path in stale:
            print(f"{path}: a rendered block differs from results/; run python benchmarks/report.py")
        return 1 if stale else 0
    print(f"rendered into {', '.join(os.path.relpath(p, ROOT) for p in stale) or 'nothing (all current)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
