"""How many tokenizer steps the OAT needs: held-out reconstruction error and time against steps.

    python benchmarks/oat_steps.py --task stack --steps 500 750 1500

Builds (or loads from --data) the same demos `train.py` would, then trains a fresh OAT for
each step count exactly as `train.py --oat-steps N` does (same seed, same held-out last 10%
of frames, same schedule over N steps) into a scratch folder, so no cache of the real runs
is touched or reused. Prints, per step count, the seconds it took and the held-out MSE of
the decode at each prefix length k (normalised action units; train.py prints the same
line). Choose the count on these numbers and then on closed-loop success: a tokenizer that
reconstructs as well is only a necessary condition.
"""
import argparse
import os
import re
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import torch  # noqa: E402

import demos  # noqa: E402
import train  # noqa: E402
from progress import machine_line  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="stack", help="sim task whose demos are tokenised")
    p.add_argument("--steps", type=int, nargs="+", default=[500, 750, 1000, 1500], help="tokenizer step counts")
    p.add_argument("--data", default="data", help="demo cache folder (shared with train.py)")
    p.add_argument("--train-args", default="", help="extra train.py flags that shape the demos, e.g. '--seed 1'")
    a = p.parse_args(argv)
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    print(f"machine: {machine_line()}")
    lines = []
    with tempfile.TemporaryDirectory() as scratch:
        for steps in a.steps:
            args = train.parse_args(["--task", a.task, "--data", a.data, "--oat-steps", str(steps)]
                                    + a.train_args.split())
            data, key = demos.load_or_make_demos(args, print)
            policy, chunks, masks = train.build_policy(args, data, torch.device("cpu"))
            args.data = scratch                          # train, never load: the scratch folder is empty
            t0, logged = time.time(), []
            train.train_oat(chunks, masks, policy.normalizer, args, f"bench{steps}", torch.device("cpu"),
                            logged.append)
            mse = next(m for m in logged if "held-out MSE" in m)
            lines.append(f"{steps:>6} steps {time.time() - t0:6.0f} s  "
                         + re.search(r"\{[^}]*\}", mse).group(0))
            print(lines[-1], flush=True)
    print("\nsteps, seconds (training + held-out check), held-out MSE by prefix k:")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
