"""The machine side of a training run, kept out of train.py's pipeline: the device and DDP,
caches built by one rank, temp files an interrupted save left, timing a step, the steps a
--minutes budget buys, command-line ranges, and how bad input at the command line is refused.
"""
import glob
import json
import os
import sys
import time

import torch
import torch.distributed as dist

import sim_ur7e
from checkpoint import RETIRED_FLAGS, without_retired
from demos import get_batch
from expert import CACPolicy, PolicyConfig
from oat import OAT, OATConfig
from vlm import VLMConfig
from world import tasks
from world.scripted import run_expert


def refuse(msg):
    """Bad input at the command line: one plain line on stderr, exit status 2, no traceback."""
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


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


def on_rank0_first(rank, world, fn):
    """Rank 0 builds a cache (demos, tokenizer); the other ranks wait, then read it."""
    out = fn() if rank == 0 else None
    if world > 1:
        dist.barrier()
        out = fn() if rank else out
    return out


def remove_stale_temp_files(*folders, log):
    """A save killed midway leaves its temp file (save_atomic, np.savez): remove them."""
    for folder in folders:
        for path in glob.glob(os.path.join(folder, "*.tmp*")):
            os.remove(path)
            log(f"removed {path}, left by an interrupted save")


def timed(fn, n=2):
    """Seconds per call of fn, after one call that pays for allocation and caches."""
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def check_ranges(args, ranges):
    """Refuse, in one line, any argument outside its (low, high) range (None: unbounded)."""
    for name, (lo, hi) in ranges.items():
        v = getattr(args, name)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            want = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
            refuse(f"--{name.replace('_', '-')} must be {want}, got {v}")


def forecast_minutes(args, device, demos_cached, oat_cached, chunk):
    """A rough forecast of train.py's phases in minutes: one demo episode and a few steps of each
    model, timed here (a cached phase costs nothing)."""
    env = sim_ur7e.UR7eEnv("chain" if args.task == "all" else args.task)
    episode = timed(lambda: run_expert(env, sim_ur7e.ScriptedExpert(env), 0), 1)
    env.close()
    B, dev = args.batch_size, {"device": device}
    with torch.random.fork_rng(devices=[]):                  # the run's own RNG stream stays untouched
        batch = {"images": torch.randint(0, 256, (B, 2, 64, 64, 3), dtype=torch.uint8, **dev),
                 "state": torch.rand(B, 1, **dev), "text": torch.ones(B, VLMConfig.max_text, dtype=torch.long, **dev),
                 "actions": torch.rand(B, chunk, 5, **dev), "action_mask": torch.ones(B, chunk, **dev),
                 "z_oat": torch.rand(B, 8, 4, **dev)}
        oat = OAT(OATConfig()).to(device)
        oat_step = timed(lambda: oat(batch["actions"][:1].expand(128, -1, -1))[1].backward())
        vlm = VLMConfig(width=args.width, layers=args.layers, patch=args.patch,
                        vocab=tasks.instruction_vocabulary(args.task))
        policy = CACPolicy(PolicyConfig(variant=args.variant, vlm=vlm)).to(device)
        step = timed(lambda: policy(batch)[1].backward()) * 1.1       # + the optimiser and the EMA
    return {"demos": 0 if demos_cached else args.demos * episode / 2 / 60,      # two worker processes
            "oat": 0 if oat_cached else args.oat_steps * oat_step / 60, "policy": args.steps * step / 60,
            "eval": args.eval_episodes * 2 * episode / 60}


def budget_steps(policy, tensors, args, elapsed_s, ckpt_path, device, make_optimizer):
    """--minutes: the steps that fill what the budget leaves after the demos, the tokenizer and the
    final check, from a few training steps timed here on a throwaway copy (the run's RNG streams
    untouched; make_optimizer(policy, args) is train.py's). A resumed run keeps the steps its
    checkpoint was started with."""
    if args.resume and os.path.exists(ckpt_path):
        try:
            return json.loads(torch.load(ckpt_path, map_location="cpu", weights_only=True)["config"])["run"]["steps"], 0.0
        except Exception:
            refuse(f"--resume: {ckpt_path} is not a torch checkpoint, or it is damaged")
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        copy = CACPolicy(policy.cfg).to(device)
        copy.load_state_dict(policy.state_dict())
        opt, g = make_optimizer(copy, args), torch.Generator().manual_seed(1)

        def step():
            i = torch.randint(len(tensors["images"]), (args.batch_size,), generator=g)
            loss = copy(get_batch(tensors, i, g, device))[1]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        # Ten steps, not three: the twins in a batch vary in number, and a three-step mean read 98-123 ms
        # for the same run, which left a 6-minute budget at 4.9 minutes of policy training.
        step_s = timed(step, 10) * 1.05                               # + clipping, the EMA and checkpoints
    left = args.minutes * 60 - elapsed_s - 1.5 * args.eval_episodes     # ~1.5 s an episode for the final check
    if left < 10 * step_s:
        refuse(f"--minutes {args.minutes} leaves no time to train: the demos and the tokenizer took "
               f"{elapsed_s / 60:.1f} min and a step takes {step_s:.2f} s here")
    return int(left / step_s), step_s


def recipe_of(run):
    """A run's settings less those a time budget changes (its steps) and those that name one
    run among many of the same recipe (task, seed): what a success-against-minutes curve holds fixed."""
    return {k: v for k, v in sorted(run.items()) if k not in ("seed", "steps", "minutes", "task")}


def expected_success(task, steps, run, path=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                                         "minutes.json"), defaults=None):
    """What `steps` policy steps should give: the validation success of this task and recipe in
    the measured budget curve (benchmarks/minutes.py; seeds averaged per budget), interpolated by
    steps, which carry over between machines where minutes do not. A setting that a record or
    the run lacks (a flag added since) counts as at its default (`defaults`, train.py's); of the
    machines whose records match, the newest record's gives the curve.
    Returns (success, the curve's machine), or None without a curve or outside its range of steps."""
    if not os.path.exists(path):
        return None
    recipe, defaults = json.loads(json.dumps(recipe_of(run))), json.loads(json.dumps(defaults or {}))
    same = lambda r: all(r.get(k, defaults.get(k)) == recipe.get(k, defaults.get(k)) for k in set(r) | set(recipe))

    def current(r):              # a record's recipe as this code reads it; None if it used a retired lever
        try:
            return without_retired(r, RETIRED_FLAGS)
        except ValueError:
            return None
    rows = [r for r in json.load(open(path)) if r["task"] == task and current(r["recipe"]) is not None
            and same(current(r["recipe"]))]
    # One curve is one machine's (the file is appended to, so the last is the newest): an older
    # record that lacks a setting reads as at today's default even where its commit had another,
    # and another machine's budgets buy other steps.
    cpu = lambda r: r.get("machine", "").split(",")[0]
    rows = [r for r in rows if cpu(r) == cpu(rows[-1])] if rows else rows
    budgets = {json.dumps(r["budget_min"]) for r in rows}           # a fixed-steps run has none: its own point
    pts = sorted((sum(r["steps"] for r in rs) / len(rs), sum(r["success"] for r in rs) / len(rs))
                 for rs in ([r for r in rows if json.dumps(r["budget_min"]) == b] for b in budgets))
    for (s0, y0), (s1, y1) in zip(pts, pts[1:]):
        if s0 <= steps <= s1:
            return y0 + (y1 - y0) * (steps - s0) / max(1.0, s1 - s0), rows[0]["machine"]
    return None
