"""Coarse to fine (CAC-VLA Fig. 3): for a few held-out frames of a scripted episode, the demo's
next 10 actions, the OAT decode of their tokens from the first k = 2 and from all k = 8, and
the OAT decode of the VLM's own prediction z_hat, as TCP trajectories (x, y, z) relative to
the frame's pose.

    python benchmarks/coarse_to_fine.py --checkpoint out/stack_cac/ckpt.pt [--data data]

The tokenizer is the one the checkpoint was trained with: train.py caches it in --data under
a name that holds the hash of the policy's action normaliser, which the checkpoint stores.
"""
import argparse
import glob
import hashlib
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import sim_ur7e  # noqa: E402
from checkpoint import load_policy  # noqa: E402
from oat import OAT, OATConfig  # noqa: E402
from world import tasks  # noqa: E402


def find_tokenizer(policy, data):
    """The cached OAT whose name carries this policy's normaliser hash (train.train_oat's naming)."""
    stats = hashlib.sha1(torch.cat([policy.normalizer.low, policy.normalizer.high]).numpy().tobytes()).hexdigest()[:6]
    paths = sorted(glob.glob(os.path.join(data, f"oat_*_{stats}_*.pt")))
    if not paths:
        raise SystemExit(f"no tokenizer oat_*_{stats}_*.pt in {data}: pass the --data folder the checkpoint trained with")
    sd = torch.load(paths[-1], weights_only=True)
    oat = OAT(OATConfig(action_dim=policy.cfg.action_dim, horizon=sd["queries"].shape[0]))
    oat.load_state_dict(sd)
    return oat.eval(), paths[-1]


def episode(task, seed, perturb=None):
    """One scripted held-out episode: [(observation, the clean action it executed, phase)]."""
    env = sim_ur7e.UR7eEnv(task, perturb=perturb)
    expert = sim_ur7e.ScriptedExpert(env, seed=seed)
    obs, _ = env.reset(seed=seed)
    frames = []
    for _ in range(env.cfg.max_steps):
        act = expert.act(obs)
        frames.append((obs, expert.clean_action.copy(), expert.phase))
        obs, _, term, trunc, _ = env.step(act)
        if term or trunc:
            break
    env.close()
    return frames


@torch.no_grad()
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a policy checkpoint (cac or no_gate: it predicts z_hat)")
    ap.add_argument("--data", default="data", help="the cache folder the checkpoint's run used (its tokenizer)")
    ap.add_argument("--seed", type=int, default=tasks.VAL_SEED0, help="episode seed (held out)")
    ap.add_argument("--png", default="results/coarse_to_fine.png", help="output figure")
    args = ap.parse_args(argv)
    policy, ck = load_policy(args.checkpoint)
    if not policy.latent:
        raise SystemExit(f"{args.checkpoint}: variant {policy.cfg.variant} has no latent queries")
    oat, oat_path = find_tokenizer(policy, args.data)
    frames = episode(ck["meta"]["task"], args.seed)
    H = oat.cfg.horizon
    picks = [i for i, f in enumerate(frames) if i + H <= len(frames)]
    picks = [picks[int(q * (len(picks) - 1))] for q in (0.1, 0.4, 0.7)]
    fig, axes = plt.subplots(1, len(picks), figsize=(4.2 * len(picks), 3.6), squeeze=False)
    for ax, i in zip(axes[0], picks):
        obs = frames[i][0]
        absolute = torch.tensor(np.stack([f[1] for f in frames[i:i + H]]), dtype=torch.float32)[None]
        origin = torch.from_numpy(obs["state"])[None][:, list(policy.cfg.relative_indices)]
        demo = policy.normalizer.normalize(policy.to_relative(absolute, origin))                    # (1, H, A)
        z = oat.encode(demo)
        b = policy.obs_to_batch([obs])
        z_hat = policy.vlm(b["images"], b["text"], b["state"])["z_hat"]                         # (1, K, C)
        curves = {"demo": demo, "OAT k=2": oat.decode(z, 2), "OAT k=8": oat.decode(z, 8), "OAT(z_hat)": oat.decode(z_hat)}
        for name, c in curves.items():
            xyz = policy.normalizer.unnormalize(c)[0, :, :3].numpy() * 100                          # (H, 3) cm
            ax.plot(xyz[:, 0], xyz[:, 2], marker="o" if name == "demo" else None, ms=3, label=name)
        ax.set_title(f"frame {i} ({frames[i][2]})", fontsize=9)
        ax.set_xlabel("x relative to the frame's TCP (cm)")
        ax.set_ylabel("z (cm)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{ck['meta']['task']} seed {args.seed}: the next {H} actions, coarse to fine "
                 f"({os.path.basename(oat_path)})", fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(args.png) or ".", exist_ok=True)
    fig.savefig(args.png, dpi=120)
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
