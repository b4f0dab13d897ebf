"""Train a CAC-VLA policy from nothing: scripted demos -> OAT tokenizer -> policy -> evaluation.

    python train.py --task stack
    torchrun --nproc_per_node 2 train.py --task stack      # DDP, same global batch

Data flow of one step (DESIGN.md): sample t in a demo; a[t:t+H] (masked past the end) is
the expert's target and, through the frozen OAT encoder, z_oat (B, 8, 4); the VLM reads
images, instruction and state and predicts z_hat; loss = L_act + 0.1 * L_align.
"""
import argparse
import hashlib
import json
import math
import os
import time
from dataclasses import asdict

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP

import sim_ur7e
from eval import EVAL_SEED0, evaluate, load_checkpoint, save_atomic, config_from_json, training_seeds
from expert import VARIANTS, CACPolicy, ExpertConfig
from oat import OAT, OATConfig
from vlm import VLMConfig

DATA_VERSION = 8          # bump when the demo format changes (8: the sim's source joins the cache key)
OAT_VERSION = 4           # bump when the tokenizer's training changes (4: loss weighted per dimension)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="stack", choices=sim_ur7e.TASKS, help="which sim task to learn")
    p.add_argument("--variant", default="cac", choices=tuple(VARIANTS), help="model variant (paper ablations)")
    p.add_argument("--seed", type=int, default=0, help="seed for demos, init and sampling")
    p.add_argument("--steps", type=int, default=6000, help="policy optimisation steps")
    p.add_argument("--batch-size", type=int, default=64, help="global batch size (split across DDP ranks)")
    p.add_argument("--lr", type=float, default=5e-4, help="peak AdamW learning rate (warmup + cosine)")
    p.add_argument("--demos", type=int, default=1000, help="scripted demonstrations to generate")
    p.add_argument("--oat-steps", type=int, default=1500, help="OAT tokenizer training steps")
    p.add_argument("--eval-episodes", type=int, default=20, help="held-out episodes at the end (0 = skip)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="auto picks CUDA if present")
    p.add_argument("--out", default="out", help="output folder (checkpoints, logs)")
    p.add_argument("--data", default="data", help="cache folder for demos and the tokenizer")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--width", type=int, default=VLMConfig.width, help="transformer width D")
    p.add_argument("--layers", type=int, default=VLMConfig.layers, help="VLM transformer depth (the expert matches it)")
    p.add_argument("--heads", type=int, default=VLMConfig.heads, help="attention heads (VLM, expert and CAC)")
    p.add_argument("--mem-self-frac", type=float, default=ExpertConfig.mem_self_frac,
                   help="fraction of samples trained with the VLM's own z_hat (not z_oat) as the expert's memory")
    p.add_argument("--ground-weight", type=float, default=ExpertConfig.ground_weight,
                   help="weight of the VLM's grounding loss on the named objects' poses (0 = off, the paper's loss only)")
    p.add_argument("--norm-quantile", type=float, default=ExpertConfig.norm_quantile,
                   help="action normaliser range: the q / 1-q quantiles (openpi's q01/q99), or min/max with 0")
    p.add_argument("--light-aug", type=float, default=0.0,
                   help="brightness augmentation: gain exp(U(-x, x)) per training image (0 = off)")
    p.add_argument("--compile", action="store_true", help="torch.compile the training step (compiles for a minute first)")
    p.add_argument("--save-every", type=int, default=500, help="checkpoint interval in steps")
    return p.parse_args(argv)


def generate_demos(task, seeds, image_size=64, noise=0.005):
    """Run the scripted expert on each seed; keep successes. Returns a dict of arrays."""
    env = sim_ur7e.UR7eEnv(task, image_size=image_size)
    cols = {k: [] for k in ("images", "state", "actions", "episode", "phase", "objects")}
    instructions = []
    for seed in seeds:
        expert = sim_ur7e.ScriptedExpert(env, noise=noise, seed=seed)
        obs, info = env.reset(seed=seed)
        rows = []
        for _ in range(env.cfg.max_steps):
            act = expert.act(obs)
            where = grounding_targets(env)
            rows.append((obs["images"], obs["state"], expert.clean_action.astype(np.float32), expert.phase, where))
            obs, _, term, trunc, info = env.step(act)
            if term or trunc:
                break
        if not info["success"]:
            continue
        for img, st, a, ph, where in rows:
            for k, v in zip(cols, (img, st, a, len(instructions), ("approach", "grasp", "move", "drop").index(ph), where)):
                cols[k].append(v)
        instructions.append(env.instruction)
    env.close()
    out = {k: np.stack(v) for k, v in cols.items()}
    out["instructions"] = np.array(instructions)
    return out


def grounding_targets(env):
    """What the VLM's grounding head regresses (training only; the policy never reads it), (9,):
    table xy of the named block and of its goal (base block / basket); the block relative to
    the TCP (xyz); the block's yaw relative to the gripper as cos/sin of 4x the angle (a cube
    looks the same every 90 deg). The relative terms were added after 8 of 9 failed stacking
    rollouts (validation seeds) sat at the block 10-30 deg off in yaw, never closing."""
    p, byaw = env.block_pose(env.target)
    tcp, tyaw = env.tcp_pose()
    rel = 4 * (byaw - tyaw)
    return np.array([*p[:2], *env.place_target()[:2], *(p - tcp), math.cos(rel), math.sin(rel)], dtype=np.float32)


def _demo_worker(job):
    return generate_demos(*job)


def load_or_make_demos(args, log):
    """Demos are cached under a key of the settings that make them; a bad cache is rebuilt."""
    # The sim's source is part of the key: an edited expert or scene must never reuse old demos
    # (a reused DATA_VERSION once loaded the demos of a reverted expert).
    with open(sim_ur7e.__file__, "rb") as f:
        sim_src = hashlib.sha1(f.read()).hexdigest()
    key = hashlib.sha1(json.dumps([DATA_VERSION, args.task, args.demos, args.seed, sim_src]).encode()).hexdigest()[:10]
    path = os.path.join(args.data, f"demos_{args.task}_{args.demos}_{key}.npz")
    if os.path.exists(path):
        try:
            with np.load(path) as f:
                data = {k: f[k] for k in f.files}
            assert len(data["images"]) == len(data["actions"]) == len(data["episode"]) > 0
            log(f"demos: loaded {len(data['instructions'])} episodes from {path}")
            return data, key
        except Exception as e:  # a partial or corrupt cache: rebuild rather than train on garbage
            log(f"demos: cache {path} unreadable ({e!r}); rebuilding")
    seeds = list(training_seeds(args.seed, args.demos))        # eval uses EVAL_SEED0 and up
    t0 = time.time()
    jobs = [(args.task, seeds[i::2]) for i in range(2)]
    with torch.multiprocessing.get_context("spawn").Pool(2) as pool:
        parts = pool.map(_demo_worker, jobs)
    data = {}
    for k in parts[0]:
        data[k] = np.concatenate([p[k] for p in parts])
    data["episode"] = np.concatenate([parts[0]["episode"], parts[1]["episode"] + len(parts[0]["instructions"])])
    os.makedirs(args.data, exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez(tmp, **data)
    os.replace(tmp, path)
    log(f"demos: {len(data['instructions'])}/{args.demos} successful episodes, {len(data['actions'])} frames "
        f"in {time.time() - t0:.0f}s -> {path}")
    return data, key


def make_chunks(data, horizon):
    """Action chunk a[t:t+H] for every frame, padded with the episode's last action and masked."""
    ep, acts = data["episode"], data["actions"]
    N = len(acts)
    idx = np.arange(N)[:, None] + np.arange(horizon)[None]                       # (N, H)
    last = np.array([np.nonzero(ep == e)[0].max() for e in range(ep.max() + 1)])[ep]  # (N,) episode end
    mask = idx <= last[:, None]
    idx = np.minimum(idx, last[:, None])
    return torch.from_numpy(acts[idx]), torch.from_numpy(mask)                       # (N, H, A), (N, H)


def train_oat(chunks, masks, normalizer, args, key, device, log):
    """Fit OAT on normalised demo chunks (cached), then freeze it (CAC-VLA Sec. 3.4)."""
    cfg = OATConfig(action_dim=chunks.shape[-1], horizon=chunks.shape[1])
    stats = hashlib.sha1(torch.cat([normalizer.low, normalizer.high]).cpu().numpy().tobytes()).hexdigest()[:6]
    path = os.path.join(args.data, f"oat_{key}_{stats}_{args.oat_steps}_v{OAT_VERSION}.pt")  # per data and normaliser
    with torch.random.fork_rng():         # the tokenizer's init depends on --seed only, not on the policy config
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
    g = torch.Generator().manual_seed(args.seed)
    n_val = max(len(x) // 10, 1)                  # last 10% of frames (whole episodes) held out
    # Weighted (stack demos, min/max units, 1500 steps): held-out MSE k=1..8 0.0231, 0.0230, 0.0231,
    # 0.0232 unweighted (x, yaw not learnt) -> 0.0188, 0.0169, 0.0119, 0.0102, every dimension within 7%.
    oat.set_loss_weight(x[:-n_val], m[:-n_val])
    opt = torch.optim.AdamW(oat.parameters(), 1e-3, weight_decay=0.0)  # 2e-3 measured 4x worse at 400 steps
    sched = torch.optim.lr_scheduler.LambdaLR(  # 50-step warmup, cosine decay
        opt, lambda s: min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * s / args.oat_steps)))
    t0 = time.time()
    for step in range(args.oat_steps):
        i = torch.randint(len(x) - n_val, (128,), generator=g)
        _, loss = oat(x[i], m[i])
        opt.zero_grad()
        loss.backward()
        # Without clipping, one of two inits (stack demos) lost the ordering: held-out MSE k=1..8
        # 0.0166, 0.0162, 0.0164, 0.0177; with it 0.0114, 0.0108, 0.0103, 0.0101.
        torch.nn.utils.clip_grad_norm_(oat.parameters(), 1.0)
        opt.step()
        sched.step()
    oat.eval()
    with torch.no_grad():
        z = oat.encode(x[-n_val:])
        errs = {k: round(((oat.decode(z, k) - x[-n_val:]) ** 2).mean().item(), 5) for k in cfg.keep_choices}
        worst = ((oat.decode(z) - x[-n_val:]) ** 2)[m[-n_val:]].mean(0) / x[-n_val:][m[-n_val:]].var(0)
    log(f"oat: {args.oat_steps} steps in {time.time() - t0:.0f}s; held-out MSE by prefix k {errs}; "
        f"unexplained variance per dimension at k=8 {[round(v, 3) for v in worst.tolist()]}")
    save_atomic(oat.state_dict(), path)
    return oat.requires_grad_(False)


def augment(images, g, pad=4, light=0.0):
    """Random shift per image (pad by edge replication, crop back): DrQ's cheap augmentation.
    light > 0 also scales each image's brightness by exp(U(-light, light)): the sim's lighting
    perturbation at severity 1 (sun x0.25 or x1.9) scales the median pixel by x0.61 or x1.47
    (6 scenes), and policies trained on one lighting failed every episode under it.
    images u8 (B, V, H, W, 3) -> same shape."""
    B, V, H, W, _ = images.shape
    x = images.reshape(B * V, H, W, 3).permute(0, 3, 1, 2).float()                      # (B*V, 3, H, W)
    padded = torch.nn.functional.pad(x, (pad,) * 4, mode="replicate")
    dx, dy = torch.randint(0, 2 * pad + 1, (2, B * V), generator=g).tolist()
    out = torch.stack([padded[k, :, dy[k]:dy[k] + H, dx[k]:dx[k] + W] for k in range(B * V)])
    if light > 0:
        gain = torch.exp((torch.rand(B * V, 1, 1, 1, generator=g) * 2 - 1) * light)     # (B*V, 1, 1, 1)
        out = (out * gain).clamp(0, 255).round()
    return out.permute(0, 2, 3, 1).reshape(B, V, H, W, 3).to(torch.uint8)


def lr_at(step, args):
    warm = 200
    if step < warm:
        return args.lr * (step + 1) / warm
    return args.lr * 0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, args.steps - warm)))


def run_key(args):
    """The settings a checkpoint must share with the run that resumes it."""
    skip = {"resume", "save_every", "eval_episodes", "device", "out", "data", "compile"}
    return {k: v for k, v in sorted(vars(args).items()) if k not in skip}


def setup_device(args):
    """(device, rank, world). torchrun sets WORLD_SIZE; gloo on CPU, nccl on CUDA."""
    want_cuda = args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda requested but torch.cuda.is_available() is False")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        dist.init_process_group("nccl" if want_cuda else "gloo")
        torch.set_num_threads(max(1, (os.cpu_count() or 2) // world))
    if want_cuda:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0"))), rank, world
    return torch.device("cpu"), rank, world


def main(argv=None):
    args = parse_args(argv)
    device, rank, world = setup_device(args)
    run_dir = os.path.join(args.out, f"{args.task}_{args.variant}")
    os.makedirs(run_dir, exist_ok=True)
    ckpt_path = os.path.join(run_dir, "ckpt.pt")
    log = (lambda msg: print(msg, flush=True)) if rank == 0 else (lambda msg: None)
    if args.batch_size % world:
        raise SystemExit(f"--batch-size {args.batch_size} must divide by the {world} DDP processes")
    if training_seeds(args.seed, args.demos).stop >= EVAL_SEED0:
        raise SystemExit("training seeds would reach the held-out evaluation seeds (>= 10**6): lower --seed/--demos")
    t_start = time.time()

    # 1. Demonstrations (rank 0 makes them, the others wait and read the cache).
    if rank == 0:
        data, key = load_or_make_demos(args, log)
    if world > 1:
        dist.barrier()
        if rank:
            data, key = load_or_make_demos(args, log)
    chunks, masks = make_chunks(data, 10)
    origin = torch.from_numpy(data["state"][:, list(ExpertConfig.relative_indices)])
    chunks[..., :origin.shape[1]] -= origin[:, None]          # relative to the TCP pose at frame t

    # 2. Policy config and the action normaliser (stored in every checkpoint).
    vlm_cfg = VLMConfig(width=args.width, layers=args.layers, heads=args.heads,
                        vocab=tuple(sim_ur7e.instruction_vocabulary()),
                        ground_dim=data["objects"].shape[1] if args.ground_weight > 0 else 0)
    cfg = ExpertConfig(variant=args.variant, vlm=vlm_cfg, action_dim=chunks.shape[-1], mem_self_frac=args.mem_self_frac,
                       ground_weight=args.ground_weight, norm_quantile=args.norm_quantile)
    torch.manual_seed(args.seed)
    policy = CACPolicy(cfg).to(device)
    policy.normalizer.fit(chunks[masks].to(device))          # stats of what the model predicts: relative chunks

    # 3. OAT tokenizer: trained once, frozen, used only to make z_oat targets.
    if rank == 0:
        oat = train_oat(chunks, masks, policy.normalizer, args, key, device, log)
    if world > 1:
        dist.barrier()
        if rank:
            oat = train_oat(chunks, masks, policy.normalizer, args, key, device, log)
    norm_chunks = policy.normalizer.normalize(chunks.to(device))
    with torch.no_grad():
        z_oat = torch.cat([oat.encode(norm_chunks[i:i + 4096]) for i in range(0, len(norm_chunks), 4096)])
    del oat

    images = torch.from_numpy(data["images"])                                     # (N, V, H, W, 3) u8
    state = torch.from_numpy(data["state"][:, list(cfg.state_indices)])
    text = policy.vlm.tokenizer(list(data["instructions"]))[torch.from_numpy(data["episode"])]
    objects = torch.from_numpy(data["objects"])
    objects = ((objects - objects.mean(0)) / objects.std(0).clamp(min=1e-3)).to(device)  # (N, 9) grounding targets
    masks = masks.to(device)

    # 4. Optimiser, EMA, resume.
    config_json = json.dumps({"policy": asdict(cfg), "task": args.task, "run": run_key(args)})
    ema = CACPolicy(config_from_json(config_json)).to(device)
    ema.load_state_dict(policy.state_dict())
    ema.requires_grad_(False)
    decay, no_decay = [], []
    for n, p in policy.named_parameters():
        (no_decay if p.ndim < 2 or "pos" in n or "queries" in n or "slot" in n else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 0.01}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=args.lr, betas=(0.9, 0.95), fused=True)  # optimiser step alone: 12.8 -> 2.3 ms
    gen = torch.Generator().manual_seed(args.seed * 1000 + rank)
    step = 0
    if args.resume and os.path.exists(ckpt_path):
        ck = load_checkpoint(ckpt_path, device, expect_run=run_key(args), expect_policy=cfg)[1]
        policy.load_state_dict(ck["train_model"])
        ema.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        gen.set_state(ck["rng"][rank] if rank < len(ck["rng"]) else ck["rng"][0])
        torch.set_rng_state(ck["torch_rng"])
        step = ck["step"]
        log(f"resumed {ckpt_path} at step {step}")
    model = DDP(policy, find_unused_parameters=policy.mode == "none") if world > 1 else policy  # gate unused
    if args.compile:
        model = torch.compile(model)
    log_f = open(os.path.join(run_dir, "log.jsonl"), "a" if args.resume else "w") if rank == 0 else None
    n_params = sum(p.numel() for p in policy.parameters())
    log(f"policy: {args.variant}, {n_params / 1e6:.2f}M params, {len(images)} frames, batch {args.batch_size} "
        f"on {world} x {device}, {args.steps} steps")

    def save(step):
        rngs = [torch.zeros_like(gen.get_state()) for _ in range(world)] if world > 1 else [gen.get_state()]
        if world > 1:
            dist.all_gather_object(rngs, gen.get_state())
        if rank == 0:
            save_atomic({"model": ema.state_dict(), "train_model": policy.state_dict(), "optimizer": opt.state_dict(),
                         "step": step, "rng": rngs, "torch_rng": torch.get_rng_state(), "config": config_json,
                         "format": "nanovla-1"}, ckpt_path)

    # 5. Train.
    t0, local_b, step0 = time.time(), args.batch_size // world, step
    while step < args.steps:
        for gp in opt.param_groups:
            gp["lr"] = lr_at(step, args)
        i = torch.randint(len(images), (local_b,), generator=gen)
        batch = {"images": augment(images[i], gen, light=args.light_aug).to(device), "text": text[i].to(device),
                 "state": state[i].to(device), "actions": norm_chunks[i.to(device)],
                 "action_mask": masks[i.to(device)], "z_oat": z_oat[i.to(device)], "objects": objects[i.to(device)]}
        info, loss = model(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        step += 1
        with torch.no_grad():
            d = min(0.999, (1 + step) / (10 + step))
            torch._foreach_lerp_(list(ema.parameters()), list(policy.parameters()), 1 - d)
        if rank == 0 and (step % 50 == 0 or step == args.steps):
            el = time.time() - t0
            rec = {"step": step, "loss": loss.item(), "l_act": info["l_act"].item(),
                   "l_align": None if info["l_align"] is None else info["l_align"].item(),
                   "l_ground": None if info["l_ground"] is None else info["l_ground"].item(), "lr": lr_at(step - 1, args),
                   "gate": info["gate"].tolist(), "step_ms": 1000 * el / max(1, step - step0)}
            log_f.write(json.dumps(rec) + "\n")
            log_f.flush()
            if step % 250 == 0 or step == args.steps:
                eta = el / max(1, step - step0) * (args.steps - step)
                num = lambda v: "-" if v is None else f"{v:.4f}"
                log(f"step {step}/{args.steps} loss {num(rec['loss'])} l_act {num(rec['l_act'])} l_align "
                    f"{num(rec['l_align'])} l_ground {num(rec['l_ground'])} gate {[round(g, 4) for g in rec['gate']]} "
                    f"eta {eta / 60:.1f} min")
        if step % args.save_every == 0 or step == args.steps:
            save(step)
    log(f"trained {args.steps} steps in {(time.time() - t0) / 60:.1f} min; checkpoint {ckpt_path}")

    # 6. A short held-out evaluation with the EMA weights.
    if rank == 0 and args.eval_episodes > 0:
        res = evaluate(ema.eval(), args.task, episodes=args.eval_episodes)
        log(f"held-out eval ({args.eval_episodes} episodes, seeds from {res['seed0']}): success {res['success']:.0%}"
            f" task score {res['task_score']:.2f}; whole pipeline {(time.time() - t_start) / 60:.1f} min")
    if world > 1:
        dist.barrier()               # rank 0 may still be saving; tearing gloo down early aborts it
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
