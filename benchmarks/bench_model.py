"""Model speed: ms per action chunk (batch 1, VLM once + 10 Euler steps with the KV cache,
and without it), training step ms at the default batch, and the achieved FLOP rate
against a plain fp32 matmul measured in the same run (--levers: cheaper shapes; --bf16: CPU
bf16 autocast).  Run: python benchmarks/bench_model.py"""
import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))          # the uncached sampler is a test oracle
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count  # noqa: E402

import sim_ur7e  # noqa: E402
from expert import CACPolicy, PolicyConfig  # noqa: E402
from oracles import uncached_chunk  # noqa: E402
from vlm import VLMConfig  # noqa: E402
from world import tasks  # noqa: E402


# FlopCounterMode knows the CUDA attention kernels but not the CPU flash kernel that
# F.scaled_dot_product_attention runs here, so it would count attention as free (~6% of the
# step's FLOPs). Count it with torch's own formulas for the other kernels.
CPU_ATTENTION_FLOPS = {
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu:
        lambda q, k, v, *args, out_shape=None, **kw: sdpa_flop_count(q, k, v),
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward:
        lambda g, q, k, v, *args, out_shape=None, **kw: sdpa_backward_flop_count(g, q, k, v)}


def timed(fn, reps):
    for _ in range(3):
        fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def split_ms(policy, batch, draws=(1, 2, 4)):
    """Forward + backward ms of the VLM alone and of the expert alone on the VLM's (fixed)
    outputs, with 1, 2, 4 flow draws per frame: what tiling the expert over several draws would add to a step."""
    def vlm_step():
        out = policy.vlm(batch["images"], batch["text"], batch["state"])
        (sum(k.sum() + v.sum() for k, v in out["prefix_kv"]) + out["summary"].sum() + out["z_hat"].sum()).backward()
    with torch.no_grad():
        out = policy.vlm(batch["images"], batch["text"], batch["state"])
    res = {"vlm": 1000 * timed(vlm_step, 10)}
    for n in draws:
        tile = lambda x: x.repeat(n, *([1] * (x.dim() - 1)))
        pre = {"prefix_kv": [(tile(k).requires_grad_(), tile(v).requires_grad_()) for k, v in out["prefix_kv"]],
               "prefix_valid": tile(out["prefix_valid"]), "summary": tile(out["summary"])}
        a, z, t = tile(batch["actions"]), tile(batch["z_oat"]), torch.rand(n * len(batch["actions"]))

        def expert_step():
            v, _ = policy.expert(a, t, pre, policy.memory(z))
            v.square().mean().backward()
        res[f"expert x{n}"] = 1000 * timed(expert_step, 10)
    return res


# Cheaper VLM shapes (VLMConfig fields), timed against the default in one process, in turns:
# this host's speed drifts by tens of percent within minutes, so only same-round ratios count.
LEVERS = ({}, {"mlp_ratio": 2}, {"vit_layers": 0}, {"mlp_ratio": 2, "vit_layers": 0}, {"layers": 2}, {"width": 96})


def make_batch(policy, B):
    return {"images": torch.randint(0, 256, (B, 2, 64, 64, 3), dtype=torch.uint8),
            "text": policy.vlm.tokenizer(["stack the red block on the blue block"] * B), "state": torch.rand(B, 1),
            "origin": torch.zeros(B, 4), "actions": torch.rand(B, 10, 5) * 2 - 1, "action_mask": torch.ones(B, 10),
            "z_oat": torch.rand(B, 8, 4)}


def train_step_fn(policy, batch, bf16=False):
    opt = torch.optim.AdamW(policy.parameters(), 1e-4, fused=True)  # as train.py

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):  # forward only, as torch's AMP recipe
            _, loss = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return step


def levers(args, rounds=4):
    """Training-step ms of each shape (LEVERS, or --shapes) and its ratio to the default, round by round."""
    shapes = [{}] + json.loads(args.shapes) if args.shapes else LEVERS
    steps = []
    for kw in shapes:
        torch.manual_seed(0)
        vlm = VLMConfig(vocab=tuple(tasks.instruction_vocabulary()), **kw)
        policy = CACPolicy(PolicyConfig(variant=args.variant, vlm=vlm))
        policy.normalizer.fit(torch.rand(100, 5))
        n_params = sum(p.numel() for p in policy.parameters())
        steps.append((kw, n_params, train_step_fn(policy, make_batch(policy, args.batch_size))))
    ms = [[] for _ in shapes]
    for r in range(rounds):
        for i, (_, _, step) in enumerate(steps):
            ms[i].append(1000 * timed(step, 5))
    print(f"training step, batch {args.batch_size}, {rounds} rounds of 5 steps in turn ({torch.get_num_threads()} threads):")
    for (kw, n, _), m in zip(steps, ms):
        ratio = sorted(a / b for a, b in zip(m, ms[0]))
        print(f"  {str(kw or 'default'):36s} {n / 1e6:.2f}M params  {min(m):5.0f}-{max(m):5.0f} ms  "
              f"x{ratio[len(ratio) // 2]:.2f} of the default (rounds {ratio[0]:.2f}-{ratio[-1]:.2f})")


def bf16_rounds(args, rounds=4):
    """Training-step ms in fp32 and under CPU bf16 autocast, in turns, and the loss gap on one
    batch. CPUs with AMX (Xeon 4th gen and later; lscpu flag amx_bf16) run bf16 matmuls on the
    tile unit; without it bf16 is emulated and can be slower than fp32."""
    torch.manual_seed(0)
    policy = CACPolicy(PolicyConfig(variant=args.variant, vlm=VLMConfig(vocab=tuple(tasks.instruction_vocabulary()))))
    policy.normalizer.fit(torch.rand(100, 5))
    batch = make_batch(policy, args.batch_size)
    losses = []
    for bf16 in (False, True):
        torch.manual_seed(1)                      # the same flow noise and times for both
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            losses.append(policy(batch)[1].item())
    steps = [train_step_fn(policy, batch), train_step_fn(policy, batch, bf16=True)]
    ms = [[], []]
    for _ in range(rounds):
        for i, step in enumerate(steps):
            ms[i].append(1000 * timed(step, 5))
    n = 2048
    a, b = torch.randn(n, n), torch.randn(n, n)
    rate = [2 * n ** 3 / timed(lambda: x @ y, 10) / 1e9 for x, y in ((a, b), (a.bfloat16(), b.bfloat16()))]
    ratio = sorted(x / y for x, y in zip(ms[1], ms[0]))
    print(f"training step, batch {args.batch_size}, {rounds} rounds of 5 steps in turn ({torch.get_num_threads()} threads): "
          f"fp32 {min(ms[0]):.0f}-{max(ms[0]):.0f} ms, bf16 autocast {min(ms[1]):.0f}-{max(ms[1]):.0f} ms, "
          f"x{ratio[len(ratio) // 2]:.2f} of fp32 (rounds {ratio[0]:.2f}-{ratio[-1]:.2f})")
    print(f"loss on one batch: fp32 {losses[0]:.4f}, bf16 autocast {losses[1]:.4f}; "
          f"{n}^3 matmul fp32 {rate[0]:.0f}, bf16 {rate[1]:.0f} GFLOP/s")


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch-size", type=int, default=64, help="training batch (train.py's default)")
    ap.add_argument("--variant", default="cac", help="policy variant")
    ap.add_argument("--width", type=int, default=VLMConfig.width, help="transformer width D (the FLOP rate grows with it)")
    ap.add_argument("--heads", type=int, default=VLMConfig.heads, help="attention heads")
    ap.add_argument("--compile", action="store_true", help="also time the chunk with the torch.compile-d sampler (slow to start)")
    ap.add_argument("--compile-train", action="store_true", help="also time the torch.compile-d training step (slow to start)")
    ap.add_argument("--levers", action="store_true", help="only time the training step of cheaper "
                    "VLM shapes (MLP ratio, ViT block, depth, width), in turns with the default")
    ap.add_argument("--bf16", action="store_true", help="only time the training step in fp32 against CPU bf16 "
                    "autocast, in turns (fast where the CPU has AMX)")
    ap.add_argument("--shapes", help='with --levers: a JSON list of VLMConfig overrides to time against the default '
                    'instead of the built-in ones, e.g. \'[{"width": 96, "layers": 2}, {"patch": 32}]\'')
    args = ap.parse_args()
    if args.levers:
        return levers(args)
    if args.bf16:
        return bf16_rounds(args)
    torch.manual_seed(0)
    policy = CACPolicy(PolicyConfig(variant=args.variant, vlm=VLMConfig(
        width=args.width, heads=args.heads, vocab=tuple(tasks.instruction_vocabulary()))))
    policy.normalizer.fit(torch.rand(100, 5))
    B = args.batch_size
    batch = make_batch(policy, B)
    print(f"policy {args.variant}: {sum(p.numel() for p in policy.parameters()) / 1e6:.2f}M params, "
          f"{torch.get_num_threads()} threads")
    policy.eval()
    one = {k: v[:1] for k, v in batch.items()}
    noise = torch.randn(1, policy.cfg.horizon, policy.cfg.action_dim)
    for cache in (True, False):             # without: the tests' oracle, everything recomputed every Euler step
        chunk = (lambda: policy.predict_action_chunk(one, noise=noise)) if cache else lambda: uncached_chunk(policy, one, noise)
        ms = 1000 * timed(chunk, 30)
        print(f"action chunk, batch 1, {'with' if cache else 'without'} KV cache: {ms:.1f} ms")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                      # tiny batch-1 kernels gain nothing from a second thread
    ms = 1000 * timed(lambda: policy.predict_action_chunk(one), 30)
    print(f"action chunk, batch 1, KV cache, 1 thread: {ms:.1f} ms")
    if args.compile:
        policy.compile_sampler()
        t0 = time.perf_counter()
        policy.predict_action_chunk(one)
        start = time.perf_counter() - t0
        ms = 1000 * timed(lambda: policy.predict_action_chunk(one), 30)
        print(f"action chunk, batch 1, KV cache, 1 thread, torch.compile: {ms:.1f} ms (compiling took {start:.0f} s)")
        torch.set_num_threads(threads)
        ms = min(1000 * timed(lambda: policy.predict_action_chunk(one), 30) for _ in range(3))
        print(f"action chunk, batch 1, KV cache, {threads} threads, torch.compile: {ms:.1f} ms (best of 3 x 30)")
        del policy.sample                                       # back to the eager sampler
    torch.set_num_threads(threads)
    policy.train()
    step = train_step_fn(policy, batch)
    if args.compile_train:
        step_compiled = train_step_fn(torch.compile(policy), batch)
        t0 = time.perf_counter()
        step_compiled()
        start = time.perf_counter() - t0
        csec = timed(step_compiled, 10)
    with FlopCounterMode(display=False, custom_mapping=CPU_ATTENTION_FLOPS) as fc:
        _, loss = policy(batch)
        loss.backward()
    flops = fc.get_total_flops()
    sec = timed(step, 10)
    n = 2048
    a, b = torch.randn(n, n), torch.randn(n, n)
    mm = 2 * n ** 3 / timed(lambda: a @ b, 10)
    parts = split_ms(policy, batch)
    print(f"forward + backward, batch {B}: " + ", ".join(f"{k} {v:.0f} ms" for k, v in parts.items())
          + " (expert xN: N flow draws per frame)")
    print(f"training step, batch {B}: {1000 * sec:.0f} ms, {flops / 1e9:.1f} GFLOP -> {flops / sec / 1e9:.0f} GFLOP/s; "
          f"fp32 {n}^3 matmul {mm / 1e9:.0f} GFLOP/s; ratio {flops / sec / mm:.0%}")
    if args.compile_train:
        print(f"training step, batch {B}, torch.compile: {1000 * csec:.0f} ms -> {flops / csec / 1e9:.0f} GFLOP/s; "
              f"ratio {flops / csec / mm:.0%} (compiling took {start:.0f} s)")


if __name__ == "__main__":
    main()
