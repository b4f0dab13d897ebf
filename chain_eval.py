"""Chains of five instructions in one scene, the CALVIN protocol (Mees et al., arXiv 2112.03227):

    python eval.py --chains 100 --checkpoint out/all_cac/ckpt.pt

Each chain is five distinct subtasks sampled from the chain world's symbolic model
(chains.py), no kind twice in a row. The robot is reset only at the chain's start, the scene
carries over from one subtask to the next, each subtask gets the sim's step budget
(UR7eEnv.max_steps), and the chain stops at its first failure. Reported: the share of chains
that finish 1..5 subtasks and the average length (their sum), with per-chain records.

Shapes: B chains stepped together (one inference batch), A action dim.
"""
from collections import deque

import numpy as np
import torch

import chains
import sim_ur7e
from progress import Progress


@torch.no_grad()
def rollout_chains(policy, envs, seed0):
    """One chain per environment on seeds seed0, seed0 + 1, ..., side by side. Each chain keeps
    its own queue of actions, so a new instruction is planned at once, never after the old
    one's chunk. The flow noise is seeded by seed0 (pairs variants on the same chains)."""
    torch.manual_seed(seed0)
    n = len(envs)
    obs = [e.reset(seed=seed0 + j)[0] for j, e in enumerate(envs)]
    queues, live = [deque() for _ in envs], [True] * n
    recs = [{"seed": seed0 + j, "chain": [list(s) for s in e.chain], "instructions": [e.instruction],
             "steps": [], "completed": 0} for j, e in enumerate(envs)]
    while any(live):
        need = [j for j in range(n) if live[j] and not queues[j]]
        if need:
            chunk = policy.predict_action_chunk(policy.obs_to_batch([obs[j] for j in need])).cpu().numpy()  # (b, H, A)
            for k, j in enumerate(need):
                queues[j].extend(chunk[k, :policy.cfg.n_action_steps])
        for j, e in enumerate(envs):
            if not live[j]:
                continue
            obs[j], _, term, trunc, info = e.step(queues[j].popleft())
            if not (term or trunc):
                continue
            queues[j].clear()
            recs[j]["steps"].append(info["steps"])
            recs[j]["completed"] += bool(info["success"])
            if not info["success"] or recs[j]["completed"] == chains.CHAIN_LENGTH:
                live[j] = False
            else:
                obs[j] = e.next_subtask()[0]
                recs[j]["instructions"].append(e.instruction)
    return recs


def evaluate_chains(policy, n_chains=100, seed0=sim_ur7e.TEST_SEED0, lockstep=25, perturb=None, progress=True):
    """n_chains chains on seeds seed0, ..., `lockstep` at a time: the success rate after 1..5
    subtasks, the average length, and every chain's record."""
    envs = [sim_ur7e.UR7eEnv("chain", perturb=perturb) for _ in range(min(lockstep, n_chains))]
    bar, recs = Progress("chains", n_chains, enabled=progress), []
    for s in range(0, n_chains, lockstep):
        recs += rollout_chains(policy, envs[:min(lockstep, n_chains - s)], seed0 + s)
        bar.update(len(recs), f"average length {np.mean([r['completed'] for r in recs]):.2f}")
    for e in envs:
        e.close()
    done = np.array([r["completed"] for r in recs])
    rates = [float((done >= k).mean()) for k in range(1, chains.CHAIN_LENGTH + 1)]
    kinds = {k: [0, 0] for k in chains.KINDS}                 # per subtask kind: [successes, tries]
    for r in recs:
        for i, sub in enumerate(r["chain"][:len(r["steps"])]):
            kinds[sub[0]][0] += i < r["completed"]
            kinds[sub[0]][1] += 1
    return {"chains": len(recs), "seed0": seed0, "rates": rates, "avg_len": float(sum(rates)),
            "by_kind": {k: (n / t if t else None, t) for k, (n, t) in kinds.items()}, "records": recs}


def chain_table(rows):
    """The paper's CALVIN table (tasks completed in a row, average length) as Markdown; rows:
    (name, evaluate_chains result). The paper's D->D rows (CAC-VLA, Table 3) stand beside it."""
    lines = ["| policy | chains | 1 | 2 | 3 | 4 | 5 | Avg. Len. |", "|---|---|---|---|---|---|---|---|"]
    for name, r in rows:
        lines.append(f"| {name} | {r['chains']} | " + " | ".join(f"{x:.1%}" for x in r["rates"])
                     + f" | {r['avg_len']:.3f} |")
    lines += ["| paper: CAC-VLA (CALVIN D->D) | - | 91.5% | 84.6% | 78.3% | 72.9% | 67.1% | 3.944 |",
              "| paper: pi0.5 (CALVIN D->D) | - | 89.8% | 79.7% | 72.2% | 64.4% | 57.8% | 3.639 |"]
    return "\n".join(lines)
