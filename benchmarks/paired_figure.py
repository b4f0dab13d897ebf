"""The statistics protocol as a picture: cac minus each other variant, one dot per training seed.

    python benchmarks/paired_figure.py                    # the decisive comparison (0e565cc)
    python benchmarks/paired_figure.py --commit 5cb0408   # the first matrix

For every task and every variant paired with cac (same training seeds, same episodes), a dot is
one training seed's difference of the plus average (the seven dimensions' episodes together) and
of clean success; the bar is their mean with the Student-t 95% interval over seeds, the unit the
protocol counts. The dashed line at -1 point (plus average) is the target's bar for "level with".
Reads results/ablation.json; writes results/paired_<commit>.png.
"""
import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
sys.path.insert(0, ROOT)
from ablation import reference  # noqa: E402
from paired import seed_outcomes, seed_t_interval  # noqa: E402
from report import DECISIVE_COMMIT, matrix, planned_seeds  # noqa: E402


def pairs(commit):
    """[(task, variant, condition, {seed: cac - variant}, (mean, lo, hi, n))] for plus-trained rows."""
    per, rows = matrix(commit)
    out = []
    for key in rows:
        ref = reference(key)
        if key == ref or key[2] != "plus" or ref not in rows:
            continue
        for c in ("Avg.", "Clean"):
            a, b = seed_outcomes(per, ref, c), seed_outcomes(per, key, c)
            seeds = sorted(set(a) & set(b))
            if seeds:
                out.append((key[0], key[1], c, {s: float((a[s] - b[s]).mean()) for s in seeds}, seed_t_interval(a, b)))
    return out


def draw(commit, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = pairs(commit)
    if not rows:
        raise SystemExit(f"no paired plus-trained runs at {commit} in results/ablation.json")
    planned = planned_seeds() if commit == DECISIVE_COMMIT else {}
    fig, axes = plt.subplots(1, 2, figsize=(10, 0.6 * len(rows) / 2 + 1.8), sharey=True)
    labels = []
    for i, (task, variant, c, per_seed, (mean, lo, hi, n)) in enumerate(r for r in rows if r[2] == "Avg."):
        labels.append(f"{task}: cac - {variant}\n{n}" + (f" of {planned[task, variant]}" if (task, variant) in planned
                                                         else "") + " seeds")
        for ax, cond in zip(axes, ("Avg.", "Clean")):
            d, (m, l, h, _) = next((r[3], r[4]) for r in rows if r[:3] == (task, variant, cond))
            ax.scatter(np.array(list(d.values())) * 100, np.full(len(d), i) + np.linspace(-0.15, 0.15, len(d)),
                       s=14, color="tab:gray", zorder=3)
            if not np.isnan(l):
                ax.plot([l * 100, h * 100], [i, i], color="tab:blue", lw=2.5)
            ax.plot(m * 100, i, "D", color="tab:blue", ms=6, zorder=4)
    for ax, title in zip(axes, ("plus average (seven dimensions)", "clean")):
        ax.axvline(0, color="k", lw=0.8)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("cac minus variant (points)")
    axes[0].axvline(-1, color="tab:red", lw=0.8, ls="--")
    axes[0].set_yticks(range(len(labels)), labels, fontsize=8)
    axes[0].invert_yaxis()
    fig.suptitle(f"paired by training seed at {commit} (test seeds, 100 episodes per condition)\na dot per seed, "
                 "the bar their mean with a Student-t 95% interval; dashed: -1 point", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}: {len(labels)} comparisons")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--commit", default=DECISIVE_COMMIT, help="whose records in results/ablation.json")
    ap.add_argument("--png", default=None, help="output (default results/paired_<commit>.png)")
    args = ap.parse_args(argv)
    draw(args.commit, args.png or os.path.join(ROOT, "results", f"paired_{args.commit}.png"))


if __name__ == "__main__":
    main()
