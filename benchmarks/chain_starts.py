"""Why later subtasks of a chain fail more often: the policy's own leftovers, or later scenes as such?

In a chain every subtask after the first starts wherever the policy's last one left the arm and
the blocks. The chain diagnosis (docs/EXPERIMENTS.md) found every kind ~20 points below its
first-subtask rate there. This separates two causes. For each chain seed and each position k
(1-5), the scripted expert runs subtasks 1..k-1 and the policy then runs subtask k alone, from the
expert's end: the same instruction and goal as in the policy's own chain (the chain's words and
goal spots come from their own stream), but a scene and arm pose of the kind the demos show.
- if the policy scores at later positions about as well as at the first, the drop in its own
  chains comes from what its earlier subtasks leave behind (blocks set down off-centre, a grip);
- if it scores as low as in its own chains, later-chain scenes are hard as such (towers, blocks
  moved), even when made by the expert.
Position 1 is the control: no prefix, the policy's own first subtask.

    python benchmarks/chain_starts.py runs/diag/all_cac/ckpt.pt --chains 100 --seed 500000

Writes results/chain_starts.json (per chain seed and position: the kind and the outcome).
"""
import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import sim_ur7e  # noqa: E402
from checkpoint import load_policy  # noqa: E402
from progress import machine_line  # noqa: E402
from rollout import rollout, wilson  # noqa: E402
from world.scripted import run_expert  # noqa: E402
from world.tasks import CHAIN_LENGTH, KINDS  # noqa: E402


class _Reached(Exception):
    """Raised inside run_expert once the chain reaches the subtask the policy is to run."""


class ExpertPrefix:
    """A chain-world env whose reset(seed) lets the expert do subtasks 1..k-1 of the chain of
    `seed` and hands over at the start of subtask k; the policy's episode is that one subtask.
    Everything else is the wrapped env's, so `rollout` runs it like any chain."""

    def __init__(self, env, seed, k):
        self.env, self.seed, self.k, self.ready = env, seed, k, False

    def __getattr__(self, name):
        return getattr(self.env, name)

    @property
    def chain(self):
        return self.env.chain[self.k - 1:self.k]            # one subtask: rollout stops after it

    def reset(self, seed=None):
        """The chain of self.seed (rollout's seed is ignored), the expert's prefix, then subtask k's
        observation; self.ready is False if the expert failed first (the record is left out)."""
        env, start = self.env, {}

        def hand_over(obs):
            if env.subtask == self.k - 1:
                start["obs"] = obs
                raise _Reached
        try:
            run_expert(env, sim_ur7e.ScriptedExpert(env, noise=0.005, seed=self.seed), self.seed, hand_over)
        except _Reached:
            self.ready = True
            return start["obs"], {}
        self.ready = False
        return env.reset(seed=self.seed)                    # a placeholder episode, never counted


def run(policy, seeds, lockstep=25):
    """[{seed, position, kind, success}] for every chain seed and position whose prefix the expert
    finished, `lockstep` policy episodes side by side."""
    jobs = [(s, k) for s in seeds for k in range(1, CHAIN_LENGTH + 1)]
    envs = [sim_ur7e.UR7eEnv("chain") for _ in range(min(lockstep, len(jobs)))]
    out = []
    for i in range(0, len(jobs), lockstep):
        group = [ExpertPrefix(e, s, k) for e, (s, k) in zip(envs, jobs[i:i + lockstep])]
        tried = rollout(policy, group, seeds[0] + i)[0]
        out += [{"seed": g.seed, "position": g.k, "kind": g.kind, "success": bool(t[-1]["success"])}
                for g, t in zip(group, tried) if g.ready]
        print(f"chain_starts: {min(i + lockstep, len(jobs))}/{len(jobs)} episodes", flush=True)
    for e in envs:
        e.close()
    return out


def table(records):
    """Markdown: per kind, the success at position 1 and at positions 2-5 (Wilson 95%)."""
    def rate(rs):
        if not rs:
            return "-"
        k = sum(r["success"] for r in rs)
        lo, hi = wilson(k, len(rs))
        return f"{k / len(rs):.0%} [{lo:.0%}, {hi:.0%}] of {len(rs)}"
    lines = ["| kind | first subtask (no prefix) | later subtasks, after the expert's prefix |", "|---|---|---|"]
    for kind in KINDS:
        rs = [r for r in records if r["kind"] == kind]
        lines.append(f"| {kind} | {rate([r for r in rs if r['position'] == 1])} | "
                     f"{rate([r for r in rs if r['position'] > 1])} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="a train.py --task all checkpoint (or its save_pretrained folder)")
    ap.add_argument("--chains", type=int, default=100, help="chain seeds; each gives up to 5 episodes")
    ap.add_argument("--seed", type=int, default=500_000, help="first chain seed (validation: 5 x 10^5)")
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "chain_starts.json"), help="records")
    args = ap.parse_args(argv)
    if args.seed < 500_000 or args.chains < 1:
        sys.exit("chain_starts: --seed must be a validation or test seed (>= 500000) and --chains >= 1")
    policy, ck = load_policy(args.checkpoint)
    if ck["meta"]["task"] != "all":
        sys.exit(f"chain_starts: {args.checkpoint} learnt {ck['meta']['task']}; it needs a --task all checkpoint")
    print(f"machine: {machine_line()}", flush=True)
    records = run(policy, list(range(args.seed, args.seed + args.chains)))
    print(table(records))
    rec = {"checkpoint": args.checkpoint, "commit": ck.get("commit"), "seed0": args.seed, "chains": args.chains,
           "records": records}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out + ".tmp", "w") as f:
        json.dump(rec, f, indent=0)
    os.replace(args.out + ".tmp", args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
