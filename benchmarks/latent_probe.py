"""Is a wrong z_hat what costs the latent-reading variants their robustness?

For scripted held-out episodes in the clean scene and in each of the suite's seven perturbed
dimensions (test ranges, the suite's episode seeds), at every fifth frame:
- z error: the VLM's z_hat against the OAT code z_oat of the demo's next H_l actions
  (CAC-VLA Eq. 6's SmoothL1, the alignment loss the VLM was trained on);
- chunk error: the policy's chunk against the demo's next H_e actions, mean TCP distance in cm,
  with the expert reading z_hat (as deployed) and, for the variants that read latents, z_oat
  (an oracle: the chunk a right z_hat would give), on the same flow noise.
If a wrong z_hat off-distribution costs the points, the z_hat - z_oat gap grows under the
perturbations the suite found hard. Open-loop: it explains closed-loop results, never replaces them.

    python benchmarks/latent_probe.py --checkpoint out/*/ckpt.pt --data data [--episodes 10]

Every checkpoint must be of one task; the tokenizer is the one its run cached in --data.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

import sim_ur7e  # noqa: E402
from coarse_to_fine import episode, find_tokenizer  # noqa: E402
from eval import DIMENSIONS, SUITE, checkpoint_record, write_tables  # noqa: E402
from checkpoint import load_policy  # noqa: E402
from world import tasks  # noqa: E402

STRIDE = 5      # one probe frame per executed chunk of the default n_action_steps


def probe_frames(task, perturb, episodes, seed0, horizon):
    """Scripted episodes in the perturbed scenes: [(obs, clean next `horizon` actions (H, A), phase)]."""
    out = []
    for seed in range(seed0, seed0 + episodes):
        steps = episode(task, seed, perturb)
        out += [(steps[i][0], np.stack([s[1] for s in steps[i:i + horizon]]), steps[i][2])
                for i in range(0, len(steps) - horizon + 1, STRIDE)]
    return out


@torch.no_grad()
def probe(policy, oat, frames, batch=64, seed=0):
    """Per-frame z error and chunk errors (cm) of one checkpoint on one condition's frames."""
    z_err, cm_hat, cm_oat = [], [], []
    g = torch.Generator().manual_seed(seed)
    for i in range(0, len(frames), batch):
        part = frames[i:i + batch]
        b = policy.obs_to_batch([f[0] for f in part])
        demo = torch.tensor(np.stack([f[1] for f in part]), dtype=torch.float32)           # (B, H, A) absolute
        noise = torch.randn(len(part), policy.cfg.horizon, policy.cfg.action_dim, generator=g)
        target = demo[:, :policy.cfg.horizon, :3]
        cm = lambda chunk: 100 * (chunk[..., :3] - target).norm(dim=-1).mean(-1)          # (B,)
        cm_hat += cm(policy.predict_action_chunk(b, noise=noise)).tolist()
        if policy.latent:
            code = policy.normalizer.normalize(policy.to_relative(demo[:, :oat.cfg.horizon], b["origin"]))
            z_oat = oat.encode(code)                                                        # (B, K, C)
            z_hat = policy.vlm(b["images"], b["text"], b["state"])["z_hat"]
            z_err += F.smooth_l1_loss(z_hat, z_oat, reduction="none").mean((1, 2)).tolist()
            if policy.mode != "none":
                cm_oat += cm(policy.predict_action_chunk(b, noise=noise, z=z_oat)).tolist()
    mean = lambda x: float(np.mean(x)) if x else None
    return {"frames": len(frames), "z_err": mean(z_err), "cm_z_hat": mean(cm_hat), "cm_z_oat": mean(cm_oat),
            "per_frame_cm": [round(v, 3) for v in cm_hat], "per_frame_phase": [f[2] for f in frames]}


def paired_cm(records, a, b, conds, phase=None, draws=2000, seed=0):
    """Variant a's deployed chunk error minus b's on the same frames (those of `conds`, of one
    expert phase if given), seed by seed where both have the seed, averaged over those seeds:
    (mean, 95% bootstrap interval over the frames)."""
    def by(v):
        out = {}
        for r in (r for r in records if r["variant"] == v):
            c = [r["conditions"][k] for k in conds]
            out[r["seed"]] = np.array([e for x in c for e, ph in zip(x["per_frame_cm"], x["per_frame_phase"])
                                       if phase in (None, ph)])
        return out
    ra, rb = by(a), by(b)
    diff = np.mean([ra[s] - rb[s] for s in sorted(set(ra) & set(rb))], axis=0)                 # (frames,)
    if diff.size == 0:
        return float("nan"), float("nan"), float("nan")
    idx = np.random.default_rng(seed).integers(0, len(diff), (draws, len(diff)))
    lo, hi = np.percentile(diff[idx].mean(1), [2.5, 97.5])
    return float(diff.mean()), float(lo), float(hi)


def table(records):
    """Markdown: per variant (mean over its checkpoints) and condition, z error and chunk errors
    (as deployed, and with the oracle z_oat where the variant reads latents)."""
    conds = ["Clean", *DIMENSIONS]
    fmt = lambda v, f: "-" if v is None else f.format(v)
    lines = ["| variant | runs | measure | " + " | ".join(conds) + " |", "|---" * (3 + len(conds)) + "|"]
    for variant in dict.fromkeys(r["variant"] for r in records):
        rs = [r for r in records if r["variant"] == variant]
        for key, name, f in (("z_err", "z error", "{:.3f}"), ("cm_z_hat", "chunk cm", "{:.2f}"),
                             ("cm_z_oat", "chunk cm, reading z_oat", "{:.2f}")):
            vals = [[r["conditions"][c][key] for r in rs] for c in conds]
            if all(v is None for col in vals for v in col):
                continue
            cells = [fmt(None if None in col else float(np.mean(col)), f) for col in vals]
            lines.append(f"| {variant} | {len(rs)} | {name} | " + " | ".join(cells) + " |")
    first = records[0]["variant"]
    for other in partners(records, first):
        cells = ["{:+.2f} [{:+.2f}, {:+.2f}]".format(*paired_cm(records, first, other, [c])) for c in conds]
        lines.append(f"| {first} - {other} | paired | chunk cm | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n" + phase_table(records, first)


def partners(records, first):
    """The other variants that share a training seed with `first` (so that they pair)."""
    seeds = lambda v: {r["seed"] for r in records if r["variant"] == v}
    return [v for v in dict.fromkeys(r["variant"] for r in records) if v != first and seeds(v) & seeds(first)]


def phase_table(records, first):
    """Markdown: the paired chunk-error differences by the scripted expert's phase, on the clean
    frames and on the seven dimensions' frames pooled."""
    phases = ("approach", "grasp", "move", "drop")
    lines = ["| pair | frames | " + " | ".join(phases) + " |", "|---" * (2 + len(phases)) + "|"]
    for other in partners(records, first):
        for name, conds in (("clean", ["Clean"]), ("7 dimensions", list(DIMENSIONS))):
            cells = ["{:+.2f} [{:+.2f}, {:+.2f}]".format(*paired_cm(records, first, other, conds, ph)) for ph in phases]
            lines.append(f"| {first} - {other} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", nargs="+", required=True, help="policy checkpoints, all of one task")
    ap.add_argument("--data", default="data", help="the cache folder their runs used (their tokenizers)")
    ap.add_argument("--episodes", type=int, default=10, help="scripted episodes per condition")
    ap.add_argument("--seed", type=int, default=tasks.TEST_SEED0, help="first episode seed (held out)")
    ap.add_argument("--out", default="results/latent_probe", help="writes <out>.json and <out>.md")
    args = ap.parse_args(argv)
    loaded = [load_policy(p) for p in args.checkpoint]
    trained_on = {ck["meta"]["task"] for _, ck in loaded}
    if len(trained_on) != 1:
        raise SystemExit(f"checkpoints of several tasks {sorted(trained_on)}: probe one task at a time")
    task = trained_on.pop()
    oats = [find_tokenizer(p, args.data)[0] if p.latent else None for p, _ in loaded]
    horizon = max([p.cfg.horizon for p, _ in loaded] + [o.cfg.horizon for o in oats if o is not None])
    records = [{**checkpoint_record(path, ck), "variant": p.cfg.variant, "seed": ck["meta"]["run"]["seed"], "conditions": {}}
               for path, (p, ck) in zip(args.checkpoint, loaded)]
    for cond in ("Clean", *DIMENSIONS):
        frames = probe_frames(task, SUITE[cond] or None, args.episodes, args.seed, horizon)
        for rec, (p, _), oat in zip(records, loaded, oats):
            rec["conditions"][cond] = probe(p, oat, frames)
        print(f"probe: {cond}: {len(frames)} frames", flush=True)
    md = table(records)
    print(md)
    write_tables(os.path.dirname(args.out) or ".", os.path.basename(args.out),
                 {"seed0": args.seed, "episodes": args.episodes, "records": records}, md)


if __name__ == "__main__":
    main()
