"""Where a --task all policy's training data and training loss go, by subtask kind and phase.

The chains issue asks whether stacking fails because the one policy sees too little of it or
fits it worse. This reads a `--task all` checkpoint, rebuilds its demos and tokenizer from the
cache (train.py's own functions, the checkpoint's settings), and prints per subtask kind
(tasks.KINDS) and phase (approach, grasp, move, drop):
- the share of training frames and episodes, and the mean episode length;
- the EMA policy's losses (L_act, L_align, L_ground) on batches drawn from that kind's frames
  alone, with train.py's augmentation; mean and standard error over the batches.

    python benchmarks/chain_losses.py runs/diag/all_cac_s0/all_cac/ckpt.pt --batches 40

The losses are on training frames: they say how well each kind is fitted, not how it generalises.
"""
import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import train  # noqa: E402
from checkpoint import load_policy  # noqa: E402
from demos import get_batch, load_or_make_demos, relative_chunks, training_tensors  # noqa: E402
from world import tasks  # noqa: E402

PHASES = ("approach", "grasp", "move", "drop")
TERMS = ("l_act", "l_align", "l_ground")


def run_args(ck, data_dir):
    """train.py's arguments as the checkpoint's run recorded them (settings this code no longer has are skipped)."""
    run = ck["meta"]["run"]
    args = train.parse_args(["--task", ck["meta"]["task"], "--data", data_dir])
    for k, v in run.items():
        if hasattr(args, k):
            setattr(args, k, v)
    return args


def losses_on(policy, tensors, frames, batches, batch_size, seed):
    """{term: (mean, standard error)} over `batches` batches drawn from `frames` (with replacement)."""
    g = torch.Generator().manual_seed(seed)
    got = {t: [] for t in TERMS}
    policy.train()                                       # training's memory noise and sampling of t, EMA weights
    with torch.no_grad():
        for _ in range(batches):
            i = frames[torch.randint(len(frames), (batch_size,), generator=g)]
            info, _ = policy(get_batch(tensors, i, g, torch.device("cpu")))
            for t in TERMS:
                if info[t] is not None:
                    got[t].append(float(info[t]))
    return {t: (float(np.mean(v)), float(np.std(v) / max(1, len(v) - 1) ** 0.5)) for t, v in got.items() if v}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="a train.py --task all checkpoint")
    ap.add_argument("--data", default="data", help="demo and tokenizer cache (train.py's --data)")
    ap.add_argument("--batches", type=int, default=40, help="batches per kind (and per kind and phase)")
    ap.add_argument("--batch-size", type=int, default=64, help="frames per batch")
    args = ap.parse_args(argv)
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    torch.manual_seed(0)
    policy, ck = load_policy(args.checkpoint)
    if ck["meta"]["task"] != "all":
        sys.exit(f"chain_losses: {args.checkpoint} learnt {ck['meta']['task']}; this reads --task all policies")
    targs = run_args(ck, args.data)
    data, key = load_or_make_demos(targs, print)
    chunks, masks = relative_chunks(data, policy, train.CHUNK)
    z_chunks, z_masks = ((chunks, masks) if targs.latent_horizon == train.CHUNK
                         else relative_chunks(data, policy, targs.latent_horizon))
    oat = train.train_oat(z_chunks, z_masks, policy.normalizer, targs, key, torch.device("cpu"), print)
    tensors = training_tensors(data, policy, oat, chunks, masks, z_chunks, torch.device("cpu"))
    kind = np.asarray(data["kinds"])[data["episode"]]                       # (N,) each frame's subtask kind
    phase = np.asarray(data["phase"])
    n, eps = len(kind), np.asarray(data["kinds"])
    print(f"{n} training frames, {len(eps)} subtask episodes; losses on {args.batches} batches of "
          f"{args.batch_size} a row (mean +- standard error)\n")
    print("| kind | phase | frames | episodes | mean length | " + " | ".join(TERMS) + " |")
    print("|---|---|---|---|---|" + "---|" * len(TERMS))
    for k in tasks.KINDS:
        rows = [("all", kind == k)] + [(p, (kind == k) & (phase == j)) for j, p in enumerate(PHASES)]
        for name, sel in rows:
            frames = torch.from_numpy(np.nonzero(sel)[0])
            if len(frames) == 0:
                continue
            got = losses_on(policy, tensors, frames, args.batches, args.batch_size, seed=len(frames))
            n_eps = int((eps == k).sum())
            extra = (f"{n_eps} ({n_eps / len(eps):.0%}) | {sel.sum() / n_eps:.1f}" if name == "all" else " | ")
            print(f"| {k} | {name} | {sel.sum()} ({sel.sum() / n:.0%}) | {extra} | "
                  + " | ".join(f"{got[t][0]:.4f} +- {got[t][1]:.4f}" if t in got else "-" for t in TERMS) + " |",
                  flush=True)


if __name__ == "__main__":
    main()
