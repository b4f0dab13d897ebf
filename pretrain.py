"""Stage one: pretrain the VLM on the sim's stand-in for the web, before it ever sees a robot.

    python pretrain.py            # corpus -> pretraining -> pretrained/ (config.json, model.safetensors, card.json)
    python pretrain.py --eval     # the stage's benchmark on held-out scenes (pretrained against untrained)
    python train.py --task stack --vlm-init pretrained

Every VLA the paper stands beside starts from a pretrained VLM (pi0.5 from PaliGemma, whose
pretraining is a mix of captioning, grounding, detection and VQA over one prefix-LM). At nano
scale the corpus is the sim's (world/corpus.py: random scenes, each with its clean twin, and
a grammar of referring expressions, instructions and questions), and the mix has three terms,
each switched off by a zero weight:
  ground      the poses of the objects the text refers to, from the prefix summary (cm)
  answer      questions answered as classification over corpus.ANSWERS (colour of X, is X on
              Y, how many blocks, which is left)
  invariance  the perturbed view with a reworded text regresses, feature by feature, to a
              stop-gradient of its clean twin read with the plain wording (SODA, arXiv
              2011.13389, with exact pairs): every layer's image K/V, which the expert reads,
              and the summary, which its adaLN reads
Grounding trains alone for the first `mix_from` steps: either other term on from the start held
it at a constant predictor's loss (docs/EXPERIMENTS.md). The VLM is the policy's own (vlm.VLMConfig at its defaults, the tokenizer fixed by the
corpus vocabulary). What train.py --vlm-init takes from it is the stem with FiLM, the ViT, the
word embeddings and the transformer blocks; the latent queries, z_head and the grounding head
are the robot stage's new parameters and start fresh, as the paper's latent queries do.

Shapes: B batch, V cameras (2), H, W image size, L text tokens, D width, N prefix tokens.
"""
import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import sim_ur7e
from checkpoint import git_commit, load_pretrained, pretrained_config, save_atomic, save_pretrained
from progress import Progress, machine_line
from runtime import refuse
from vlm import VLM, VLMConfig, random_shifts, shift_images
from world import corpus as C
from world import perturbations as P

HERE = os.path.dirname(os.path.abspath(__file__))
CORPUS_SEED0, HELD_OUT_SEED0 = 10 ** 7, 2 * 10 ** 7     # far from every episode seed (world.tasks)


@dataclass
class PretrainConfig:
    scenes: int = 24000          # corpus scenes (two renders each: perturbed and clean twin)
    steps: int = 10000
    batch_size: int = 64
    lr: float = 2e-3             # peak; 200-step warmup, cosine decay
    plus_p: float = 0.8          # the chance each plus dimension is on in a corpus scene (training slices only)
    ground: float = 1.0          # weights of the three terms; 0 switches one off
    answer: float = 0.3
    invariance: float = 0.1
    # Steps of grounding alone before the other two terms join. Either one on from the first step
    # kept grounding at the constant predictor's loss for hundreds of steps (docs/EXPERIMENTS.md):
    # the questions' answer priors and the invariance (ignore the image, and the twins agree) are
    # both easier than seeing, and their gradients hold the features where seeing never starts.
    mix_from: int = 2000
    seed: int = 0


HELP = {"scenes": "corpus scenes, rendered once and cached in --data", "steps": "optimisation steps",
        "batch_size": "scenes a step, one text each", "lr": "peak learning rate (200-step warmup, cosine decay)",
        "plus_p": "the chance each plus dimension is on in a corpus scene, from its training slices",
        "ground": "weight of the grounding term (0 = off)", "answer": "weight of the question term (0 = off)",
        "invariance": "weight of the twin invariance term (0 = off)",
        "mix_from": "steps of grounding alone before the question and invariance terms join", "seed": "init and batches"}


def vlm_config():
    """The policy's VLM (train.py's defaults) with the corpus's tokenizer; no robot heads."""
    return VLMConfig(vocab=tuple(C.vocabulary()), ground_dim=0)


# ---------------------------------------------------------------- 1. the corpus
def load_or_make_corpus(cfg, data_dir, log):
    """The corpus (world.corpus.corpus_shards: rendered once on two processes, cached) as tensors."""
    parts, minutes = C.corpus_shards(cfg.scenes, cfg.plus_p, data_dir, CORPUS_SEED0, log)
    facts = [{k: np.array(v) if k in ("present", "pos") or (k == "basket" and v is not None) else v
              for k, v in f.items()} for p in parts for f in p["facts"]]
    return {"images": torch.from_numpy(np.concatenate([p["images"] for p in parts])),
            "twins": torch.from_numpy(np.concatenate([p["twins"] for p in parts])), "facts": facts,
            "minutes": minutes}


# ---------------------------------------------------------------- 2. the objectives
# Grounding targets in table units: centred on the workspace and scaled to about unit spread.
POSE_MEAN, POSE_SCALE = torch.tensor([0.47, 0.0, 0.05]), torch.tensor([0.1, 0.16, 0.05])


class PartNorm(nn.Module):
    """LayerNorm over each of the summary's three parts (image | words | state) on its own: one
    part growing (the words, which alone answer half a question) cannot drown the image's."""

    def __init__(self, width):
        super().__init__()
        self.ln = nn.LayerNorm(width)

    def forward(self, x):
        return self.ln(x.unflatten(-1, (3, -1))).flatten(-2)                            # (B, 3D)


class Heads(nn.Module):
    """The stage's own heads on the VLM's prefix summary (B, 3D); the robot stage drops them."""

    def __init__(self, width):
        super().__init__()
        mlp = lambda n: nn.Sequential(PartNorm(width), nn.Linear(3 * width, 2 * width), nn.GELU(), nn.Linear(2 * width, n))
        self.ground, self.answer = mlp(6), mlp(len(C.ANSWERS))


def make_batch(corpus, idx, vlm, rng, g=None, banned=frozenset(), kind=None):
    """Scenes idx with one text each (world.corpus.describe): the perturbed view and its clean twin,
    both shifted alike when g is given (training), tokenised text and its plain wording, targets."""
    said = [C.describe(corpus["facts"][i], rng, banned, kind) for i in idx]
    images, twins = corpus["images"][idx], corpus["twins"][idx]                         # (B, V, H, W, 3) each
    if g is not None:                               # one shift for a view and its twin: the pairs stay exact
        shifts = random_shifts(images.shape[0] * images.shape[1], g)
        images, twins = shift_images(images, shifts), shift_images(twins, shifts)
    return {"images": images, "twins": twins, "text": vlm.tokenizer([s["text"] for s in said]),
            "plain": vlm.tokenizer([s["plain"] for s in said]),
            "state": torch.tensor([[corpus["facts"][i]["opening"]] for i in idx], dtype=torch.float32),
            "ground": (torch.tensor(np.stack([s["ground"] for s in said]), dtype=torch.float32) - POSE_MEAN) / POSE_SCALE,
            "ground_mask": torch.tensor(np.stack([s["ground_mask"] for s in said]), dtype=torch.float32),
            "answer": torch.tensor([s["answer"] for s in said])}


def image_features(out, n_img):
    """What the invariance term compares: every layer's image-token K and V, and the summary."""
    return [t[:, :, :n_img] for kv in out["prefix_kv"] for t in kv] + [out["summary"]]


def invariance_loss(out, ref, n_img):
    """Mean over the features of MSE(perturbed, stop-gradient(clean)) / the clean's variance: a
    ratio a collapse to constants cannot shrink. No gradient reaches `ref`."""
    terms = [F.mse_loss(a, b.detach()) / (b.detach().var() + 1e-6)
             for a, b in zip(image_features(out, n_img), image_features(ref, n_img))]
    return sum(terms) / len(terms)


def losses(vlm, heads, batch, cfg, step=None):
    """-> (total, {term: value}); a term with weight 0 is not computed, nor (before cfg.mix_from,
    when a step is given) are the answer and invariance terms."""
    if step is not None and step < cfg.mix_from:
        cfg = PretrainConfig(**{**asdict(cfg), "answer": 0.0, "invariance": 0.0})
    out = vlm(batch["images"], batch["text"], batch["state"])
    terms = {}
    if cfg.ground > 0:
        err = F.smooth_l1_loss(heads.ground(out["summary"]).view(-1, 2, 3), batch["ground"], reduction="none").mean(-1)
        terms["ground"] = (err * batch["ground_mask"]).sum() / batch["ground_mask"].sum().clamp(min=1)
    if cfg.answer > 0:
        ok = batch["answer"] >= 0
        terms["answer"] = F.cross_entropy(heads.answer(out["summary"][ok]), batch["answer"][ok]) if ok.any() else \
            out["summary"].sum() * 0
    if cfg.invariance > 0:
        with torch.no_grad():
            ref = vlm(batch["twins"], batch["plain"], batch["state"])
        terms["invariance"] = invariance_loss(out, ref, n_image_tokens(vlm.cfg))
    return sum(getattr(cfg, k) * v for k, v in terms.items()), terms


def n_image_tokens(cfg):
    return cfg.n_cams * ((cfg.image_size // cfg.patch) ** 2 + cfg.global_token)


# ---------------------------------------------------------------- 3. training (resumable)
def optimizer(vlm, heads, cfg):
    decay, no_decay = [], []
    for n, p in list(vlm.named_parameters()) + list(heads.named_parameters()):
        (no_decay if p.ndim < 2 or "pos" in n or "queries" in n else decay).append(p)
    return torch.optim.AdamW([{"params": decay, "weight_decay": 0.01}, {"params": no_decay, "weight_decay": 0.0}],
                             lr=cfg.lr, betas=(0.9, 0.95))


def train(cfg, corpus, ckpt_path, resume, log):
    """AdamW on the mix, checkpointed atomically every 500 steps; -> (vlm, heads, minutes)."""
    torch.manual_seed(cfg.seed)
    vlm, heads = VLM(vlm_config()), Heads(VLMConfig.width)
    opt, step, minutes = optimizer(vlm, heads, cfg), 0, 0.0
    g, rng = torch.Generator().manual_seed(cfg.seed), np.random.default_rng(cfg.seed)
    if resume:
        try:
            ck = torch.load(ckpt_path, weights_only=False)     # our own file: numpy RNG state inside
        except Exception:
            refuse(f"--resume: {ckpt_path} is not a pretraining checkpoint, or it is damaged")
        if ck["config"] != asdict(cfg):
            refuse(f"--resume: {ckpt_path} was made with {ck['config']}, not {asdict(cfg)}")
        vlm.load_state_dict(ck["vlm"])
        heads.load_state_dict(ck["heads"])
        opt.load_state_dict(ck["opt"])
        g.set_state(ck["g"])
        rng.bit_generator.state, step, minutes = ck["rng"], ck["step"], ck["minutes"]
        log(f"resumed {ckpt_path} at step {step}")
    banned, bar, t0 = frozenset(C.test_instructions()), Progress("pretrain", cfg.steps), time.time()
    while step < cfg.steps:
        lr = cfg.lr * min(1.0, (step + 1) / 200) * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        for gp in opt.param_groups:
            gp["lr"] = lr
        idx = torch.randint(len(corpus["images"]), (cfg.batch_size,), generator=g)
        loss, terms = losses(vlm, heads, make_batch(corpus, idx, vlm, rng, g, banned), cfg, step)
        # A diverged mix stops before the optimiser steps on it (without grounding, the invariance
        # term fell to 0, then overflowed to inf and NaN: docs/EXPERIMENTS.md, 2026-12-24).
        if not torch.isfinite(loss):
            refuse(f"pretrain: the loss is {loss.item()} at step {step + 1} "
                   f"({', '.join(f'{k} {v.item():.3g}' for k, v in terms.items())}); stopped, the last "
                   f"checkpoint ({ckpt_path}, every 500 steps) holds the last finite weights")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(list(vlm.parameters()) + list(heads.parameters()), 1.0)
        opt.step()
        step += 1
        bar.update(step, " ".join(f"{k} {v.item():.3f}" for k, v in terms.items()))
        if step % 500 == 0 or step == cfg.steps:
            save_atomic({"vlm": vlm.state_dict(), "heads": heads.state_dict(), "opt": opt.state_dict(), "g": g.get_state(),
                         "rng": rng.bit_generator.state, "step": step, "config": asdict(cfg),
                         "minutes": minutes + (time.time() - t0) / 60}, ckpt_path)
    return vlm, heads, minutes + (time.time() - t0) / 60


# ---------------------------------------------------------------- 5. the stage's benchmark
CONDITIONS = ("clean",) + P.PERTURBATIONS


@torch.no_grad()
def benchmark(vlm, heads, scenes=200):
    """On held-out task scenes (half stack, half pick_place), clean and under each plus dimension
    at its *test* slices: the grounding error (cm, mean over the two objects an instruction names)
    for the scene's own instruction, and the accuracy of a grammar question, beside the share of
    its commonest answer. -> {condition: {ground_cm, answer_acc, answer_majority}}."""
    vlm.eval()
    res = {}
    for cond in CONDITIONS:
        rng, err, hit, answers = np.random.default_rng(0), [], [], []
        for task in sim_ur7e.TASKS:
            part = C.render_scenes(range(HELD_OUT_SEED0, HELD_OUT_SEED0 + scenes // 2), {} if cond == "clean" else {cond: 1.0},
                                 "test", task=task)
            part["images"], part["twins"] = torch.from_numpy(part["images"]), torch.from_numpy(part["twins"])
            for lo in range(0, len(part["facts"]), 50):
                idx = torch.arange(lo, min(lo + 50, len(part["facts"])))
                facts = [part["facts"][i] for i in idx]
                q = make_batch(part, idx, vlm, rng, kind="question")
                out = vlm(q["images"], vlm.tokenizer([f["instruction"] for f in facts]), q["state"])
                goal = [[f["pos"][C.NAMES.index(f["slots"][0])],
                         f["pos"][C.NAMES.index(f["slots"][1])] if f["slots"][1] else [*f["basket"], 0.0]] for f in facts]
                pred = heads.ground(out["summary"]).view(-1, 2, 3) * POSE_SCALE + POSE_MEAN
                err += (pred - torch.tensor(np.array(goal), dtype=torch.float32)).norm(dim=-1).mean(1).tolist()
                hit += (heads.answer(vlm(q["images"], q["text"], q["state"])["summary"]).argmax(-1) == q["answer"]).tolist()
                answers += q["answer"].tolist()
        res[cond] = {"ground_cm": 100 * float(np.mean(err)), "answer_acc": float(np.mean(hit)),
                     "answer_majority": max(answers.count(a) for a in set(answers)) / len(answers)}
    return res


def figure(res, path):
    """Grounding error and question accuracy by condition, pretrained against untrained."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.4))
    x = np.arange(len(CONDITIONS))
    for ax, key, label in zip(axes, ("ground_cm", "answer_acc"), ("grounding error (cm)", "question accuracy")):
        for k, (name, r) in enumerate(res.items()):
            ax.bar(x + 0.4 * k - 0.2, [r[c][key] for c in CONDITIONS], 0.4, label=name)
        if key == "answer_acc":        # what answering every question with the commonest answer gets
            ax.scatter(x, [res["pretrained"][c]["answer_majority"] for c in CONDITIONS], marker="_", s=300, c="k",
                       label="the commonest answer", zorder=3)
            ax.set_ylim(0, 1.25)
            ax.legend(ncol=3, loc="upper center", fontsize=8)
        ax.set_xticks(x, CONDITIONS, rotation=30)
        ax.set_title(f"{label}, held-out scenes, test slices")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# ---------------------------------------------------------------- the command line
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.error = refuse
    d = PretrainConfig()
    for f in fields(PretrainConfig):
        p.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(d, f.name)), default=getattr(d, f.name),
                       help=f"{HELP[f.name]} (default {getattr(d, f.name)})")
    p.add_argument("--out", default=os.path.join(HERE, "pretrained"), help="folder for the weights and their card")
    p.add_argument("--data", default="data", help="cache folder for the corpus")
    p.add_argument("--resume", action="store_true", help="continue the pretraining checkpoint in out/")
    p.add_argument("--overwrite", action="store_true", help="start again over a pretraining checkpoint in out/")
    p.add_argument("--eval", action="store_true", help="only the stage's benchmark of --out, beside an untrained VLM")
    p.add_argument("--eval-scenes", type=int, default=200, help="held-out scenes per condition")
    args = p.parse_args(argv)
    if args.scenes < 1 or args.steps < 1 or args.batch_size < 1 or min(args.ground, args.answer, args.invariance,
                                                                           args.mix_from) < 0:
        refuse("--scenes, --steps and --batch-size must be positive, the weights and --mix-from not negative")
    return args


def main(argv=None):
    args = parse_args(argv)
    cfg = PretrainConfig(**{f.name: getattr(args, f.name) for f in fields(PretrainConfig)})
    log = lambda msg: print(msg, flush=True)
    name = os.path.basename(os.path.normpath(args.out))
    if args.eval:
        try:
            return evaluate_folder(args.out, args.eval_scenes, name, log)
        except ValueError as e:
            refuse(f"--eval: {e}")
    ckpt = os.path.join("out", f"pretrain_{name}", "ckpt.pt")
    if os.path.exists(ckpt) and not (args.resume or args.overwrite):
        refuse(f"{ckpt} holds a pretraining run: add --resume to continue it or --overwrite to start again")
    log(f"machine: {machine_line()}")
    t0 = time.time()
    corpus = load_or_make_corpus(cfg, args.data, log)
    vlm, heads, train_min = train(cfg, corpus, ckpt, args.resume and os.path.exists(ckpt), log)
    corpus_min = corpus.pop("minutes")          # 0 where the corpus came from the cache
    del corpus
    res = benchmark(vlm, heads, args.eval_scenes)
    card = {"commit": git_commit(), "command": " ".join(["python pretrain.py"] + (sys.argv[1:] if argv is None else argv)),
            "config": asdict(cfg), "corpus_scenes": cfg.scenes, "corpus_minutes": round(corpus_min, 1), "steps": cfg.steps,
            "train_minutes": round(train_min, 1), "minutes": round((time.time() - t0) / 60, 1), "cpu": machine_line(0.2),
            "held_out": res}
    save_pretrained(vlm, args.out, card)
    save_heads(heads, args.out)
    log(f"pretrained/: {json.dumps(res)}; {card['minutes']} min in all -> {args.out}")


def save_heads(heads, folder):
    from safetensors.torch import save_file
    save_file({k: v.contiguous() for k, v in heads.state_dict().items()}, os.path.join(folder, "heads.safetensors"))


def evaluate_folder(folder, scenes, name, log):
    """The benchmark of folder's VLM (with its heads) beside the same VLM untrained: results/pretrain_<name>.*"""
    from safetensors.torch import load_file
    torch.manual_seed(0)
    untrained, fresh_heads = VLM(pretrained_config(folder)), Heads(VLMConfig.width)
    vlm, heads = VLM(pretrained_config(folder)), Heads(VLMConfig.width)
    load_pretrained(vlm, folder)
    heads.load_state_dict(load_file(os.path.join(folder, "heads.safetensors")))
    res = {"pretrained": benchmark(vlm, heads, scenes), "untrained": benchmark(untrained, fresh_heads, scenes)}
    for cond in CONDITIONS:
        log(f"{cond:11s} grounding {res['pretrained'][cond]['ground_cm']:5.1f} cm (untrained "
            f"{res['untrained'][cond]['ground_cm']:5.1f})  questions {res['pretrained'][cond]['answer_acc']:.1%} "
            f"(untrained {res['untrained'][cond]['answer_acc']:.1%}, the commonest answer "
            f"{res['pretrained'][cond]['answer_majority']:.1%})")
    os.makedirs("results", exist_ok=True)
    with open(os.path.join("results", f"pretrain_{name}.json"), "w") as f:
        json.dump({"commit": git_commit(), "cpu": machine_line(0.2), "scenes": scenes, **res}, f, indent=1)
    figure(res, os.path.join("results", f"pretrain_{name}.png"))
    log(f"wrote results/pretrain_{name}.json and .png")


if __name__ == "__main__":
    main()
