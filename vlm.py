"""Tiny VLM: a ViT shared by both cameras, a word tokenizer, a state token, and 8 masked
latent query tokens whose hidden states predict OAT latents (CAC-VLA Sec. 3.2).

Shapes: B batch, V cameras (2), P patches per camera, L text tokens, K latent query
tokens, C latent dim (4), N prefix tokens (V*P + L + 1), D width, h heads, d head dim.

Token blocks: [image | text | state] = prefix (bidirectional), then [K queries] that read
the prefix and, causally, each other. The prefix never reads the queries, and the
expert reads only the prefix K/V: queries reach actions only through z_hat.
"""
import re
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class VLMConfig:
    image_size: int = 64
    # Pixels per patch side: (64 / 32)^2 = 4 tokens per camera, plus its global token. With the
    # stem below doing most of the patchify, so few tokens still see a block a few pixels wide.
    patch: int = 32
    # Conv stem (Xiao et al., arXiv 2106.14881): stride-2 3x3 convs with these channels do most
    # of the patchify. A block is a few pixels in the front view, and one linear 32x32 patch
    # could not place it. () gives the plain ViT patch embedding.
    stem: tuple = (8, 16, 32)
    # CoordConv (arXiv 1807.03247): pixel x and y as two extra input channels, so the features
    # say *where* a block is, which conv nets and ViTs otherwise learn slowly.
    coords: bool = True
    # One extra token per camera: the whole stem map, flattened, through one Linear. Its
    # position-specific weights learn "where is the block" faster than attention over patches.
    global_token: bool = True
    # FiLM (arXiv 1709.07871; RT-1, arXiv 2212.06817): the instruction scales and shifts every
    # stem channel, so the image features already say where *the named* block is.
    film: bool = True
    film_dim: int = 16       # per-word embedding; the FiLM text code is all word slots, flattened
    n_cams: int = 2
    width: int = 96
    heads: int = 4           # 4 heads of 24
    vit_layers: int = 1      # per-camera blocks before fusion
    layers: int = 2          # transformer over [image | text | state | queries]; the expert matches it
    mlp_ratio: int = 2       # every transformer MLP (VLM and expert) is D -> mlp_ratio * D -> D (ViT: 4)
    n_queries: int = 8       # K; 0 gives the pi0.5-style baseline with no latent path
    # Grounding head: the prefix summary also regresses the poses of the objects the
    # instruction names (training only, from the sim's true state: demos.grounding_targets,
    # 9 values). It stands in for the pretrained VLM the paper starts from, which already
    # knows where "the red block" is. 0 switches it off.
    ground_dim: int = 9
    latent_dim: int = 4
    state_dim: int = 1
    max_text: int = 16
    vocab: tuple = ()        # instruction words; see world.tasks.instruction_vocabulary()
    # GELU everywhere: "none" = exact erf, as in ViT ("tanh", PyTorch's approximation, costs several
    # times as much on CPU).
    gelu: str = "none"
    # Input scaling. "channel": each image's channels to zero mean and unit spread over its own
    # pixels (instance normalisation of the input), so a brighter, dimmer or tinted light -- a
    # gain per colour channel -- reaches the stem unchanged. "fixed": grey levels to [-1, 1].
    image_norm: str = "channel"


class WordTokenizer:
    """Lower-case words -> ids; 0 = <pad>, 1 = <unk> (paraphrases with new words still run)."""

    def __init__(self, vocab, max_len):
        self.itos = ["<pad>", "<unk>"] + sorted(set(vocab))
        self.stoi = {w: i for i, w in enumerate(self.itos)}
        self.max_len = max_len

    def __call__(self, texts):
        ids = torch.zeros(len(texts), self.max_len, dtype=torch.long)                 # (B, L)
        for i, t in enumerate(texts):
            for j, w in enumerate(re.findall(r"[a-z]+", t.lower())[:self.max_len]):
                ids[i, j] = self.stoi.get(w, 1)
        return ids


class Attention(nn.Module):
    """Multi-head attention that exposes its K/V and can prepend someone else's (joint attention)."""

    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, mask=None, prefix_kv=None):
        """x (B, N, D) normalised; mask bool (B|1, 1, N, N_prefix+N), True = may attend.
        Returns out (B, N, D) and this layer's own (k, v), each (B, h, N, d)."""
        B, N, D = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        kk, vv = (k, v) if prefix_kv is None else (torch.cat([prefix_kv[0], k], 2), torch.cat([prefix_kv[1], v], 2))
        out = F.scaled_dot_product_attention(q, kk, vv, attn_mask=mask)                  # (B, h, N, d)
        return self.proj(out.transpose(1, 2).reshape(B, N, D)), (k, v)


class MLP(nn.Sequential):
    def __init__(self, dim, gelu="none", ratio=4):
        super().__init__(nn.Linear(dim, ratio * dim), nn.GELU(approximate=gelu), nn.Linear(ratio * dim, dim))


class Block(nn.Module):
    """Pre-LN transformer block."""

    def __init__(self, dim, heads, gelu="none", mlp_ratio=4):
        super().__init__()
        self.ln1, self.attn, self.ln2 = nn.LayerNorm(dim), Attention(dim, heads), nn.LayerNorm(dim)
        self.mlp = MLP(dim, gelu, mlp_ratio)

    def forward(self, x, mask=None):
        a, kv = self.attn(self.ln1(x), mask)
        x = x + a
        return x + self.mlp(self.ln2(x)), kv


class ConvStem(nn.Module):
    """Stride-2 3x3 convs over the image plus two coordinate channels, each conv FiLM-ed by
    the instruction. The patchify that turns the map into tokens is the VLM's own module."""

    def __init__(self, cfg: VLMConfig, n_words):
        super().__init__()
        self.cfg = cfg
        convs, c_in = [], 3 + 2 * cfg.coords
        for c in cfg.stem:
            convs.append(nn.Conv2d(c_in, c, 3, 2, 1))
            c_in = c
        self.act, self.out_channels = nn.GELU(approximate=cfg.gelu), c_in
        if cfg.film:
            # Flattened word slots keep the word order ("stack A on B" != "stack B on A"); a mean
            # of words cannot, and a one-layer text transformer generalised worse in a probe.
            self.film_words = nn.Embedding(n_words, cfg.film_dim, padding_idx=0)
            self.film_text = nn.Sequential(nn.Linear(cfg.film_dim * cfg.max_text, cfg.width), nn.GELU(approximate=cfg.gelu))
            self.film = nn.ModuleList([nn.Linear(cfg.width, 2 * c) for c in cfg.stem])
            for f in self.film:           # zero init: training starts from the plain stem
                nn.init.zeros_(f.weight)
                nn.init.zeros_(f.bias)
        # Registered after FiLM, so that the parameter order (and with it the optimiser state's) stays.
        self.convs = nn.ModuleList(convs)

    def forward(self, x, text):
        """x (B*V, H, W, 3) in [-1, 1], text (B, L) -> feature map (B*V, c, H/2**n, W/2**n)."""
        BV, H, W, _ = x.shape
        if self.cfg.coords:
            yy, xx = torch.meshgrid(torch.linspace(-1, 1, H, device=x.device), torch.linspace(-1, 1, W, device=x.device),
                                    indexing="ij")
            x = torch.cat([x, torch.stack([xx, yy], -1).expand(BV, -1, -1, -1)], -1)     # (B*V, H, W, 5)
        # Channels-last memory (the images arrive as (H, W, 3)), viewed as NCHW: oneDNN's
        # convolutions run about twice as fast on it.
        x = x.permute(0, 3, 1, 2)
        if not self.cfg.film:
            for conv in self.convs:
                x = self.act(conv(x))
            return x
        V = BV // text.shape[0]
        words = self.film_words(text)                                                   # (B, L, film_dim)
        code = self.film_text(words.flatten(1)).repeat_interleave(V, 0)                      # (B*V, D)
        for conv, film in zip(self.convs, self.film):
            gamma, beta = film(code)[..., None, None].chunk(2, 1)                        # (B*V, c, 1, 1) each
            x = self.act(conv(x) * (1 + gamma) + beta)                                   # conv, FiLM, GELU
        return x


class VLM(nn.Module):
    def __init__(self, cfg: VLMConfig):
        super().__init__()
        self.cfg = cfg
        D, P = cfg.width, (cfg.image_size // cfg.patch) ** 2
        if cfg.image_norm not in ("fixed", "channel"):
            raise ValueError(f"image_norm must be 'fixed' or 'channel', got {cfg.image_norm!r}")
        self.tokenizer = WordTokenizer(cfg.vocab, cfg.max_text)
        self.stem = ConvStem(cfg, len(self.tokenizer.itos))
        rest = cfg.patch // 2 ** len(cfg.stem)                  # what the stem leaves to the patchify
        if rest < 1 or rest * 2 ** len(cfg.stem) != cfg.patch:
            raise ValueError(f"patch {cfg.patch} must be 2**len(stem) ({2 ** len(cfg.stem)}) times a whole number")
        c_in = self.stem.out_channels
        self.patchify = nn.Conv2d(c_in, D, rest, rest)          # stem map -> one token per patch
        side = cfg.image_size // 2 ** len(cfg.stem)
        self.global_in = nn.Linear(c_in * side * side, D) if cfg.global_token else None
        self.patch_pos = nn.Parameter(torch.randn(P, D) * 0.02)
        self.cam_emb = nn.Parameter(torch.randn(cfg.n_cams, 1, D) * 0.02)
        self.vit = nn.ModuleList([Block(D, cfg.heads, cfg.gelu, cfg.mlp_ratio) for _ in range(cfg.vit_layers)])
        self.vit_ln = nn.LayerNorm(D)
        self.word_emb = nn.Embedding(len(self.tokenizer.itos), D)
        self.text_pos = nn.Parameter(torch.randn(cfg.max_text, D) * 0.02)
        self.state_in = nn.Linear(cfg.state_dim, D)
        self.queries = nn.Parameter(torch.randn(cfg.n_queries, D) * 0.02)
        self.blocks = nn.ModuleList([Block(D, cfg.heads, cfg.gelu, cfg.mlp_ratio) for _ in range(cfg.layers)])
        self.z_head = nn.Sequential(nn.LayerNorm(D), nn.Linear(D, cfg.latent_dim))       # W_z LN(h_q)
        self.ground = nn.Sequential(nn.LayerNorm(3 * D), nn.Linear(3 * D, cfg.ground_dim)) if cfg.ground_dim else None

    def embed_images(self, images, text):
        """images uint8 (B, V, H, W, 3), text long (B, L) -> tokens (B, V*(P+1), D)."""
        B, V, H, W = images.shape[:4]
        x = images.reshape(B * V, H, W, 3).float()                                      # (B*V, H, W, 3)
        if self.cfg.image_norm == "channel":      # + 4 grey levels: a flat image is not blown up into noise
            x = (x - x.mean((1, 2), keepdim=True)) / (x.std((1, 2), keepdim=True) + 4.0)
        else:
            x = x / 127.5 - 1.0
        feat = self.stem(x, text)                                                       # (B*V, c, h, w)
        x = self.patchify(feat).flatten(2).transpose(1, 2) + self.patch_pos             # (B*V, P, D)
        for blk in self.vit:
            x, _ = blk(x)
        x = self.vit_ln(x)
        if self.global_in is not None:
            x = torch.cat([x, self.global_in(feat.flatten(1))[:, None]], 1)            # (B*V, P+1, D)
        x = x.reshape(B, V, -1, self.cfg.width) + self.cam_emb                            # (B, V, P(+1), D)
        return x.reshape(B, -1, self.cfg.width)

    def attention_mask(self, text_valid):
        """Block mask (B, 1, T, T), True = may attend; T = N prefix + K queries."""
        B, K = text_valid.shape[0], self.cfg.n_queries
        n_img = self.cfg.n_cams * ((self.cfg.image_size // self.cfg.patch) ** 2 + self.cfg.global_token)
        valid = torch.cat([torch.ones(B, n_img, dtype=torch.bool, device=text_valid.device), text_valid,
                           torch.ones(B, 1, dtype=torch.bool, device=text_valid.device)], 1)      # (B, N)
        N = valid.shape[1]
        mask = torch.zeros(B, N + K, N + K, dtype=torch.bool, device=valid.device)
        mask[:, :, :N] = valid[:, None, :]                                   # everyone reads the valid prefix
        mask[:, N:, N:] = torch.tril(torch.ones(K, K, dtype=torch.bool, device=valid.device))  # causal queries
        return mask[:, None], valid

    def forward(self, images, text, state):
        """images uint8 (B, V, H, W, 3), text long (B, L), state (B, S) -> {z_hat (B, K, C) | None,
        prefix_kv [(k, v) per layer, each (B, h, N, d)], prefix_valid (B, N), summary (B, 3D),
        ground (B, ground_dim) | None}. The losses on z_hat and ground live in CACPolicy.forward."""
        B = images.shape[0]
        img = self.embed_images(images, text)                     # FiLM reads all max_text word slots
        # Pad slots are masked as keys and read by nothing, so the columns that no instruction in
        # the batch uses are dropped before the transformer: the same outputs, and with ~9 words in
        # 16 slots each block runs on 52 tokens instead of 59 (a quarter less time: attention and
        # the MLP's working set shrink together).
        text = text[:, :max(1, int((text != 0).sum(1).max()))]                         # (B, L')
        x = torch.cat([img, self.word_emb(text) + self.text_pos[:text.shape[1]],
                       self.state_in(state)[:, None], self.queries.expand(B, -1, -1)], 1)  # (B, N+K, D)
        mask, valid = self.attention_mask(text != 0)
        N, prefix_kv = valid.shape[1], []
        for blk in self.blocks:
            x, (k, v) = blk(x, mask)
            prefix_kv.append((k[:, :, :N], v[:, :, :N]))                    # the expert never sees query K/V
        z_hat = self.z_head(x[:, N:]) if self.cfg.n_queries else None
        # A pooled summary of the prefix (never the queries) for the expert's adaptive norm:
        # [mean of the per-camera global tokens (or of all image tokens without them) |
        #  mean of the valid words | state token].
        n_img, t_valid = N - text.shape[1] - 1, (text != 0).float()[..., None]           # (B, L, 1)
        per_cam = x[:, :n_img].reshape(B, self.cfg.n_cams, -1, self.cfg.width)          # (B, V, P(+1), D)
        words = (x[:, n_img:N - 1] * t_valid).sum(1) / t_valid.sum(1).clamp(min=1)
        image = per_cam[:, :, -1] if self.cfg.global_token else per_cam.mean(2)         # (B, V, D)
        summary = torch.cat([image.mean(1), words, x[:, N - 1]], -1)                    # (B, 3D)
        ground = self.ground(summary) if self.ground is not None else None                  # (B, ground_dim)
        return {"z_hat": z_hat, "prefix_kv": prefix_kv, "prefix_valid": valid, "summary": summary,
                "ground": ground}


# ---------------------------------------------------------------------------- training-time augmentation
# Image augmentation is part of the model's input pipeline, as openpi applies it in its model's
# preprocess_observation (train=True only); train.py calls it on every batch, eval never does.
def augment_images(images, g, pad=4):
    """Random shift per image (pad by edge replication, crop back): DrQ's cheap augmentation.
    images u8 (B, V, H, W, 3) -> same shape."""
    return shift_images(images, random_shifts(images.shape[0] * images.shape[1], g, pad), pad)


def random_shifts(n, g, pad=4):
    """One (dx, dy) in [0, 2 pad] for each of n images: (2, n)."""
    return torch.randint(0, 2 * pad + 1, (2, n), generator=g)


def shift_images(images, shifts, pad=4):
    """images u8 (B, V, H, W, 3), shifts (2, B*V) from random_shifts -> the shifted images.
    Read as one gather: output pixel (y, x) is the input's (y + dy - pad, x + dx - pad), clamped
    to the image, which is what replicate padding and a crop give, without float copies or a
    Python loop over the images (2.7x faster at batch 64)."""
    B, V, H, W, _ = images.shape
    dx, dy = shifts
    rows = (torch.arange(H) + dy[:, None] - pad).clamp(0, H - 1)                       # (B*V, H)
    cols = (torch.arange(W) + dx[:, None] - pad).clamp(0, W - 1)                       # (B*V, W)
    pixel = (torch.arange(B * V)[:, None, None] * H + rows[:, :, None]) * W + cols[:, None, :]   # (B*V, H, W)
    return images.reshape(-1, 3).index_select(0, pixel.reshape(-1)).reshape(B, V, H, W, 3)

if __name__ == "__main__":
    torch.manual_seed(0)
    cfg = VLMConfig(vocab=("put", "the", "red", "blue", "block", "in", "basket"))
    vlm = VLM(cfg)
    images = torch.randint(0, 256, (4, 2, 64, 64, 3), dtype=torch.uint8)
    text = vlm.tokenizer(["put the red block in the basket", "put the blue block in the basket",
                          "put the red block in the box", "the blue block"])
    state = torch.rand(4, 1)
    z = torch.rand(4, 8, 4) * 2 - 1                       # a stand-in for OAT latents
    out = vlm(images, text, state)
    fit = lambda z_hat: F.smooth_l1_loss(z_hat, z)        # CAC-VLA's L_align (expert.align_loss), unmasked
    loss = fit(out["z_hat"])
    print(f"VLM {sum(p.numel() for p in vlm.parameters()) / 1e6:.2f}M params; images {tuple(images.shape)} "
          f"text {tuple(text.shape)} -> z_hat {tuple(out['z_hat'].shape)}, prefix K/V per layer "
          f"{tuple(out['prefix_kv'][0][0].shape)} x {len(out['prefix_kv'])}; unseen word 'box' -> id {text[2, 6].item()}")
    opt = torch.optim.AdamW(vlm.parameters(), 1e-3)
    first = loss.item()
    for _ in range(60):
        loss = fit(vlm(images, text, state)["z_hat"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    print(f"alignment loss on one batch: {first:.4f} -> {loss.item():.5f} after 60 steps")
