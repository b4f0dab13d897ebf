"""Closed-loop rollouts of a policy on held-out seeds, single tasks and chains, in one step loop
(`rollout`), and what they measure: success with a Wilson interval, per-episode outcomes, the
gate profile by task phase, the CALVIN chain table, ms per action chunk and how far the first
chunk moves when an input is swapped. eval.py is the command line around it; train.py's closing
check and the benchmarks call `evaluate` and `evaluate_chains` directly.

Chains follow CALVIN's protocol (Mees et al., arXiv 2112.03227): five distinct subtasks sampled
from the chain world's symbolic model (world/tasks.py), no kind twice in a row, the robot reset
only at the chain's start, the scene carried over, each subtask the sim's step budget, and a
stop at the first failure; reported are the shares of chains that finish 1..5 subtasks and the
average length (their sum).

Shapes: B episodes stepped together (one inference batch), K latent tokens, C latent dim,
H chunk, A action dim.
"""
import math
import time
from collections import deque

import numpy as np
import torch

import sim_ur7e
from progress import Progress
from world import tasks

TEST_SEED0 = tasks.TEST_SEED0


def wilson(k, n, z=1.96):
    """95% Wilson score interval for k successes out of n."""
    if n == 0:
        return 0.0, 0.0
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, c - h), min(1.0, c + h)


@torch.no_grad()
def rollout(policy, envs, seed0, keep_frames=False, on_step=None, z_source=None):
    """The policy's one closed-loop loop: an episode per environment on seeds seed0, seed0 + 1, ...,
    side by side with batched inference; in the chain world an episode is a chain, its subtasks
    one after the other in one scene until the first failure. Each environment keeps its own
    queue of its chunk's first n_action_steps actions (CACPolicy.select_action's queue, kept here
    to profile each chunk's gates by phase, and so that a chain's next instruction is planned at
    once). The queues that run empty are refilled in one batch, finished episodes' too, so the
    batches, and with them the flow-noise draws, depend on the group only; the noise is seeded by
    seed0, so every suite condition draws the same noise for the same episode.
    z_source: obs_list -> latents (b, K, C) that the expert reads instead of z_hat
    (benchmarks/latent_closed_loop.py). Returns (per environment the final info of every subtask
    tried, gate sums per phase, per environment its frames if keep_frames)."""
    torch.manual_seed(seed0)
    n = len(envs)
    obs = [e.reset(seed=seed0 + j)[0] for j, e in enumerate(envs)]
    live, tried, queues, movie, profile = [True] * n, [[] for _ in envs], [deque() for _ in envs], [[] for _ in envs], {}
    while any(live):
        need = [j for j in range(n) if not queues[j]]
        if need:
            seen = [obs[j] for j in need]
            z = z_source(seen) if z_source else None
            chunk, trace = policy.predict_action_chunk(policy.obs_to_batch(seen), return_stats=True, z=z)
            for k, j in enumerate(need):
                queues[j].extend(chunk[k, :policy.cfg.n_action_steps].cpu().numpy())          # (A,) each
            record_gates(profile, trace, [envs[j].phase for j in need], [not live[j] for j in need])
        for j, e in enumerate(envs):
            act = queues[j].popleft()              # a finished episode's queue keeps pace with its group's
            if not live[j]:
                continue
            if keep_frames:
                movie[j].append(obs[j]["images"])
            obs[j], _, term, trunc, info = e.step(act)
            if term or trunc:                      # a chain's subtask also keeps its states for tasks.failure
                tried[j].append(info if e.chain is None else {**info, "start": e.symbolic, "goal": e.goal_state,
                                                               "end": e.read_state()})
                live[j] = info["success"] and e.chain is not None and len(tried[j]) < len(e.chain)
                if live[j]:                        # a chain's next subtask, in the same scene
                    obs[j] = e.next_subtask()[0]
                    queues[j].clear()
        if on_step:
            on_step(n - sum(live), sum(t[-1]["success"] for t in tried if t))
    return tried, profile, movie


def rollout_group(policy, envs, seed0, keep_frames=False, on_step=None, z_source=None):
    """`rollout` of single-task episodes. Returns (per-episode final infos with where the named
    block ended, gate sums per phase, {"success"/"failure": (seed, frames)})."""
    tried, profile, movie = rollout(policy, envs, seed0, keep_frames, on_step, z_source)
    # How far the named block ended from where it belongs (xy, cm): with the final phase, this
    # tells a failure that carried the block to the wrong place from one that never reached it.
    goal_cm = [100 * float(np.linalg.norm(e.block_pose(e.target)[0][:2] - e.place_target()[:2])) for e in envs]
    results = [{"seed": seed0 + j, **t[-1], "goal_cm": round(cm, 2)} for j, (t, cm) in enumerate(zip(tried, goal_cm))]
    frames = {}
    for r, m in zip(results, movie if keep_frames else []):
        frames.setdefault("success" if r["success"] else "failure", (r["seed"], m))
    return results, profile, frames


def run_groups(policy, task, perturb, grps, keep_frames=False, bar=None):
    """rollout_group() on each (first seed, size) group, reusing the environments: a new one
    pays for its renderer at its first reset (~0.25 s)."""
    envs = [sim_ur7e.UR7eEnv(task, perturb=perturb) for _ in range(max(n for _, n in grps))]
    parts = []
    for s, n in grps:
        before, wins = sum(len(p[0]) for p in parts), sum(r["success"] for p in parts for r in p[0])
        on_step = bar and (lambda d, w: bar.update(before + d, f"{wins + w} successes"))
        parts.append(rollout_group(policy, envs[:n], s, keep_frames, on_step))
    for e in envs:
        e.close()
    return parts


def summarise(parts, seed0):
    """One condition's metrics from its groups' rollout_group() outputs, in any order."""
    parts = sorted(parts, key=lambda part: part[0][0]["seed"])
    results, profile, frames = [r for part in parts for r in part[0]], {}, {}
    for _, prof, fr in parts:
        for ph, d in prof.items():
            acc = profile.setdefault(ph, {"gate": 0.0, "strength": 0.0, "n": 0})
            for key in acc:
                acc[key] = acc[key] + d[key]
        for kind, f in fr.items():
            frames.setdefault(kind, f)
    k = sum(r["success"] for r in results)
    lo, hi = wilson(k, len(results))
    return {"episodes": len(results), "success": k / len(results), "ci95": [lo, hi], "seed0": seed0,
            "task_score": float(np.mean([r["task_score"] for r in results])),
            "mean_length": float(np.mean([r["steps"] for r in results])), "frames": frames,
            "outcomes": [{k: r[k] for k in ("seed", "success", "task_score", "steps", "phase", "goal_cm")}
                         for r in results],
            "gate_profile": {ph: {"gate": (d["gate"] / d["n"]).tolist(), "strength": (d["strength"] / d["n"]).tolist(),
                                  "chunks": d["n"]} for ph, d in profile.items()}}


def groups(episodes, seed0, lockstep):
    """(first seed, size) of each group of `lockstep` episodes."""
    return [(seed0 + s, min(lockstep, episodes - s)) for s in range(0, episodes, lockstep)]


def evaluate(policy, task, episodes=100, seed0=TEST_SEED0, perturb=None, lockstep=25, keep_frames=False,
             progress=True):
    """Roll `episodes` episodes on seeds seed0, seed0 + 1, ... in this process, `lockstep` at a
    time (one inference batch). Returns aggregate metrics, per-episode outcomes and, if asked,
    the frames of one success and one failure."""
    bar = Progress(f"eval {task}", episodes, enabled=progress)
    return summarise(run_groups(policy, task, perturb, groups(episodes, seed0, lockstep), keep_frames, bar), seed0)


def evaluate_chains(policy, n_chains=100, seed0=TEST_SEED0, lockstep=25, perturb=None, progress=True):
    """n_chains chains on seeds seed0, ..., `lockstep` at a time: the success rate after 1..5
    subtasks, the average length, and every chain's record."""
    envs = [sim_ur7e.UR7eEnv("chain", perturb=perturb) for _ in range(min(lockstep, n_chains))]
    bar, recs = Progress("chains", n_chains, enabled=progress), []
    for s in range(0, n_chains, lockstep):
        group = envs[:min(lockstep, n_chains - s)]
        tried = rollout(policy, group, seed0 + s)[0]
        recs += [{"seed": seed0 + s + j, "chain": [list(sub) for sub in e.chain], "instructions": [i["instruction"] for i in t],
                  "steps": [i["steps"] for i in t], "completed": sum(i["success"] for i in t),
                  "failure": None if t[-1]["success"] else tasks.failure(t[-1]["start"], t[-1]["goal"], t[-1]["end"],
                                                                         tuple(e.chain[len(t) - 1]))}
                 for j, (e, t) in enumerate(zip(group, tried))]
        bar.update(len(recs), f"average length {np.mean([r['completed'] for r in recs]):.2f}")
    for e in envs:
        e.close()
    done = np.array([r["completed"] for r in recs])
    rates = [float((done >= k).mean()) for k in range(1, tasks.CHAIN_LENGTH + 1)]
    kinds = {k: [0, 0] for k in tasks.KINDS}                 # per subtask kind: [successes, tries]
    why = {k: dict.fromkeys(tasks.FAILURES, 0) for k in tasks.KINDS}     # per kind: its failures by cause
    for r in recs:
        for i, sub in enumerate(r["chain"][:len(r["steps"])]):
            kinds[sub[0]][0] += i < r["completed"]
            kinds[sub[0]][1] += 1
        if r["failure"]:
            why[r["chain"][r["completed"]][0]][r["failure"]] += 1
    return {"chains": len(recs), "seed0": seed0, "rates": rates, "avg_len": float(sum(rates)),
            "by_kind": {k: (n / t if t else None, t) for k, (n, t) in kinds.items()}, "failures": why, "records": recs}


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


def record_gates(profile, trace, phases, done):
    """Accumulate gate mean and ||g*u||/||x|| per (phase, flow step, layer) (paper Figs. 4-5)."""
    for j, ph in enumerate(phases):
        if done[j]:
            continue
        d = profile.setdefault(ph, {"gate": 0.0, "strength": 0.0, "n": 0})
        for key in ("gate", "strength"):
            d[key] = d[key] + np.array([[s[key][j].item() for s in step] for step in trace])  # (steps, layers)
        d["n"] += 1


def chunk_ms(policy, task, reps=20):
    """Wall-clock ms for one action chunk (VLM once + Euler steps with the KV cache), batch 1."""
    env = sim_ur7e.UR7eEnv(task)
    obs, _ = env.reset(seed=TEST_SEED0)
    env.close()
    batch = policy.obs_to_batch([obs])
    for _ in range(3):
        policy.predict_action_chunk(batch)
    t0 = time.perf_counter()
    for _ in range(reps):
        policy.predict_action_chunk(batch)
    return 1000 * (time.perf_counter() - t0) / reps


@torch.no_grad()
def sensitivity(policy, task, n=32, seed0=TEST_SEED0):
    """Does the policy look? Mean shift (cm) of the first chunk's xy path on n held-out first
    frames when one input is swapped with another episode's, next to the shift from a new
    flow-noise seed. A policy that ignores its cameras moves more with the noise than with
    the images (a low loss can hide exactly this: docs/EXPERIMENTS.md, the prototype)."""
    env = sim_ur7e.UR7eEnv(task)
    obs = [env.reset(seed=seed0 + i)[0] for i in range(n)]
    env.close()
    batch = policy.obs_to_batch(obs)
    roll = torch.roll(torch.arange(n), 1)

    def path(b, seed=0):
        torch.manual_seed(seed)
        return policy.predict_action_chunk(b)[..., :2]                         # (n, H, 2)
    base, out = path(batch), {}
    for name, cam in (("front", 0), ("wrist", 1)):
        images = batch["images"].clone()
        images[:, cam] = images[roll, cam]
        out[name] = {**batch, "images": images}
    out["instruction"] = {**batch, "text": batch["text"][roll]}
    shift = {k: 100 * (path(b) - base).norm(dim=-1).mean().item() for k, b in out.items()}
    shift["noise"] = 100 * (path(batch, seed=1) - base).norm(dim=-1).mean().item()
    return shift
