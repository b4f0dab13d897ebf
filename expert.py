"""Flow-matching action expert and the CAC-VLA policy (VLM + gate + expert).

The expert has its own weights and the VLM's depth. In every layer its action tokens
attend jointly to [that layer's prefix K/V ; their own K/V] (pi0's mixture of weights,
arXiv 2410.24164), never to the latent query tokens; then the CAC module injects the
latent actions; then the FFN. Flow matching follows openpi: t ~ Beta(1.5, 1), t = 1 is
noise, x_t = t*eps + (1-t)*a, target u = eps - a, 10 Euler steps from t = 1 to 0.

Shapes: B batch, H chunk (H_e), A action dim, K latent tokens, C latent dim, N prefix
tokens, D width, h heads, d head dim, R relative action dims (TCP x, y, z, yaw), S state dim.
"""
import json
import math
import os
from collections import deque
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from cac_gate import CACConfig, CACLayer, LatentProjector
from oat import Normalizer
from vlm import MLP, VLM, Attention, VLMConfig

VARIANTS = {  # variant -> (CAC mode, latent queries + alignment loss)
    "cac": ("gated", True), "no_gate": ("ungated", True), "no_latent": ("none", True), "baseline": ("none", False)}


@dataclass
class PolicyConfig:
    """The whole policy: the VLM's config, the expert's and the losses'."""
    horizon: int = 10            # H_e
    action_dim: int = 5
    flow_steps: int = 10
    align_weight: float = 0.1    # lambda_align (CAC-VLA Eq. 12)
    ground_weight: float = 1.0   # weight of the VLM's grounding loss (vlm.VLMConfig.ground_dim), when targets are given
    mem_noise_std: float = 0.05  # training memory z_oat + noise on a fraction of samples (the authors' code)
    mem_noise_frac: float = 0.2
    # Fraction of training samples whose memory is the VLM's own z_hat (detached) instead of
    # z_oat (the paper: z_oat always). Trained from scratch, z_hat is a worse guess of z_oat
    # than a pretrained VLM's, and an expert that only ever saw z_oat leant on it.
    mem_self_frac: float = 0.5
    # Weight of the consistency loss (consistency_loss; 0 = off): z_hat of a perturbed frame is
    # pulled to z_hat of its clean twin, the same state rendered without the camera, light,
    # background or noise perturbation and worded canonically. Training only; needs demos with twins.
    consistency_weight: float = 0.0
    n_action_steps: int = 2      # actions executed per chunk before replanning
    summary_adaln: bool = True   # the VLM summary joins the flow time in adaLN (False: the paper's expert)
    state_indices: tuple = (4,)  # which sim state entries the policy sees: the gripper opening only
    # Chunks are predicted relative to the TCP pose at the chunk's first frame (x, y, z, yaw =
    # state 0-3) and turned back into absolute targets at execution, as a robot controller
    # would. The network never reads the pose: it must see where the block is relative to the
    # gripper (the wrist camera shows it), instead of replaying a path from where it started.
    relative_indices: tuple = (0, 1, 2, 3)
    # Action normaliser range: the 1% / 99% quantiles (openpi's q01/q99), or min/max with 0.
    # Rare fast moves widen the min/max far past the bulk, and the flow noise then swamps the
    # centimetres a grasp needs.
    norm_quantile: float = 0.01
    variant: str = "cac"
    vlm: VLMConfig = field(default_factory=VLMConfig)


def align_loss(z_hat, z_target, mask=None):
    """L_align (CAC-VLA Eq. 6): token-wise SmoothL1 (beta 1) over the latent dim, averaged with
    per-token weights m_i. z (B, K, C), mask (B, K)."""
    per_token = F.smooth_l1_loss(z_hat, z_target, beta=1.0, reduction="none").mean(-1)   # (B, K)
    mask = torch.ones_like(per_token) if mask is None else mask.float()
    return (per_token * mask).sum() / mask.sum().clamp(min=1)


def consistency_loss(z_hat, z_clean):
    """SODA's consistency (arXiv 2011.13389), with exact pairs: the perturbed view's latents
    regress to a stop-gradient copy of its clean twin's, so the twin is only ever a target
    and the gradient moves the perturbed view alone. z (B, K, C)."""
    return F.smooth_l1_loss(z_hat, z_clean.detach(), beta=1.0)


def time_embedding(t, dim, min_period=4e-3, max_period=4.0):
    """openpi's sin-cos embedding of the flow time. t (B,) -> (B, dim)."""
    frac = torch.linspace(0, 1, dim // 2, device=t.device)
    period = min_period * (max_period / min_period) ** frac
    ang = 2 * math.pi * t[:, None] / period
    return torch.cat([torch.sin(ang), torch.cos(ang)], -1)


def sample_time(n, device=None):
    """t = Beta(1.5, 1) * 0.999 + 0.001: more weight on the noisy end (openpi)."""
    return torch.distributions.Beta(1.5, 1.0).sample((n,)).to(device) * 0.999 + 0.001


def euler_sample(velocity, noise, steps):
    """Integrate dx/dt = velocity(x, t) from t = 1 (noise) to t = 0 (actions)."""
    x, dt = noise, 1.0 / steps
    for i in range(steps):
        t = torch.full((x.shape[0],), 1.0 - i * dt, device=x.device)
        x = x - dt * velocity(x, t)
    return x


class ExpertLayer(nn.Module):
    """x += SelfAttn(adaNorm(x)) over [prefix ; actions]; x = CAC(x, c); x += FFN(adaNorm(x)).
    Time enters by adaptive norm (pi0.5-style, zero-initialised so the layer starts as plain
    pre-LN): it reaches every layer at no extra tokens, unlike pi0's concat-MLP."""

    def __init__(self, D, heads, cac: CACConfig, gelu="none", mlp_ratio=4):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(D, elementwise_affine=False), nn.LayerNorm(D, elementwise_affine=False)
        self.ada = nn.Linear(D, 4 * D)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)
        self.attn, self.cac, self.mlp = Attention(D, heads), CACLayer(cac), MLP(D, gelu, mlp_ratio)

    def forward(self, x, mod, prefix_kv, mask, mem_kv):
        """mod: this layer's (s1, b1, s2, b2), each (B, 1, D); mem_kv: the CAC K/V of c or None."""
        s1, b1, s2, b2 = mod
        a, _ = self.attn(self.ln1(x) * (1 + s1) + b1, mask, prefix_kv)
        x, stats = self.cac(x + a, mem_kv)
        return x + self.mlp(self.ln2(x) * (1 + s2) + b2), stats


class ActionExpert(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        v = cfg.vlm
        D, mode = v.width, VARIANTS[cfg.variant][0]
        cac = CACConfig(width=D, latent_dim=v.latent_dim, n_tokens=max(v.n_queries, 1), heads=v.heads, mode=mode)
        self.act_in = nn.Linear(cfg.action_dim, D)
        self.act_pos = nn.Parameter(torch.randn(cfg.horizon, D) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(D, D), nn.SiLU(), nn.Linear(D, D))
        # The VLM's pooled prefix summary joins the time in the adaptive norm, as DiT's adaLN adds
        # its class embedding (arXiv 2212.09748). A deviation from pi0.5, which conditions only
        # through attention: trained from scratch, attention alone left the first chunk blind
        # to the cameras.
        self.obs_in = nn.Sequential(nn.LayerNorm(3 * D), nn.Linear(3 * D, D)) if cfg.summary_adaln else None
        self.layers = nn.ModuleList([ExpertLayer(D, v.heads, cac, v.gelu, v.mlp_ratio) for _ in range(v.layers)])
        self.out = nn.Sequential(nn.LayerNorm(D), nn.Linear(D, cfg.action_dim))
        self.width = D

    def modulation(self, t, obs):
        """t (B,), obs (B, 3D) VLM summary -> per layer the adaLN (s1, b1, s2, b2), each (B, 1, D).
        It does not depend on x_t, so the sampler computes it for all Euler steps in one batch."""
        temb = self.time_mlp(time_embedding(t, self.width))
        temb = temb if self.obs_in is None else temb + self.obs_in(obs)
        return [layer.ada(temb)[:, None].chunk(4, -1) for layer in self.layers]

    def memory_kv(self, c):
        """c (B, K, D) | None -> per layer the CAC K/V (or None): fixed for a whole chunk."""
        return [None if c is None else layer.cac.memory_kv(c) for layer in self.layers]

    def forward(self, x_t, t, prefix, c, cache=None):
        """x_t (B, H, A), t (B,), prefix: the VLM's output {prefix_kv [(k, v) (B, h, N, d)] per layer,
        prefix_valid (B, N), summary (B, 3D)}, c (B, K, D) or None -> velocity (B, H, A), per-layer gate stats.
        cache: precomputed (modulation, memory_kv(c)) for sampling; t and c unread."""
        B, H, _ = x_t.shape
        prefix_kv, prefix_valid = prefix["prefix_kv"], prefix["prefix_valid"]
        mods, mem = cache if cache is not None else (self.modulation(t, prefix["summary"]), self.memory_kv(c))
        x = self.act_in(x_t) + self.act_pos
        mask = torch.cat([prefix_valid, prefix_valid.new_ones(B, H)], 1)[:, None, None, :]  # (B, 1, 1, N+H)
        stats = []
        for layer, kv, mod, m in zip(self.layers, prefix_kv, mods, mem):
            x, s = layer(x, mod, kv, mask, m)
            stats.append(s)
        return self.out(x), stats


class CACPolicy(nn.Module):
    """VLM + latent projector phi_c + gated expert. forward(batch) -> (info, loss) for training;
    predict_action_chunk / select_action for control (checkpoint.load_policy loads a trained one)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg = resolved(cfg)             # a copy: the caller's config is never changed
        self.mode, self.latent = VARIANTS[cfg.variant]
        self.vlm = VLM(cfg.vlm)
        self.expert = ActionExpert(cfg)
        self.phi_c = LatentProjector(CACConfig(width=cfg.vlm.width, latent_dim=cfg.vlm.latent_dim,
                                               n_tokens=max(cfg.vlm.n_queries, 1)))
        self.normalizer = Normalizer(cfg.action_dim, quantile=cfg.norm_quantile)
        self._queue = deque()

    # ------------------------------------------------------------------ training
    def memory(self, z):
        """c = phi_c(z) (CAC-VLA Eq. 7): latent actions (B, K, C) -> conditioning tokens (B, K, D)."""
        return None if (self.mode == "none" or z is None) else self.phi_c(z)

    def training_memory(self, z_oat, z_hat):
        """Which latents the expert reads in training (Eq. 7's training branch, and ours): z_oat,
        plus small noise on mem_noise_frac of the samples (the authors' code), and on
        mem_self_frac of them the VLM's own detached z_hat, as at inference. (B, K, C) each."""
        if z_oat is None or not self.training:
            return z_oat
        B, z = z_oat.shape[0], z_oat
        if self.cfg.mem_noise_std > 0:
            noisy = (torch.rand(B, 1, 1, device=z.device) < self.cfg.mem_noise_frac).float()
            z = z + noisy * self.cfg.mem_noise_std * torch.randn_like(z)
        if self.cfg.mem_self_frac > 0:
            own = (torch.rand(B, 1, 1, device=z.device) < self.cfg.mem_self_frac).float()
            z = own * z_hat.detach() + (1 - own) * z
        return z

    def forward(self, batch):
        """One training step's loss. batch: images u8 (B, V, H, W, 3), text (B, L), state (B, S'),
        actions (B, H, A) normalised, action_mask (B, H), z_oat (B, K, C); optional objects
        (B, ground_dim) normalised grounding targets, and the clean twins of get_batch (twin_rows
        (M,), twin_images (M, V, H, W, 3), twin_text (M, L)).
        Returns ({l_act, l_align, l_ground, l_cons (None where off), gate (layers,)}, loss)."""
        cfg, a, mask = self.cfg, batch["actions"], batch["action_mask"].float()
        z_oat = batch.get("z_oat") if self.latent else None
        out = self.vlm(batch["images"], batch["text"], batch["state"])
        c = self.memory(self.training_memory(z_oat, out["z_hat"]))
        # Flow matching: the expert regresses the velocity u = eps - a at x_t = t*eps + (1-t)*a.
        t = sample_time(a.shape[0], a.device)
        eps = torch.randn_like(a)
        x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * a
        v, stats = self.expert(x_t, t, out, c)
        l_act = (((v - (eps - a)) ** 2).mean(-1) * mask).sum() / mask.sum().clamp(min=1)     # real steps only
        l_align = align_loss(out["z_hat"], z_oat) if z_oat is not None else None             # Eq. 6
        use_ground = out["ground"] is not None and "objects" in batch and cfg.ground_weight > 0
        l_ground = F.smooth_l1_loss(out["ground"], batch["objects"]) if use_ground else None
        l_cons = self.consistency(batch, out) if cfg.consistency_weight > 0 and z_oat is not None else None
        # CAC-VLA Eq. 12, L = L_act + lambda_align * L_align, plus the two terms of our deviations
        # (README): grounding the named objects, and the consistency of z_hat with the clean twin's.
        # A term that is off adds an exact zero.
        term = lambda x: l_act.new_zeros(()) if x is None else x
        loss = (l_act + cfg.align_weight * term(l_align) + cfg.ground_weight * term(l_ground)
                + cfg.consistency_weight * term(l_cons))
        detach = lambda x: None if x is None else x.detach()
        info = {"l_act": l_act.detach(), "l_align": detach(l_align), "l_ground": detach(l_ground),
                "l_cons": detach(l_cons), "gate": torch.stack([s["gate"].mean() for s in stats]).detach()}  # no host sync
        return info, loss

    def consistency(self, batch, out):
        """consistency_loss over the M samples whose frame has a clean twin that differs from it
        (batch["twin_rows"]); None where no sample has one. The twin's pass is a target only."""
        if len(batch.get("twin_rows", ())) == 0:
            return None
        m = batch["twin_rows"]
        with torch.no_grad():
            twin = self.vlm(batch["twin_images"], batch["twin_text"], batch["state"][m])
        return consistency_loss(out["z_hat"][m], twin["z_hat"])

    # ------------------------------------------------------------------ action frames
    def origin(self, state):
        """Env state (..., S) -> the pose that chunks are relative to (..., R)."""
        return state[..., list(self.cfg.relative_indices)]

    def to_relative(self, chunk, origin):
        """Absolute chunk (B, H, A) in env units -> relative to origin (B, R) (what the model predicts)."""
        R = origin.shape[-1]
        return torch.cat([chunk[..., :R] - origin[:, None], chunk[..., R:]], -1)

    def to_absolute(self, chunk, origin):
        """The inverse of to_relative: (B, H, A) relative to origin (B, R) -> absolute targets."""
        R = origin.shape[-1]
        return torch.cat([chunk[..., :R] + origin[:, None], chunk[..., R:]], -1)

    def obs_to_batch(self, obs_list, device=None):
        """Env observations (dicts) -> model inputs, plus each one's origin (B, R)."""
        device = device or self.normalizer.low.device
        images = torch.from_numpy(np.stack([o["images"] for o in obs_list])).to(device)
        state = torch.from_numpy(np.stack([o["state"] for o in obs_list])).float().to(device)       # (B, S)
        text = self.vlm.tokenizer([o["instruction"] for o in obs_list]).to(device)
        return {"images": images, "text": text, "state": state[:, list(self.cfg.state_indices)],
                "origin": self.origin(state)}

    # ------------------------------------------------------------------ inference
    def sample(self, images, text, state, noise, z=None):
        """The cached sampler on normalised actions (Sec. 3.4, inference): the VLM runs once, the
        expert reads c = phi_c(z_hat), or phi_c(z) where given (a probe's stand-in latents). Its
        prefix K/V, the CAC K/V and the adaLN modulation of every Euler time (none depends on x_t)
        are computed once for all 10 steps.
        noise (B, H, A), z None or (B, K, C) -> (x_0 (B, H, A), per step the per-layer gate stats)."""
        out = self.vlm(images, text, state)
        B, S = noise.shape[0], self.cfg.flow_steps
        times = 1.0 - torch.arange(S, device=noise.device).repeat_interleave(B) / S            # (S*B,)
        mods = self.expert.modulation(times, out["summary"].repeat(S, 1))    # per layer 4 x (S*B, 1, D)
        mem_kv = self.expert.memory_kv(self.memory(out["z_hat"] if z is None else z))
        trace = []

        def velocity(x, t):
            i = len(trace)                                                   # Euler step index
            step_mods = [tuple(m[i * B:(i + 1) * B] for m in layer) for layer in mods]
            v, stats = self.expert(x, t, out, None, (step_mods, mem_kv))
            trace.append(stats)
            return v
        return euler_sample(velocity, noise, S), trace

    def compile_sampler(self):
        """Replace sample() by a torch.compile-d copy (one graph for the VLM and all Euler steps, like
        openpi's jitted sampler). Compiling takes tens of seconds; each new batch size recompiles."""
        self.sample = torch.compile(self.sample, dynamic=False)
        return self

    @torch.no_grad()
    def predict_action_chunk(self, batch, return_stats=False, noise=None, z=None):
        """images/text/state/origin -> absolute actions (B, H, A) in env units. z (B, K, C): latents
        the expert reads instead of z_hat (benchmarks/latent_probe.py: the demo's own code)."""
        B = batch["images"].shape[0]
        if noise is None:
            noise = torch.randn(B, self.cfg.horizon, self.cfg.action_dim, device=batch["images"].device)
        x, trace = self.sample(batch["images"], batch["text"], batch["state"], noise, z)
        actions = self.to_absolute(self.normalizer.unnormalize(x), batch["origin"])
        return (actions, trace) if return_stats else actions

    def reset(self):
        self._queue.clear()

    # ------------------------------------------------------------------ the field's weight format
    def save_pretrained(self, folder, **meta):
        """LeRobot's convention (`PreTrainedPolicy.save_pretrained`): folder/config.json, the resolved
        config (and `meta`: what trained it), and folder/model.safetensors, every weight and the
        action normaliser's statistics. No optimiser state: training checkpoints stay torch files."""
        from safetensors.torch import save_file
        os.makedirs(folder, exist_ok=True)
        weights = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        for name, obj in (("model.safetensors", None), ("config.json", {"policy": asdict(self.cfg), **meta})):
            tmp = os.path.join(folder, f".{name}.tmp")              # written whole, then renamed
            if obj is None:
                save_file(weights, tmp, metadata={"format": "nanovla-pretrained-1"})
            else:
                with open(tmp, "w") as f:
                    json.dump(obj, f, indent=1)
            os.replace(tmp, os.path.join(folder, name))

    @classmethod
    def from_pretrained(cls, folder, device="cpu"):
        """The policy save_pretrained wrote, in eval mode; ValueError naming what is wrong with a
        missing, damaged or mismatched file. Returns (policy, the config.json dict)."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file
        paths = [os.path.join(folder, n) for n in ("config.json", "model.safetensors")]
        for path in paths:
            if not os.path.isfile(path):
                raise ValueError(f"{folder} is no pretrained policy: {os.path.basename(path)} is missing")
        try:
            with open(paths[0]) as f:
                meta = json.load(f)
            policy = cls(policy_config(meta["policy"])).to(device)
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{paths[0]} is not a config this code reads ({e})") from None
        try:
            weights = load_file(paths[1], device=str(device))
        except (SafetensorError, OSError) as e:
            raise ValueError(f"{paths[1]} is damaged ({e})") from None
        try:
            policy.load_state_dict(weights)
        except RuntimeError as e:
            raise ValueError(f"{paths[1]} does not fit its config.json: {str(e).splitlines()[0]}") from None
        return policy.eval(), meta

    @torch.no_grad()
    def select_action(self, obs_list):
        """Batched control: returns (B, A) numpy actions, replanning every n_action_steps."""
        if not self._queue:
            chunk = self.predict_action_chunk(self.obs_to_batch(obs_list))
            self._queue.extend(chunk.cpu().numpy()[:, i] for i in range(self.cfg.n_action_steps))  # (B, A) each
        return self._queue.popleft()


def policy_config(d):
    """A stored config dict -> PolicyConfig. Every field must be there, and no other: a config from
    other code would otherwise load under today's defaults, silently changed."""
    tup = lambda x: {k: tuple(v) if isinstance(v, list) else v for k, v in x.items()}
    for cls, got in ((PolicyConfig, d), (VLMConfig, d.get("vlm", {}))):
        want = set(cls.__dataclass_fields__)
        if set(got) != want:
            raise ValueError(f"its {cls.__name__} differs from this code's (missing {sorted(want - set(got))}, "
                             f"unknown {sorted(set(got) - want)})")
    return PolicyConfig(**{**tup(d), "vlm": VLMConfig(**tup(d["vlm"]))})


def resolved(cfg):
    """The config a policy is built from (and stores in its checkpoints): the VLM's query count
    and state width follow the variant and the state indices."""
    if cfg.variant not in VARIANTS:
        raise ValueError(f"unknown variant {cfg.variant!r}; choose one of {tuple(VARIANTS)}")
    n_queries = cfg.vlm.n_queries if VARIANTS[cfg.variant][1] else 0
    return replace(cfg, vlm=replace(cfg.vlm, n_queries=n_queries, state_dim=len(cfg.state_indices)))


if __name__ == "__main__":
    torch.manual_seed(0)
    cfg = PolicyConfig(vlm=VLMConfig(vocab=("stack", "the", "red", "blue", "block", "on")))
    policy = CACPolicy(cfg)
    B = 8
    actions = torch.rand(B, 10, 5) * 2 - 1
    policy.normalizer.fit(actions.reshape(-1, 5))
    batch = {"images": torch.randint(0, 256, (B, 2, 64, 64, 3), dtype=torch.uint8),
             "text": policy.vlm.tokenizer(["stack the red block on the blue block"] * B), "state": torch.rand(B, 1),
             "origin": torch.zeros(B, 4),
             "actions": actions, "action_mask": torch.ones(B, 10), "z_oat": torch.rand(B, 8, 4) * 2 - 1}
    n = sum(p.numel() for p in policy.parameters())
    opt = torch.optim.AdamW(policy.parameters(), 1e-3)
    for step in range(80):
        info, loss = policy(batch)
        if step == 0:
            first = loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    chunk, trace = policy.predict_action_chunk(batch, return_stats=True)
    print(f"policy {n / 1e6:.2f}M params; chunk {tuple(chunk.shape)}; gates per layer at the last Euler step "
          f"{[round(s['gate'].mean().item(), 4) for s in trace[-1]]}; one-batch loss {first:.3f} -> {loss.item():.3f}")
