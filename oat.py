"""Ordered Action Tokenizer (OAT): register encoder, FSQ, nested dropout, prefix decoder.

CAC-VLA (Sec. 3.2) uses OAT's raw latents as the VLM's prediction target and as the
expert's conditioning source during training. OAT orders its tokens coarse-to-fine
by nested dropout: the decoder must reconstruct the chunk from any prefix of tokens.

Shapes: B batch, H chunk length (H_l), A action dim, K latent tokens (8), C code dim (4),
D width.
"""
import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class OATConfig:
    action_dim: int = 5
    horizon: int = 10                # H_l: latent-action horizon (= H_e here)
    n_tokens: int = 8                # K registers
    levels: tuple = (8, 5, 5, 5)     # FSQ levels: latent dim 4, 1000 codes (official OAT LIBERO config)
    width: int = 64
    heads: int = 4
    enc_layers: int = 2
    dec_layers: int = 4
    keep_choices: tuple = (1, 2, 4, 8)  # nested dropout: prefixes the decoder must handle


class Normalizer(nn.Module):
    """Per-dimension min/max scaling of actions to [-1, 1]; stats live in buffers so they
    travel inside every checkpoint. With quantile q > 0 the range is the q / 1-q quantiles
    instead (openpi's q01/q99 for pi0.5): values past them map beyond +-1, exactly invertible."""

    def __init__(self, action_dim, eps=1e-4, quantile=0.0):
        super().__init__()
        self.eps, self.quantile = eps, quantile
        self.register_buffer("low", torch.full((action_dim,), float("nan")))
        self.register_buffer("high", torch.full((action_dim,), float("nan")))

    def fit(self, actions):
        """actions (N, A). A dimension that never changes cannot be scaled: say so."""
        if self.quantile > 0:          # nearest-rank quantiles: torch.quantile refuses > 2^24 elements
            ranked, n = actions.sort(0).values, len(actions) - 1
            low, high = ranked[round(self.quantile * n)], ranked[round((1 - self.quantile) * n)]
        else:
            low, high = actions.min(0).values, actions.max(0).values
        flat = (high - low) < self.eps
        if flat.any():
            raise ValueError(f"action dimensions {flat.nonzero().flatten().tolist()} are constant in the data; "
                             "min/max normalisation needs a range")
        self.low.copy_(low)
        self.high.copy_(high)
        return self

    def _check(self):
        if torch.isnan(self.low).any():
            raise RuntimeError("Normalizer has no statistics: call fit(actions) or load a checkpoint")

    def normalize(self, a):
        self._check()
        return 2 * (a - self.low) / (self.high - self.low) - 1

    def unnormalize(self, x):
        self._check()
        return (x + 1) / 2 * (self.high - self.low) + self.low


def fsq_quantize(z, levels):
    """Finite scalar quantisation (arXiv 2309.15505) with a straight-through round.
    z (..., C) unbounded -> codes (..., C) on the grid {-L//2 .. (L-1)//2} / (L//2) per dim."""
    L = torch.tensor(levels, dtype=z.dtype, device=z.device)
    half = (L - 1) * (1 - 1e-3) / 2
    offset = torch.where(L % 2 == 0, 0.5, 0.0)
    bounded = torch.tanh(z + torch.atanh(offset / half)) * half - offset
    rounded = bounded + (bounded.round() - bounded).detach()     # straight-through estimator
    return rounded / (L // 2)


def fsq_ids(codes, levels):
    """codes (..., C) on the FSQ grid -> integer token ids (...) in [0, prod(levels))."""
    L = torch.tensor(levels, device=codes.device)
    digits = (codes * (L // 2)).round().long() + L // 2
    basis = torch.cumprod(torch.cat([torch.ones(1, dtype=torch.long, device=L.device), L[:-1]]), 0)
    return (digits * basis).sum(-1)


def sincos(n, dim):
    """Fixed sin-cos position table (n, dim)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(n, dim)
    table[:, 0::2], table[:, 1::2] = torch.sin(pos * freq), torch.cos(pos * freq)
    return table


class OAT(nn.Module):
    def __init__(self, cfg: OATConfig):
        super().__init__()
        self.cfg = cfg
        D, K, H = cfg.width, cfg.n_tokens, cfg.horizon
        self.normalizer = Normalizer(cfg.action_dim)
        # Per-dimension weights of the reconstruction loss (set_loss_weight): unweighted, the
        # gripper's large variance owned the loss and z never learnt where to go (x, yaw).
        self.register_buffer("loss_weight", torch.ones(cfg.action_dim))
        self.act_in = nn.Linear(cfg.action_dim, D)
        self.register_buffer("act_pos", sincos(H, D), persistent=False)
        self.registers = nn.Parameter(torch.randn(K, D) * 0.02)
        layer = lambda: nn.TransformerEncoderLayer(D, cfg.heads, 4 * D, 0.0, batch_first=True, norm_first=True)
        self.encoder = nn.ModuleList([layer() for _ in range(cfg.enc_layers)])
        self.enc_head = nn.Sequential(nn.LayerNorm(D), nn.Linear(D, len(cfg.levels)))
        # Attention mask, True = blocked: actions see actions only; registers see every
        # action and, causally, themselves and earlier registers (this is what orders them).
        block = torch.ones(H + K, H + K, dtype=torch.bool)
        block[:, :H] = False
        block[H:, H:] = torch.triu(torch.ones(K, K, dtype=torch.bool), 1)
        self.register_buffer("enc_mask", block, persistent=False)
        self.code_in = nn.Linear(len(cfg.levels), D)
        self.slot_pos = nn.Parameter(torch.randn(K, D) * 0.02)
        self.mask_token = nn.Parameter(torch.randn(D) * 0.02)
        self.queries = nn.Parameter(torch.randn(H, D) * 0.02)
        dec = lambda: nn.TransformerDecoderLayer(D, cfg.heads, 4 * D, 0.0, batch_first=True, norm_first=True)
        self.decoder = nn.ModuleList([dec() for _ in range(cfg.dec_layers)])
        self.register_buffer("dec_mask", torch.triu(torch.ones(H, H, dtype=torch.bool), 1), persistent=False)
        self.dec_head = nn.Sequential(nn.LayerNorm(D), nn.Linear(D, cfg.action_dim))
        # Decoder head zero-initialised as in the official OAT. The encoder head keeps the
        # default init: zero init starts every code at 0, and the tokenizer learnt far slower.
        nn.init.zeros_(self.dec_head[1].weight)
        nn.init.zeros_(self.dec_head[1].bias)

    def set_loss_weight(self, actions, mask):
        """Weight each dimension by 1 / its variance (mean weight 1), so every dimension's
        error counts relative to its spread. actions (N, H, A) normalised, mask (N, H)."""
        var = actions[mask].var(0).clamp(min=1e-6)                                            # (A,)
        self.loss_weight.copy_((1 / var) / (1 / var).mean())
        return self

    def encode(self, actions, return_ids=False):
        """actions (B, H, A) normalised -> z (B, K, C) FSQ codes [, ids (B, K)]."""
        B, H, _ = actions.shape
        x = torch.cat([self.act_in(actions) + self.act_pos, self.registers.expand(B, -1, -1)], 1)  # (B, H+K, D)
        for layer in self.encoder:
            x = layer(x, src_mask=self.enc_mask)
        z = fsq_quantize(self.enc_head(x[:, H:]), self.cfg.levels)                                 # (B, K, C)
        return (z, fsq_ids(z, self.cfg.levels)) if return_ids else z

    def decode(self, z, keep=None):
        """z (B, K, C) -> actions (B, H, A) normalised, from the first `keep` tokens only.
        keep: None (all), an int, or a (B,) tensor of per-sample prefix lengths."""
        B, K, _ = z.shape
        keep = torch.full((B,), K, device=z.device) if keep is None else torch.as_tensor(keep, device=z.device)
        slots = self.code_in(z) + self.slot_pos                                                   # (B, K, D)
        hidden = torch.arange(K, device=z.device)[None, :] >= keep.reshape(-1, 1)                  # (B, K)
        slots = torch.where(hidden[..., None], self.mask_token.expand_as(slots), slots)
        x = self.queries.expand(B, -1, -1)
        for layer in self.decoder:
            x = layer(x, slots, tgt_mask=self.dec_mask)
        return self.dec_head(x)

    def forward(self, actions, mask=None):
        """actions (B, H, A) normalised, mask (B, H) real steps -> (recon, MSE loss).
        Training samples a prefix length per sample (nested dropout)."""
        z = self.encode(actions)
        choices = torch.tensor(self.cfg.keep_choices, device=actions.device)
        keep = choices[torch.randint(len(choices), (actions.shape[0],), device=actions.device)]
        recon = self.decode(z, keep)
        err = ((recon - actions).pow(2) * self.loss_weight).mean(-1)                              # (B, H)
        mask = torch.ones_like(err) if mask is None else mask.float()
        return recon, (err * mask).sum() / mask.sum().clamp(min=1)


def fit(oat, x, m, steps, seed, on_step=None):
    """Train OAT on normalised chunks x (N, H, A) with real-step masks m (N, H): AdamW on the
    nested-dropout reconstruction loss, a 50-step warmup then cosine decay, batches of 128 drawn
    from a generator of its own `seed`, clipped gradients (without clipping, one of two inits
    lost the coarse-to-fine ordering). on_step(step, loss) after each step."""
    opt = torch.optim.AdamW(oat.parameters(), 1e-3, weight_decay=0.0, fused=True)   # fused: ~15% of a step here
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * s / steps)))
    g = torch.Generator().manual_seed(seed)
    for step in range(steps):
        i = torch.randint(len(x), (128,), generator=g)
        _, loss = oat(x[i], m[i])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(oat.parameters(), 1.0)
        opt.step()
        sched.step()
        if on_step is not None:
            on_step(step + 1, loss.item())


if __name__ == "__main__":
    torch.manual_seed(0)
    cfg = OATConfig()
    oat = OAT(cfg)
    t = torch.linspace(0, 1, cfg.horizon)[None, :, None]
    # Smooth random chunks: a random start, velocity and curvature per dimension.
    def chunks(n):
        c = torch.randn(n, 3, cfg.action_dim)
        return (c[:, :1] + c[:, 1:2] * t + 0.5 * c[:, 2:] * t ** 2).clamp(-3, 3)
    train = chunks(4096)
    oat.normalizer.fit(train.reshape(-1, cfg.action_dim))
    fit(oat, oat.normalizer.normalize(train), torch.ones(train.shape[:2], dtype=torch.bool), steps=150, seed=0)
    held = oat.normalizer.normalize(chunks(512))
    with torch.no_grad():
        z, ids = oat.encode(held, return_ids=True)
        errs = {k: F.mse_loss(oat.decode(z, k), held).item() for k in cfg.keep_choices}
    print(f"OAT {sum(p.numel() for p in oat.parameters()) / 1e3:.0f}k params; actions {tuple(held.shape)} -> "
          f"z {tuple(z.shape)}, ids {tuple(ids.shape)} (max id {ids.max().item()} < 1000)")
    print("held-out reconstruction MSE by prefix length k:", {k: round(v, 4) for k, v in errs.items()})
