"""The robust-latent levers at the small shape, on validation seeds, in one table.

    python benchmarks/lever_table.py            # Markdown to stdout (docs/EXPERIMENTS.md quotes it)

Every row pairs a candidate's plus suite with its reference's, run by run: `python train.py
--task T --seed S [flags] --eval-episodes 0`, then `python eval.py --suite plus --checkpoint <it>
--episodes 100 --seed 500000` (validation seeds), the JSON kept in results/. A pair shares its
training seed's demos and tokenizer and the 1100 episode seeds. Per training seed the difference
in the paper's Avg. (the seven dimensions' episodes pooled); the headline is their mean with a
Student-t interval over the seeds (none for one seed). The rule every lever was held to, written
before its first result: adopt if that mean is >= +2 points with clean >= 94% and grounding
>= 95% at every seed. The baseline rows are measurements (cac is the candidate there), not levers.
"""
import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
from paired import fmt_interval, seed_t_interval  # noqa: E402
from eval import DIMENSIONS  # noqa: E402

V = "suite_plus_val_"
# (task, candidate, reference, {training seed: (candidate file, reference file)}, what was decided):
# in the order measured. The decision is history (docs/EXPERIMENTS.md has the rule of the day);
# every figure is computed from the files.
ROWS = [
    ("pick_place", "`--consistency 1` (C1 shape)", "C1 without it",
     {0: (V + "pick_place_c1_consistency.json", V + "pick_place_c1_amd.json")}, "adopted on one seed (an earlier rule)"),
    ("pick_place", "`--plus-p 0.2` (C1 shape)", "C1", {0: (V + "pick_place_c1_p02.json", V + "pick_place_c1_amd.json")},
     "out"),
    ("pick_place", "`--summary-consistency 1 --reword 0.5`", "default, weight 1",
     {0: (V + "pick_place_sumcons_reword_s0.json", V + "pick_place_f763f09_s0.json")}, "out after one seed"),
    ("pick_place", "`--consistency 3`", "default, weight 1",
     {s: (V + f"pick_place_cons3_s{s}.json", V + f"pick_place_f763f09_s{s}.json") for s in (0, 1)},
     "adopted for pick_place"),
    ("pick_place", "`--reword 0.5`", "default, weight 1",
     {s: (V + f"pick_place_reword_s{s}.json", V + f"pick_place_f763f09_s{s}.json") for s in (0, 1)}, "out"),
    ("pick_place", "`--trust-gate`", "default (weight 3)",
     {0: (V + "pick_place_trust_s0.json", V + "pick_place_cons3_s0.json")}, "out after one seed (clean, grounding)"),
    ("pick_place", "cac (weight 3)", "`--variant baseline`",
     {s: (V + f"pick_place_cons3_s{s}.json", V + f"pick_place_baseline_s{s}.json") for s in (0, 1)}, "a measurement"),
    ("stack", "cac (weight 1)", "`--variant baseline`",
     {s: (V + f"stack_f763f09_s{s}.json", V + f"stack_baseline_s{s}.json") for s in (0, 1)}, "a measurement"),
    ("pick_place", "`--align-twin`", "default (weight 3)",
     {s: (V + f"pick_place_aligntwin_s{s}.json", V + f"pick_place_cons3_s{s}.json") for s in (0, 1)}, "out"),
    ("pick_place", "`--word-pieces 6 --word-unk 0.1`", "default (weight 3)",
     {0: (V + "pick_place_wordpieces_s0.json", V + "pick_place_cons3_s0.json")}, "out after one seed (grounding)"),
    ("pick_place", "`--plus-p 0.2` (with consistency 3)", "default (weight 3)",
     {0: (V + "pick_place_p02_s0.json", V + "pick_place_cons3_s0.json")}, "out after one seed (clean, grounding)"),
]


def outcomes(name):
    """{condition: 0/1 outcomes ordered by episode seed} of one suite file."""
    with open(os.path.join(ROOT, "results", name)) as f:
        rec = json.load(f)
    conds = (rec[0] if isinstance(rec, list) else rec)["conditions"]
    return {c: np.array([o["success"] for o in sorted(v["outcomes"], key=lambda o: o["seed"])], float)
            for c, v in conds.items()}


def row(task, cand, ref, pairs, decided):
    """One Markdown row; raises if a pair's episode seeds differ (it would not be a pair)."""
    a, b = {}, {}
    cells = {}
    for seed, (fa, fb) in pairs.items():
        x, y = outcomes(fa), outcomes(fb)
        if any(len(x[d]) != len(y[d]) for d in DIMENSIONS):
            raise ValueError(f"{fa} and {fb} ran different episodes")
        a[seed] = np.concatenate([x[d] for d in DIMENSIONS])              # (7 * episodes,) the paper's Avg.
        b[seed] = np.concatenate([y[d] for d in DIMENSIONS])
        for c in ("Clean", "Grounding", *DIMENSIONS):
            cells.setdefault(c, []).append(x[c].mean() - y[c].mean())
        cells.setdefault("clean", []).append(x["Clean"].mean())
        cells.setdefault("grounding", []).append(x["Grounding"].mean())
        cells.setdefault("avg", []).append(f"{a[seed].mean():.1%} / {b[seed].mean():.1%}")
    res = seed_t_interval(a, b)
    per_seed = ", ".join(f"{(a[s] - b[s]).mean():+.1%}" for s in sorted(a))
    moves = sorted(DIMENSIONS, key=lambda d: -abs(np.mean(cells[d])))[:3]
    moved = ", ".join(f"{d.lower()} {np.mean(cells[d]):+.0%}" for d in moves)
    bars = min(cells["clean"]) >= 0.94 and min(cells["grounding"]) >= 0.95
    rule = ("meets" if res[0] >= 0.02 and bars else "fails") if len(a) >= 2 else "fails" if not bars else "one seed"
    rule = "-" if decided == "a measurement" else rule
    pct = lambda v: ", ".join(f"{x:.0%}" for x in v)
    return (f"| {task} | {cand} | {ref} | {len(a)} | {'; '.join(cells['avg'])} | {per_seed} | "
            f"**{fmt_interval(res)}** | {pct(cells['clean'])} | {pct(cells['grounding'])} | {moved} | {rule} | {decided} |")


def main(argv=None):
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    print("| task | candidate | reference | seeds | plus Avg. (candidate / reference) | difference per seed | "
          "mean [t 95%] | candidate clean | candidate grounding | largest moves (mean) | the rule | decided |")
    print("|---" * 12 + "|")
    for r in ROWS:
        print(row(*r))


if __name__ == "__main__":
    main()
