"""Test oracles: slow, obviously correct versions of what the project computes fast."""
import torch

from expert import euler_sample


@torch.no_grad()
def uncached_chunk(policy, batch, noise):
    """One action chunk with nothing cached: the VLM, the CAC memory K/V and the adaLN modulation
    recomputed at every Euler step, as Sec. 3.4 writes the sampler. (B, H, A) absolute actions."""
    def velocity(x, t):
        out = policy.vlm(batch["images"], batch["text"], batch["state"])
        return policy.expert(x, t, out, policy.memory(out["z_hat"]))[0]
    x = euler_sample(velocity, noise, policy.cfg.flow_steps)
    return policy.to_absolute(policy.normalizer.unnormalize(x), batch["origin"])
