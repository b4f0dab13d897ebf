"""Sim benchmark: scripted-expert success over many seeds, env steps/s with and without
cameras, and scripted-demo episodes per minute. Run: python benchmarks/bench_sim.py
--perturb: instead, the expert's success under each perturbation at severity 1 (test ranges)
and in the plus training scenes, on test seeds. --chains: instead, the expert on the chain
world's chains (test seeds) until every subtask kind has --seeds tries: success per kind."""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np  # noqa: E402

import sim_ur7e as S  # noqa: E402
from world import perturbations, tasks  # noqa: E402
from world.scene import dh_forward  # noqa: E402
from world.scripted import run_expert  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=200, help="episodes per task for the expert success rate")
    ap.add_argument("--noise", type=float, default=0.005, help="expert action noise (as used for demos)")
    ap.add_argument("--chains", action="store_true", help="expert success per subtask kind on chains (no cameras)")
    ap.add_argument("--perturb", action="store_true", help="expert success per perturbation dimension (no cameras)")
    ap.add_argument("--dims", nargs="*", default=list(S.PERTURBATIONS + perturbations.EVAL_ONLY) + ["plus"],
                    help="with --perturb: which conditions ('plus' = the plus training scenes)")
    ap.add_argument("--tasks", nargs="*", default=list(S.TASKS), choices=S.TASKS, help="with --perturb: which tasks")
    args = ap.parse_args()
    if args.perturb:
        return expert_under_perturbations(args)
    if args.chains:
        return expert_on_chains(args)
    for task in S.TASKS:
        for render in (True, False):
            env = S.UR7eEnv(task, render=render)
            n = args.seeds if render else min(args.seeds, 50)
            wins, steps, t0 = 0, 0, time.perf_counter()
            for seed in range(n):
                ex = S.ScriptedExpert(env, noise=args.noise, seed=seed)
                (_, info), = run_expert(env, ex, seed)
                wins += info["success"]
                steps += info["steps"]
            dt = time.perf_counter() - t0
            cams = f"two {env.cfg.image_size}px cameras" if render else "no cameras"
            print(f"{task:10s} {cams:18s} expert success {wins}/{n} = {wins / n:.1%}  "
                  f"{steps / dt:.0f} env steps/s  {60 * n / dt:.0f} episodes/min  mean length {steps / n:.1f}")
            env.close()
    env = S.UR7eEnv("stack", render=False)
    rng, worst = np.random.default_rng(0), 0.0
    for _ in range(1000):
        q = rng.uniform(-np.pi, np.pi, 6)
        worst = max(worst, np.abs(env.flange_in_base(q)[0] - dh_forward(q)[:3, 3]).max())
    print(f"FK vs UR DH table, 1000 random configurations: max position error {worst * 1000:.2e} mm")


def expert_on_chains(args):
    """Chains on test seeds until each kind has been tried args.seeds times (a chain stops at
    its first failure, as in evaluation)."""
    env, counts, lengths, seed = S.UR7eEnv("chain", render=False), {}, [], tasks.TEST_SEED0
    while len(counts) < 3 or min(t for _, t in counts.values()) < args.seeds:
        done = run_expert(env, S.ScriptedExpert(env, noise=args.noise, seed=seed), seed)
        for kind, info in done:
            n, t = counts.get(kind, (0, 0))
            counts[kind] = (n + info["success"], t + 1)
        lengths.append(sum(i["success"] for _, i in done))
        seed += 1
    for kind, (n, t) in counts.items():
        print(f"chain world {kind:10s} expert success {n}/{t} = {n / t:.1%}")
    print(f"{len(lengths)} chains (noise {args.noise}): average length {np.mean(lengths):.3f} of 5, "
          f"all five done {np.mean(np.array(lengths) == 5):.1%}")


def expert_under_perturbations(args):
    """The scripted expert reads the true state, so only robot_init, layout and grounding can
    change what it does; the rest are checked too, as a guard."""
    for task in args.tasks:
        for dim in args.dims:
            env = S.UR7eEnv(task, perturb="plus" if dim == "plus" else {dim: 1.0}, render=False)
            seeds = range(tasks.TEST_SEED0, tasks.TEST_SEED0 + args.seeds)
            wins = sum(run_expert(env, S.ScriptedExpert(env, noise=args.noise, seed=s), s)[0][1]["success"]
                       for s in seeds)
            print(f"{task:10s} {dim:11s} expert success {wins}/{len(seeds)} = {wins / len(seeds):.1%}", flush=True)
            env.close()


if __name__ == "__main__":
    main()
