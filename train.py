"""Train a CAC-VLA policy from nothing: scripted demos -> OAT tokenizer -> policy -> evaluation.

    python train.py --task stack
    torchrun --nproc_per_node 2 train.py --task stack      # DDP, same global batch

One training step (CACPolicy.forward): sample frames t of the demos; a[t:t+H] (padded and
masked past the episode's end, relative to the TCP pose at t) is the expert's target and,
through the frozen OAT encoder, z_oat (B, 8, 4). The VLM reads both cameras, the
instruction and the gripper opening and predicts z_hat; the expert denoises the chunk
reading the VLM's prefix K/V and, through the context gate, phi_c of the training memory.
loss = L_act (flow matching) + 0.1 * L_align (z_hat vs z_oat) + L_ground (the named
objects' poses, our stand-in for a pretrained VLM).
"""
import argparse
import glob
import hashlib
import json
import math
import os
import time
from dataclasses import asdict

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP

import sim_ur7e
from demos import demo_cache, get_batch, load_or_make_demos, relative_chunks, training_tensors
from progress import Progress, machine_line
from rollout import evaluate, evaluate_chains
from runtime import (budget_steps, check_ranges, expected_success, forecast_minutes, on_rank0_first,
                     refuse, remove_stale_temp_files, setup_device)
from checkpoint import FORMAT, config_from_json, git_commit, load_policy, load_pretrained, pretrained_config, save_atomic
from expert import VARIANTS, CACPolicy, PolicyConfig
from oat import OAT, OATConfig, fit as fit_oat
from vlm import VLM, VLMConfig
from world import perturbations, tasks

OAT_VERSION = 5           # part of the tokenizer cache's name: bump it when the tokenizer's training changes
CHUNK = 10                # H_e: the chunk the expert predicts; OAT encodes H_l = H_e unless --latent-horizon
# The consistency loss's default weight per task, each chosen on validation seeds by a rule fixed in advance
# (docs/EXPERIMENTS.md has the runs behind each).
CONSISTENCY = {"stack": 1.0, "pick_place": 3.0, "all": 1.0}
# Policy steps per task: one policy for every subtask of the chain world needs more updates than one task
# (the budget chosen on validation chains: docs/EXPERIMENTS.md).
STEPS = {"stack": 6000, "pick_place": 6000, "all": 12000}
# The EMA of the weights that checkpoints keep and eval reads: its decay ramps up as (1 + step) / (10 + step),
# so the first steps are not averaged with the random init, to this cap (~1000 steps averaged).
EMA = 0.999
SAVE_EVERY = 500          # steps between the atomically written checkpoints that --resume continues from


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.error = refuse                                   # a usage error, too, in one line (not the whole usage)
    run_arguments(p.add_argument_group("the run"))
    recipe_arguments(p.add_argument_group("the model and its data (the paper's deviations: README)"))
    args = p.parse_args(argv)
    applies = args.setting == "plus" and VARIANTS[args.variant][1]
    args.steps = STEPS[args.task] if args.steps is None else args.steps
    if args.consistency is None:                     # the recipe's default, where it applies
        args.consistency = CONSISTENCY[args.task] if applies else 0.0
    check_ranges(args, RANGES)
    if args.consistency > 0 and not applies:
        refuse("--consistency acts on z_hat in the plus setting: it needs --setting plus and a variant with "
               "latent queries (cac, no_gate, no_latent)")
    if args.resume and args.overwrite:
        refuse("--resume continues the run in --out and --overwrite starts it again: choose one")
    return args


def run_arguments(g):
    g.add_argument("--task", default="stack", choices=sim_ur7e.TASKS + ("all",),
                   help="which sim task to learn; all: one policy for every subtask of the chain world (world/tasks.py), "
                        "on demos cut from the expert's chains (--demos counts subtasks)")
    g.add_argument("--variant", default="cac", choices=tuple(VARIANTS), help="model variant (paper ablations)")
    g.add_argument("--seed", type=int, default=0, help="seed for demos, init and sampling")
    g.add_argument("--steps", type=int, default=None, help="policy optimisation steps (default: 6000 a task, "
                                                                "12000 for --task all)")
    g.add_argument("--batch-size", type=int, default=64, help="global batch size (split across DDP ranks)")
    g.add_argument("--lr", type=float, default=2.5e-3, help="peak learning rate (a 200-step warmup, then cosine decay)")
    g.add_argument("--minutes", type=float, default=0.0,
                   help="a time budget for the whole run: --steps then follow from a training step timed here, after "
                        "the demos and the tokenizer (0 = off: the fixed --steps, the same on every machine)")
    g.add_argument("--demos", type=int, default=1000, help="scripted demonstrations to generate")
    g.add_argument("--oat-steps", type=int, default=1500, help="OAT tokenizer training steps")
    g.add_argument("--eval-episodes", type=int, default=20, help="held-out episodes at the end (0 = skip)")
    g.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="auto picks CUDA if present")
    g.add_argument("--out", default="out", help="output folder (checkpoints, logs)")
    g.add_argument("--data", default="data", help="cache folder for demos and the tokenizer")
    g.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    g.add_argument("--overwrite", action="store_true",
                   help="start again over a run already in --out (its checkpoint and log are replaced)")
    g.add_argument("--forecast", action="store_true",
                   help="first time one demo and a few steps of each model here, and print the run's expected minutes")


def recipe_arguments(g):
    g.add_argument("--width", type=int, default=VLMConfig.width, help="transformer width D")
    g.add_argument("--layers", type=int, default=VLMConfig.layers, help="VLM transformer depth (the expert matches it)")
    g.add_argument("--patch", type=int, default=VLMConfig.patch,
                   help="pixels per image patch side: (64 / patch)^2 tokens per camera, plus its global token")
    g.add_argument("--mem-self-frac", type=float, default=PolicyConfig.mem_self_frac,
                   help="fraction of samples trained with the VLM's own z_hat (not z_oat) as the expert's memory")
    g.add_argument("--ground-weight", type=float, default=PolicyConfig.ground_weight,
                   help="weight of the VLM's grounding loss on the named objects' poses (0 = off, the paper's loss only)")
    g.add_argument("--vlm-init", default="scratch",
                   help="scratch: the VLM starts from random weights; pretrained: from pretrain.py's committed pretrained/ "
                        "(or give another folder it wrote): the stem with FiLM, the ViT, the word embeddings and the "
                        "transformer blocks, while the latent queries, z_head and the grounding head start fresh")
    g.add_argument("--no-film", action="store_true", help="the instruction does not FiLM the conv stem (the paper's VLM)")
    g.add_argument("--no-summary-adaln", action="store_true",
                   help="the expert reads the VLM only through attention, not also its summary in adaLN (the paper's)")
    g.add_argument("--latent-horizon", type=int, default=CHUNK,
                   help="H_l: OAT encodes a[t:t+H_l] (the expert still predicts H_e = 10 actions; CAC-VLA Table 4)")
    g.add_argument("--setting", default="plus", choices=("clean", "plus"),
                   help="plus: demos in perturbed scenes drawn from the training ranges (world.perturbations.PLUS_RANGES), "
                        "LIBERO-Plus's supervised fine-tuning setting; clean: unperturbed scenes (zero-shot rows)")
    g.add_argument("--image-norm", default=VLMConfig.image_norm, choices=("fixed", "channel"),
                   help="VLM input scaling: channel = per-image, per-channel mean and spread (invariant to a light gain), "
                        "or fixed grey levels to [-1, 1]")
    g.add_argument("--plus-p", type=float, default=perturbations.PLUS_P,
                   help="plus setting: the chance each perturbation dimension is on in a demo scene")
    g.add_argument("--consistency", type=float, default=None,
                   help="weight of a loss pulling z_hat on a perturbed frame to a stop-gradient copy of its clean "
                        f"twin's (SODA, arXiv 2011.13389; demos gain twins; 0 = off). Default in the plus setting for a "
                        f"variant with latent queries, by task: {CONSISTENCY}; else 0")


# Numeric arguments and their ranges (low, high; None = unbounded), checked before any work.
RANGES = {"seed": (0, None), "steps": (1, None), "batch_size": (1, None), "lr": (1e-8, 1.0), "demos": (1, None),
          "oat_steps": (1, None), "eval_episodes": (0, None), "width": (8, None), "layers": (1, None),
          "mem_self_frac": (0.0, 1.0), "ground_weight": (0.0, None),
          "latent_horizon": (1, None), "plus_p": (0.0, 1.0),
          "minutes": (0.0, None), "patch": (1, 64),
          "consistency": (0.0, None)}


# --------------------------------------- 2. the policy and its action normaliser (1: demos.py)
def init_folder(args):
    """--vlm-init's folder: "pretrained" is the one committed beside this file."""
    return os.path.join(os.path.dirname(os.path.abspath(__file__)), "pretrained") if args.vlm_init == "pretrained" \
        else args.vlm_init


def vlm_config(args, ground_dim):
    """The VLM's config from the flags; a pretrained VLM (--vlm-init) fixes the tokenizer's vocabulary."""
    vocab = tuple(tasks.instruction_vocabulary(args.task)) if args.vlm_init == "scratch" else \
        pretrained_config(init_folder(args)).vocab
    return VLMConfig(width=args.width, layers=args.layers, film=not args.no_film, patch=args.patch,
                     image_norm=args.image_norm, vocab=vocab, ground_dim=ground_dim if args.ground_weight > 0 else 0)


def build_policy(args, data, device, log=print):
    """The policy, its config and its action normaliser, fitted on relative chunks. With --vlm-init,
    the VLM's shared parts are then overwritten by the pretrained ones; the rest keeps its random init."""
    vlm_cfg = vlm_config(args, data["objects"].shape[1])
    cfg = PolicyConfig(variant=args.variant, vlm=vlm_cfg, action_dim=data["actions"].shape[-1],
                       mem_self_frac=args.mem_self_frac, ground_weight=args.ground_weight,
                       horizon=CHUNK, summary_adaln=not args.no_summary_adaln,
                       consistency_weight=args.consistency)
    torch.manual_seed(args.seed)
    policy = CACPolicy(cfg).to(device)
    if args.vlm_init != "scratch":
        names = load_pretrained(policy.vlm, init_folder(args))
        log(f"vlm: {len(names)} pretrained tensors from {init_folder(args)}; fresh: latent queries, z_head, grounding head")
    chunks, masks = relative_chunks(data, policy, CHUNK)
    policy.normalizer.fit(chunks[masks].to(device))          # stats of what the model predicts: relative chunks
    return policy, chunks, masks


# ------------------------------------------------------------ 3. the frozen OAT tokenizer
def train_oat(chunks, masks, normalizer, args, key, device, log):
    """Fit OAT on normalised demo chunks (cached), then freeze it (CAC-VLA Sec. 3.4). It draws
    from its own seeded RNG stream, so a run that trains it and a run that loads it from the
    cache go on to train the same policy."""
    cfg = OATConfig(action_dim=chunks.shape[-1], horizon=chunks.shape[1])
    stats = hashlib.sha1(torch.cat([normalizer.low, normalizer.high]).cpu().numpy().tobytes()).hexdigest()[:6]
    h = "" if cfg.horizon == CHUNK else f"_h{cfg.horizon}"
    path = os.path.join(args.data, f"oat_{key}_{stats}_{args.oat_steps}{h}_v{OAT_VERSION}.pt")  # per data and normaliser
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(args.seed)
        oat = OAT(cfg).to(device)
        if os.path.exists(path):
            try:
                oat.load_state_dict(torch.load(path, map_location=device, weights_only=True))
                log(f"oat: loaded {path}")
                return oat.eval().requires_grad_(False)
            except Exception as e:
                log(f"oat: cache {path} unreadable ({e!r}); retraining")
        oat.normalizer.load_state_dict(normalizer.state_dict())
        x, m = normalizer.normalize(chunks).to(device), masks.to(device)
        n_val = max(len(x) // 10, 1)                  # last 10% of frames (whole episodes) held out
        oat.set_loss_weight(x[:-n_val], m[:-n_val])
        bar, t0 = Progress("oat", args.oat_steps), time.time()
        fit_oat(oat, x[:-n_val], m[:-n_val], args.oat_steps, args.seed, lambda s, loss: bar.update(s, f"loss {loss:.4f}"))
        log(f"oat: {args.oat_steps} steps in {time.time() - t0:.0f}s")
    oat.eval()
    with torch.no_grad():
        z = oat.encode(x[-n_val:])
        errs = {k: round(((oat.decode(z, k) - x[-n_val:]) ** 2).mean().item(), 5) for k in cfg.keep_choices}
        worst = ((oat.decode(z) - x[-n_val:]) ** 2)[m[-n_val:]].mean(0) / x[-n_val:][m[-n_val:]].var(0)
    log(f"oat: held-out MSE by prefix k {errs}; unexplained variance per dimension at k=8 "
        f"{[round(v, 3) for v in worst.tolist()]}")
    save_atomic(oat.state_dict(), path)
    return oat.requires_grad_(False)


# -------------------------------------- 4. policy training (its tensors and batches: demos.py)
def lr_at(step, args, warm=200):
    """The peak LR times the schedule: a linear warmup, then cosine decay to 0."""
    if step < warm:
        return args.lr * (step + 1) / warm
    return args.lr * 0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, args.steps - warm)))


def run_key(args):
    """The settings a checkpoint must share with the run that resumes it."""
    skip = {"resume", "overwrite", "eval_episodes", "device", "out", "data", "forecast"}
    skip |= {"vlm_init"} if args.vlm_init == "scratch" else set()     # runs from before the flag read as scratch
    return {k: v for k, v in sorted(vars(args).items()) if k not in skip}


def make_optimizer(policy, args):
    """AdamW; no weight decay on norms, biases, position tables, queries and slot embeddings."""
    decay, no_decay = [], []
    for n, p in policy.named_parameters():
        (no_decay if p.ndim < 2 or "pos" in n or "queries" in n or "slot" in n else decay).append(p)
    return torch.optim.AdamW([{"params": decay, "weight_decay": 0.01}, {"params": no_decay, "weight_decay": 0.0}],
                             lr=args.lr, betas=(0.9, 0.95), fused=True)  # fused: the optimiser step ~5x faster


class Trainer:
    """The policy, its EMA copy, the optimiser and the batch RNG, and the checkpoint that holds them."""

    def __init__(self, policy, args, task, rank, world, ckpt_path):
        self.policy, self.args, self.rank, self.world, self.path = policy, args, rank, world, ckpt_path
        self.config_json = json.dumps({"policy": asdict(policy.cfg), "task": task, "run": run_key(args)})
        self.ema = CACPolicy(config_from_json(self.config_json)).to(policy.normalizer.low.device)
        self.ema.load_state_dict(policy.state_dict())
        self.ema.requires_grad_(False)
        self.opt = make_optimizer(policy, args)
        self.gen = torch.Generator().manual_seed(args.seed * 1000 + rank)
        self.step, self.commit = 0, git_commit()

    def resume(self, log):
        device = self.policy.normalizer.low.device
        ck = load_policy(self.path, device, expect_run=run_key(self.args), expect_policy=self.policy.cfg)[1]
        self.policy.load_state_dict(ck["train_model"])
        self.ema.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.gen.set_state(ck["rng"][self.rank] if self.rank < len(ck["rng"]) else ck["rng"][0])
        torch.set_rng_state(ck["torch_rng"])
        self.step = ck["step"]
        log(f"resumed {self.path} at step {self.step}")

    def save(self):
        rngs = [torch.zeros_like(self.gen.get_state()) for _ in range(self.world)] if self.world > 1 else [self.gen.get_state()]
        if self.world > 1:
            dist.all_gather_object(rngs, self.gen.get_state())
        if self.rank == 0:
            save_atomic({"model": self.ema.state_dict(), "train_model": self.policy.state_dict(),
                         "optimizer": self.opt.state_dict(), "step": self.step, "rng": rngs,
                         "torch_rng": torch.get_rng_state(), "config": self.config_json, "format": FORMAT,
                         "commit": self.commit}, self.path)

    def update_ema(self):
        with torch.no_grad():
            d = min(EMA, (1 + self.step) / (10 + self.step))
            torch._foreach_lerp_(list(self.ema.parameters()), list(self.policy.parameters()), 1 - d)


def train_loop(trainer, model, tensors, args, log_f, log):
    """The optimisation steps; a log.jsonl record every 50 steps, a checkpoint every SAVE_EVERY."""
    policy, opt, step0 = trainer.policy, trainer.opt, trainer.step
    local_b, device = args.batch_size // trainer.world, policy.normalizer.low.device
    bar, t0, losses = Progress("policy", args.steps), time.time(), ""
    while trainer.step < args.steps:
        for gp in opt.param_groups:
            gp["lr"] = lr_at(trainer.step, args)
        i = torch.randint(len(tensors["images"]), (local_b,), generator=trainer.gen)
        info, loss = model(get_batch(tensors, i, trainer.gen, device))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        # A diverged step stops before the optimiser takes it; the norm of the averaged gradients is
        # the same on every DDP rank, so all ranks stop together, and the last checkpoint stays finite.
        if not torch.isfinite(norm):
            refuse(f"policy: the loss is {loss.item():.4g}, the gradient norm {norm.item()}, at step {trainer.step + 1}; "
                   f"stopped, the last checkpoint ({trainer.path}, every {SAVE_EVERY} steps) holds finite weights")
        opt.step()
        trainer.step += 1
        trainer.update_ema()
        step = trainer.step
        if log_f is not None and (step % 50 == 0 or step == args.steps):
            num = lambda v: None if v is None else v.item()
            rec = {"step": step, "loss": loss.item(), "l_act": num(info["l_act"]), "l_align": num(info["l_align"]),
                   "l_ground": num(info["l_ground"]), "l_cons": num(info["l_cons"]), "lr": lr_at(step - 1, args), "gate": info["gate"].tolist(),
                   "step_ms": 1000 * (time.time() - t0) / max(1, step - step0)}
            log_f.write(json.dumps(rec) + "\n")
            log_f.flush()
            fmt = lambda v: "-" if v is None else f"{v:.4f}"
            cons = "" if rec["l_cons"] is None else f" l_cons {fmt(rec['l_cons'])}"
            losses = (f"loss {fmt(rec['loss'])} l_act {fmt(rec['l_act'])} l_align {fmt(rec['l_align'])} "
                      f"l_ground {fmt(rec['l_ground'])}{cons} gate {[round(g, 4) for g in rec['gate']]}")
        bar.update(step, losses)
        if step % SAVE_EVERY == 0 or step == args.steps:
            trainer.save()
    if trainer.rank == 0:             # the EMA policy in the field's form, to hand on (eval.py reads either)
        meta = json.loads(trainer.config_json)
        trainer.ema.save_pretrained(os.path.join(os.path.dirname(trainer.path), "policy"), task=meta["task"],
                                    run=meta["run"], step=trainer.step, commit=trainer.commit)
    log(f"trained {args.steps} steps in {(time.time() - t0) / 60:.1f} min; checkpoint {trainer.path} "
        f"(and {os.path.join(os.path.dirname(trainer.path), 'policy')}/)")


# ---------------------------------------------------------- the pipeline (5: eval.evaluate)
def say_expected_success(args, log):
    """The success this many steps gave in the measured budget curve, if it covers this recipe."""
    got = expected_success(args.task, args.steps, run_key(args), defaults=run_key(parse_args(["--task", args.task])))
    log(f"expected: ~{got[0]:.0%} validation success at {args.steps} steps, from the budget curve in results/"
        f"minutes.json (measured on {got[1].split(',')[0]})" if got else
        f"expected: no budget curve in results/minutes.json covers {args.task} at this recipe and {args.steps} steps")


def refuse_to_replace(run_dir, args):
    """A second `train.py` over a run in --out would truncate its log and overwrite its
    checkpoint: refuse, before anything is written, unless --resume or --overwrite says which."""
    found = [f for f in ("ckpt.pt", "log.jsonl") if os.path.exists(os.path.join(run_dir, f))]
    if found and not (args.resume or args.overwrite):
        refuse(f"{run_dir} already holds a run ({', '.join(found)}): add --resume to continue it, --overwrite to "
               f"start it again, or give another --out")


def main(argv=None):
    args = parse_args(argv)
    device, rank, world = setup_device(args)
    run_dir = os.path.join(args.out, f"{args.task}_{args.variant}")
    refuse_to_replace(run_dir, args)
    os.makedirs(run_dir, exist_ok=True)
    if args.overwrite and rank == 0 and os.path.exists(os.path.join(run_dir, "ckpt.pt")):
        os.remove(os.path.join(run_dir, "ckpt.pt"))     # never resumed by mistake, should this run stop early
    log = (lambda msg: print(msg, flush=True)) if rank == 0 else (lambda msg: None)
    if args.batch_size % world:
        refuse(f"--batch-size {args.batch_size} must divide by the {world} DDP processes")
    try:
        if args.vlm_init != "scratch":               # a folder that does not fit the flags: refused before any demo
            load_pretrained(VLM(vlm_config(args, 9)), init_folder(args))
    except ValueError as e:
        refuse(f"--vlm-init: {e}")
    try:
        tasks.training_seeds(args.seed, args.demos)           # disjoint from validation and test seeds
    except ValueError as e:
        refuse(f"--seed/--demos: {e}")
    t_start = time.time()
    if rank == 0:
        remove_stale_temp_files(run_dir, args.data, log=log)
        log(f"machine: {machine_line()}")
    if rank == 0 and args.forecast:
        path, key = demo_cache(args)
        oat_cached = glob.glob(os.path.join(args.data, f"oat_{key}_*_{args.oat_steps}_v{OAT_VERSION}.pt"))
        mins = forecast_minutes(args, device, os.path.exists(path), bool(oat_cached), CHUNK)
        log(f"forecast: {sum(mins.values()):.0f} min (" + ", ".join(f"{k} {v:.1f}" for k, v in mins.items())
            + "), from a few steps of each phase timed here")
        say_expected_success(args, log)
    # 1. Demonstrations (demos.py), 2. the policy and its action normaliser, 3. the frozen OAT tokenizer.
    try:
        data, key = on_rank0_first(rank, world, lambda: load_or_make_demos(args, log))
    except ValueError as e:
        refuse(f"demos: {e}")
    policy, chunks, masks = build_policy(args, data, device, log)
    z_chunks, z_masks = ((chunks, masks) if args.latent_horizon == CHUNK
                         else relative_chunks(data, policy, args.latent_horizon))
    oat = on_rank0_first(rank, world, lambda: train_oat(z_chunks, z_masks, policy.normalizer, args, key, device, log))
    tensors = training_tensors(data, policy, oat, chunks, masks, z_chunks, device)
    del oat, data
    if args.minutes > 0:
        steps = [budget_steps(policy, tensors, args, time.time() - t_start, os.path.join(run_dir, "ckpt.pt"), device,
                              make_optimizer)]
        if world > 1:
            dist.broadcast_object_list(steps, src=0)                  # every rank trains as many steps
        args.steps, step_s = steps[0]
        log(f"budget: {args.minutes:g} min in all: {args.steps} policy steps" +
            (f" at {1000 * step_s:.0f} ms a step (timed here)" if step_s else " (the checkpoint's)"))
        say_expected_success(args, log)
    # 4. Train the policy (resumable), 5. a short held-out evaluation of the EMA weights.
    trainer = Trainer(policy, args, args.task, rank, world, os.path.join(run_dir, "ckpt.pt"))
    if args.resume and os.path.exists(trainer.path):
        try:
            trainer.resume(log)
        except ValueError as e:                       # damaged, or made by other settings or code
            refuse(f"--resume: {e}")
    model = DDP(policy, find_unused_parameters=policy.mode == "none") if world > 1 else policy  # gate unused
    log_f = open(os.path.join(run_dir, "log.jsonl"), "a" if args.resume else "w") if rank == 0 else None
    log(f"policy: {args.variant}, {sum(p.numel() for p in policy.parameters()) / 1e6:.2f}M params, "
        f"{len(tensors['images'])} frames, batch {args.batch_size} on {world} x {device}, {args.steps} steps")
    train_loop(trainer, model, tensors, args, log_f, log)
    if rank == 0 and args.eval_episodes > 0:
        if args.task == "all":
            res = evaluate_chains(trainer.ema.eval(), args.eval_episodes)
            log(f"held-out chains ({args.eval_episodes}, seeds from {res['seed0']}): average length "
                f"{res['avg_len']:.2f}; whole pipeline {(time.time() - t_start) / 60:.1f} min")
        else:
            res = evaluate(trainer.ema.eval(), args.task, episodes=args.eval_episodes)
            log(f"held-out eval ({args.eval_episodes} episodes, seeds from {res['seed0']}): success "
                f"{res['success']:.0%} task score {res['task_score']:.2f}; whole pipeline "
                f"{(time.time() - t_start) / 60:.1f} min")
    if world > 1:
        dist.barrier()               # rank 0 may still be saving; tearing gloo down early aborts it
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
