"""The gate by task phase and flow step (CAC-VLA Figs. 4-5): for each expert layer, the mean
gate g and the conditioning strength ||g*u|| / ||x|| as heatmaps of phase x flow step, from
the gate profile that eval.py records on clean episodes.

    python benchmarks/gate_figure.py out/eval_clean.json [--png results/gate_profile.png]
    (also reads eval.py --suite plus's eval_suite_plus.json: its Clean condition)"""
import argparse
import json
import os

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

PHASES = ("approach", "grasp", "move", "drop")


def profiles(path, only=None):
    """[(label, {phase: {"gate": (steps, layers), "strength": (steps, layers)}})] from an eval JSON
    (its records numbered `only`, or all)."""
    out = []
    for i, r in enumerate(json.load(open(path))):
        if only is not None and i not in only:
            continue
        prof = r["gate_profile"] if "gate_profile" in r else r["conditions"]["Clean"]["gate_profile"]
        if prof and r["variant"] != "baseline":
            out.append((f"{r['task']} {r['variant']}", prof))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("json", help="eval.py output (eval_clean.json or eval_suite_plus.json)")
    ap.add_argument("--png", default="results/gate_profile.png", help="output figure")
    ap.add_argument("--only", type=int, nargs="*", help="draw only these records of the JSON (0-based)")
    args = ap.parse_args(argv)
    rows = profiles(args.json, args.only)
    if not rows:
        raise SystemExit(f"{args.json}: no gate profile of a gated variant")
    layers = len(next(iter(rows[0][1].values()))["gate"][0])
    fig, axes = plt.subplots(2 * len(rows), layers, figsize=(3.0 * layers, 2.6 * 2 * len(rows)), squeeze=False)
    for i, (label, prof) in enumerate(rows):
        phases = [p for p in PHASES if p in prof]
        for j, key in enumerate(("gate", "strength")):
            data = np.array([prof[p][key] for p in phases])                      # (phases, steps, layers)
            for layer in range(layers):
                ax = axes[2 * i + j, layer]
                im = ax.imshow(data[:, :, layer], aspect="auto", cmap="viridis")
                ax.set_yticks(range(len(phases)), phases, fontsize=7)
                ax.set_xlabel("flow step (noise -> action)", fontsize=7)
                ax.set_title(f"{label}: {'gate g' if key == 'gate' else '||g*u||/||x||'}, layer {layer}", fontsize=8)
                fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    os.makedirs(os.path.dirname(args.png) or ".", exist_ok=True)
    fig.savefig(args.png, dpi=120)
    for label, prof in rows:                     # the range README quotes: every phase, flow step and layer
        g = np.array([prof[p]["gate"] for p in prof])
        print(f"{label}: gate {g.min():.3f}-{g.max():.3f} over every phase, flow step and layer")
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
