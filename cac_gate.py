"""Context-gated action conditioning (CAC-VLA Sec. 3.3).

    c = phi_c(z)                            latent actions -> expert-width tokens
    u = CrossAttn(Q = Norm(x), K = V = c)   retrieve guidance for the current action states
    g = sigmoid(W_g tanh(W_x AvgPool(Norm(x))))   one channel-wise gate per sample, (B, 1, D)
    x <- x + g * u

Retrieval (cross-attention) is separate from injection (the gate), so the expert can
turn guidance down when it is unhelpful. W_g starts at zero with bias -5, so every
layer starts almost unconditioned (g ~ 0.0067) and learns how much to listen.

Shapes: B batch, H action tokens (chunk), K latent tokens, C latent dim, D width.
"""
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

MODES = ("gated", "ungated", "none")     # the paper's ablation rows


@dataclass
class CACConfig:
    width: int = 96
    latent_dim: int = 4
    n_tokens: int = 8
    heads: int = 4          # the policy passes the VLM's
    mode: str = "gated"
    gate_bias: float = -5.0


class LatentProjector(nn.Module):
    """phi_c: token-wise Linear(C -> D). We add a learned slot embedding: OAT tokens are
    ordered coarse-to-fine and a token-wise linear map alone cannot tell slots apart."""

    def __init__(self, cfg: CACConfig):
        super().__init__()
        self.proj = nn.Linear(cfg.latent_dim, cfg.width)
        self.slot = nn.Parameter(torch.randn(cfg.n_tokens, cfg.width) * 0.02)

    def forward(self, z):
        """z (B, K, C) -> c (B, K, D)."""
        return self.proj(z) + self.slot


class CACLayer(nn.Module):
    def __init__(self, cfg: CACConfig):
        super().__init__()
        if cfg.mode not in MODES:
            raise ValueError(f"unknown CAC mode {cfg.mode!r}; choose one of {MODES}")
        self.cfg = cfg
        D = cfg.width
        self.norm = nn.LayerNorm(D)
        self.q, self.kv, self.out = nn.Linear(D, D), nn.Linear(D, 2 * D), nn.Linear(D, D)
        self.w_x = nn.Linear(D, D)
        self.w_g = nn.Linear(D, D)
        nn.init.zeros_(self.w_g.weight)
        nn.init.constant_(self.w_g.bias, cfg.gate_bias)

    def memory_kv(self, c):
        """c (B, K, D) -> (k, v), each (B, h, K, d). c is fixed for a whole chunk, so the
        sampler computes this once and reuses it for every Euler step."""
        B, K, D = c.shape
        return self.kv(c).reshape(B, K, 2, self.cfg.heads, D // self.cfg.heads).permute(2, 0, 3, 1, 4).unbind(0)

    def cross_attn(self, xn, kv):
        """xn (B, H, D), kv from memory_kv -> u (B, H, D)."""
        B, H, D = xn.shape
        q = self.q(xn).reshape(B, H, self.cfg.heads, D // self.cfg.heads).transpose(1, 2)  # (B, h, H, d)
        return self.out(F.scaled_dot_product_attention(q, *kv).transpose(1, 2).reshape(B, H, D))

    def gate(self, xn):
        """xn (B, H, D) -> g (B, 1, D): pooled over action tokens, one gate shared by all of them."""
        return torch.sigmoid(self.w_g(torch.tanh(self.w_x(xn.mean(1, keepdim=True)))))   # (B, 1, D)

    def forward(self, x, kv):
        """x (B, H, D) action hidden states; kv = memory_kv(c) of the conditioning tokens c, or
        None (no latents; mode 'none' ignores them too). Returns x+ (B, H, D) and stats
        {gate (B,), strength (B,) = ||g*u|| / ||x||}."""
        if self.cfg.mode == "none" or kv is None:
            zero = x.new_zeros(x.shape[0])
            return x, {"gate": zero, "strength": zero}
        xn = self.norm(x)
        u = self.cross_attn(xn, kv)
        g = self.gate(xn) if self.cfg.mode == "gated" else torch.ones_like(u[:, :1])
        update = g * u
        strength = update.flatten(1).norm(dim=1) / x.flatten(1).norm(dim=1).clamp(min=1e-8)
        return x + update, {"gate": g.mean((1, 2)).detach(), "strength": strength.detach()}


if __name__ == "__main__":
    torch.manual_seed(0)
    cfg = CACConfig()
    phi, layer = LatentProjector(cfg), CACLayer(cfg)
    x, z = torch.randn(4, 10, cfg.width), torch.rand(4, 8, 4) * 2 - 1
    x_new, stats = layer(x, layer.memory_kv(phi(z)))
    print(f"x {tuple(x.shape)} + z {tuple(z.shape)} -> {tuple(x_new.shape)}; gate at init "
          f"{stats['gate'].mean():.4f} (sigmoid(-5) = {torch.sigmoid(torch.tensor(-5.0)):.4f}), "
          f"strength {stats['strength'].mean():.2e}")
    # Learn to inject: the target update needs z, so the gate must open.
    target = x + phi(z).detach().mean(1, keepdim=True)
    opt = torch.optim.Adam(list(phi.parameters()) + list(layer.parameters()), 3e-3)
    for _ in range(200):
        x_new, stats = layer(x, layer.memory_kv(phi(z)))
        loss = F.mse_loss(x_new, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    print(f"after 200 steps fitting a z-dependent update: gate {stats['gate'].mean():.3f}, loss {loss.item():.4f}")
