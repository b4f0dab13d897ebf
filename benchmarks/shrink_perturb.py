"""The warm-start control for stage one: is it what the pretrained VLM learnt that costs the robot
its robustness, or merely that the robot stage starts from trained weights?

    python benchmarks/shrink_perturb.py pretrained runs/pre/shrink_perturb
    python benchmarks/ablation.py --levers stack --only stack/cac/pre_shrink_perturb/s0

Warm-started networks fit as well as fresh ones and generalise worse; shrinking the warm weights
toward zero and adding noise closes most of that gap (Ash & Adams, "On warm-starting neural network
training", arXiv 1910.08475). Here the noise is a fresh init of the same VLM, so each tensor
becomes  shrink * pretrained + perturb * fresh,  which keeps every tensor's kind of values (a
LayerNorm gain stays near one at 0.5 / 0.5) and shrinks what stage one grew. The result is a
pretrained folder like pretrain.py's (config.json, model.safetensors, card.json), so train.py
--vlm-init reads it unchanged.
"""
import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from checkpoint import git_commit, load_pretrained, pretrained_config, save_pretrained, shared_state  # noqa: E402
from vlm import VLM  # noqa: E402


def shrink_perturb(source, out, shrink=0.5, perturb=0.5, seed=0):
    """Write `out` from the pretrained folder `source`: every shared tensor shrink * theirs +
    perturb * a fresh init's (torch seed `seed`). -> the names of the tensors it mixed."""
    cfg = pretrained_config(source)
    torch.manual_seed(seed)
    fresh = shared_state(VLM(cfg))
    vlm = VLM(cfg)
    names = load_pretrained(vlm, source)
    with torch.no_grad():
        state = vlm.state_dict()
        for k in names:
            if state[k].is_floating_point():          # an integer buffer (a count) is not a weight
                state[k].copy_(shrink * state[k] + perturb * fresh[k])
    save_pretrained(vlm, out, {"source": os.path.relpath(source), "shrink": shrink, "perturb": perturb,
                               "seed": seed, "commit": git_commit(), "command": "python " + " ".join(sys.argv)})
    return names


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", help="a pretrained folder (pretrain.py's pretrained/ or another it wrote)")
    ap.add_argument("out", help="the folder to write")
    ap.add_argument("--shrink", type=float, default=0.5, help="the pretrained weights' factor")
    ap.add_argument("--perturb", type=float, default=0.5, help="the fresh init's factor")
    ap.add_argument("--seed", type=int, default=0, help="torch seed of the fresh init")
    args = ap.parse_args(argv)
    names = shrink_perturb(args.source, args.out, args.shrink, args.perturb, args.seed)
    print(f"{args.out}: {len(names)} tensors, {args.shrink} x {args.source} + {args.perturb} x a fresh init")


if __name__ == "__main__":
    main()
