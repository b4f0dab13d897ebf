"""Closed loop: does reading z_hat help or hurt a trained policy under a perturbation?

The same checkpoint rolled out on the same episodes and flow noise (suite conditions, test
ranges) as deployed and with one intervention on its latent path at inference:
- cut: every CAC layer in mode "none", the expert skips its cross-attention to phi_c(z_hat).
  A distribution shift for an expert trained with the path: a drop says it relies on it.
- swapped: the expert reads the z_hat of another episode of the lock-stepped group (rolled by
  one; groups of two or more), the rest of the policy its own inputs. A drop says the expert
  reads what z_hat says, not just that it is there.
- clean-view: the expert reads the z_hat that the VLM computes from the *unperturbed* view of
  the same physical state (a clean twin of each environment, synced before every chunk,
  renders it), while everything else sees the perturbed view. Visual dimensions only
  (camera, lighting, background, noise). A rise says that the latent path's sensitivity to
  the perturbation is what costs the episodes.
- held-gate: every CAC layer's gate is replaced by its mean per Euler step (channel-wise), measured
  on calibration episodes one at a time (seeds after the evaluated range, so no finished episode
  of a lock-stepped batch counts). The gate keeps its schedule over flow time and no longer reads
  the context x, which is what Sec. 3.3 says it is for. A rise says the context reading costs
  episodes; no change says it does no work there.

    python benchmarks/latent_closed_loop.py --checkpoint out/stack_cac/ckpt.pt --conditions Background Camera

Writes <out>.json (per-episode outcomes) and <out>.md; given checkpoints of two or more training
seeds, the table ends with the seed-level t-interval of each intervention's change.
"""
import argparse
import os
import sys
from dataclasses import replace

import mujoco
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from paired import paired_difference, seed_t_interval  # noqa: E402
import sim_ur7e  # noqa: E402
from eval import SUITE, checkpoint_record, refuse_training_seeds, write_tables  # noqa: E402
from rollout import TEST_SEED0, groups, rollout_group  # noqa: E402
from checkpoint import load_policy  # noqa: E402

VISUAL = ("camera", "lighting", "background", "noise")     # a clean twin can render the same state


def cut_latent_path(policy):
    """Every CAC layer of the expert in mode 'none' (CACLayer.forward returns x unchanged)."""
    for layer in policy.expert.layers:
        layer.cac.cfg = replace(layer.cac.cfg, mode="none")
    return policy


class LatentSource:
    """The latents `policy`'s expert reads instead of its own z_hat (eval.rollout_group's z_source): another
    episode's ("swapped") or those of the clean view ("clean-view": before every chunk each
    environment's physical state is copied into an unperturbed twin, which renders the images
    the VLM's latent queries see)."""

    def __init__(self, policy, envs, mode):
        self.policy, self.envs, self.mode = policy, envs, mode
        self.twins = [sim_ur7e.UR7eEnv(env.task) for env in envs] if mode == "clean-view" else []
        for twin in self.twins:
            twin.reset(seed=0)

    def clean_obs(self, n):
        out = []
        for env, twin in zip(self.envs[:n], self.twins):
            twin.data.qpos[:], twin.data.qvel[:] = env.data.qpos, env.data.qvel
            if env.task == "pick_place":            # the basket is placed per seed, in the model
                basket = env.model.body("basket").id
                twin.model.body_pos[basket] = env.model.body_pos[basket]
            twin.instruction = env.instruction
            mujoco.mj_forward(twin.model, twin.data)
            out.append(twin._obs())
        return out

    @torch.no_grad()
    def __call__(self, obs_list):
        p = self.policy
        b = p.obs_to_batch(self.clean_obs(len(obs_list)) if self.mode == "clean-view" else obs_list)
        z = p.vlm(b["images"], b["text"], b["state"])["z_hat"]                                # (B, K, C)
        return z.roll(1, 0) if self.mode == "swapped" else z


class HeldGate:
    """Stands in for one CAC layer's gate(xn) (an instance attribute shadows the method):
    while `hold` is False it returns the learned gate and sums it per Euler step; once held, it
    returns the mean gate of that step, (D,) channel-wise, the same for every sample."""

    def __init__(self, layer, steps):
        self.learned, self.steps = layer.gate, steps
        self.sum, self.n, self.calls, self.hold = torch.zeros(steps, layer.cfg.width), torch.zeros(steps), 0, False
        layer.gate = self

    def __call__(self, xn):
        i, self.calls = self.calls % self.steps, self.calls + 1          # the sampler calls it once per Euler step
        if self.hold:
            return (self.sum[i] / self.n[i]).expand(xn.shape[0], 1, -1)        # (B, 1, D)
        g = self.learned(xn)                                              # (B, 1, D)
        self.sum[i] += g.sum((0, 1))
        self.n[i] += g.shape[0]
        return g


def hold_gates(policy, task, perturb, episodes, seed0):
    """`policy` with every CAC gate held at its per-step mean over `episodes` calibration episodes
    from seed0 (batch 1: only live episodes count). Returns the policy and the held gates."""
    gates = [HeldGate(layer.cac, policy.cfg.flow_steps) for layer in policy.expert.layers]
    env = sim_ur7e.UR7eEnv(task, perturb=perturb)
    for s in range(seed0, seed0 + episodes):
        rollout_group(policy, [env], s)
    env.close()
    for g in gates:
        g.hold, g.calls = True, 0
    return policy, gates


def rollouts(policy, task, perturb, episodes, seed0, intervention=None, lockstep=25):
    """Outcome records of `episodes` held-out episodes, grouped and seeded as eval.evaluate does,
    with the policy deployed or under `intervention` ("cut" and "held-gate" need a changed copy:
    cut_latent_path, hold_gates)."""
    envs = [sim_ur7e.UR7eEnv(task, perturb=perturb) for _ in range(min(lockstep, episodes))]
    source = LatentSource(policy, envs, intervention) if intervention in ("swapped", "clean-view") else None
    results = [r for s, n in groups(episodes, seed0, lockstep)
               for r in rollout_group(policy, envs[:n], s, z_source=source)[0]]
    for e in envs + (source.twins if source else []):
        e.close()
    return [{k: r[k] for k in ("seed", "success", "task_score", "steps", "phase", "goal_cm")} for r in results]


def seed_rows(records):
    """Where checkpoints of one task and variant cover two or more training seeds: per condition and
    intervention, the mean per-seed change in success with its t-interval (the seed is the unit)."""
    rows, cells = [], {}
    for r in records:
        for i in set(r) & {"cut", "swapped", "clean-view", "held-gate"}:
            cells.setdefault((r["task"], r["variant"], r["condition"], i), []).append(r)
    for (task, variant, cond, i), rs in sorted(cells.items()):
        ok = {k: {r["seed"]: np.array([o["success"] for o in r[k]], float) for r in rs} for k in ("deployed", i)}
        if len(rs) > 1:
            mean, lo, hi, n = seed_t_interval(ok[i], ok["deployed"])
            rows.append(f"| {task} | {variant} | {n} seeds | {cond} | {np.mean([v.mean() for v in ok['deployed'].values()]):.1%} "
                        f"| {i} | {np.mean([v.mean() for v in ok[i].values()]):.1%} | {mean:+.1%} [{lo:+.1%}, {hi:+.1%}] (t) |")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", nargs="+", required=True, help="checkpoints of variants that read latents")
    ap.add_argument("--conditions", nargs="+", default=["Clean", "Background"], choices=list(SUITE),
                    help="suite conditions to roll out")
    ap.add_argument("--interventions", nargs="+", default=["cut", "swapped", "clean-view"],
                    choices=["cut", "swapped", "clean-view", "held-gate"],
                    help="clean-view runs only where the condition is visual (camera, lighting, background, "
                         "noise), held-gate only for a gated variant")
    ap.add_argument("--episodes", type=int, default=100, help="held-out episodes per condition")
    ap.add_argument("--seed", type=int, default=TEST_SEED0, help="first episode seed (held out)")
    ap.add_argument("--calibration", type=int, default=50,
                    help="held-gate: episodes after the evaluated ones that measure each gate's mean")
    ap.add_argument("--out", default="results/latent_closed_loop", help="writes <out>.json and <out>.md")
    args = ap.parse_args(argv)
    lines = ["| checkpoint | variant | seed | condition | deployed | intervention | success | minus deployed (95% CI) |",
             "|---|---|---|---|---|---|---|---|"]
    records = []
    for path in args.checkpoint:
        policy, ck = load_policy(path)
        if policy.mode == "none":
            raise SystemExit(f"{path}: variant {policy.cfg.variant} reads no latents; there is no path to intervene on")
        refuse_training_seeds(ck, args.seed, args.episodes + args.calibration, path)
        task, seed = ck["meta"]["task"], ck["meta"]["run"]["seed"]
        cut = cut_latent_path(load_policy(path)[0])
        for cond in args.conditions:
            perturb = SUITE[cond] or None
            visual = perturb is not None and set(perturb) <= set(VISUAL)
            todo = [i for i in args.interventions if (i != "clean-view" or visual) and (i != "held-gate" or policy.mode == "gated")]
            out = {"deployed": rollouts(policy, task, perturb, args.episodes, args.seed)}
            for i in todo:
                if i == "held-gate":                    # calibrated per condition, on the episodes after these
                    changed = hold_gates(load_policy(path)[0], task, perturb, args.calibration, args.seed + args.episodes)[0]
                else:
                    changed = cut if i == "cut" else policy
                out[i] = rollouts(changed, task, perturb, args.episodes, args.seed, i)
            ok = {k: np.array([o["success"] for o in v], float) for k, v in out.items()}
            for i in todo:
                mean, lo, hi, _ = paired_difference({0: ok[i]}, {0: ok["deployed"]})
                lines.append(f"| {checkpoint_record(path, ck)['checkpoint']} | {policy.cfg.variant} | {seed} | {cond} | {ok['deployed'].mean():.0%} | {i} | "
                             f"{ok[i].mean():.0%} | {mean:+.1%} [{lo:+.1%}, {hi:+.1%}] |")
                print(lines[-1], flush=True)
            records.append({**checkpoint_record(path, ck), "task": task, "variant": policy.cfg.variant, "seed": seed,
                            "condition": cond, **out})
    md = "\n".join(lines + seed_rows(records))
    print(md)
    write_tables(os.path.dirname(args.out) or ".", os.path.basename(args.out),
                 {"seed0": args.seed, "episodes": args.episodes, "records": records}, md)


if __name__ == "__main__":
    main()
