"""What a long phase is doing and what machine it runs on: the progress line with its ETA
that every phase prints (demos, tokenizer, policy, rollouts), and the machine line that every
timing carries, since 2-core machines of one kind differ up to 3x a training step.

    python progress.py      # prints this machine's line and a short progress bar
"""
import os
import platform
import sys
import time

import torch


class Progress:
    """What a long phase is doing, with an ETA: a live line on a terminal, and a plain line
    every `every` seconds when stdout is a file (a log must not look hung, nor fill with bars)."""

    def __init__(self, what, total, every=15.0, enabled=True):
        enabled = enabled and os.environ.get("RANK", "0") == "0"       # one line per DDP run, not per rank
        self.what, self.total, self.every, self.enabled = what, total, every, enabled
        self.tty = enabled and sys.stdout.isatty()
        self.t0 = self.last = time.time()

    def update(self, done, extra=""):
        now = time.time()
        finished = done >= self.total
        if not self.enabled or (not finished and now - self.last < (0.5 if self.tty else self.every)):
            return
        self.last, elapsed = now, now - self.t0
        eta = f"{elapsed / done * (self.total - done) / 60:.1f} min" if done else "?"
        msg = f"{self.what}: {done}/{self.total} ({done / max(self.total, 1):.0%}) {elapsed / 60:.1f} min, " \
              f"eta {eta}{' ' + extra if extra else ''}"
        print(("\r" + msg + "\x1b[K") if self.tty else msg, end="\n" if finished or not self.tty else "", flush=True)


def machine_line(seconds=1.0):
    """CPU model, threads and the fp32 matmul rate measured for about `seconds` (no global RNG)."""
    model = platform.processor() or "unknown CPU"
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), model)
    n, g = 1024, torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    a @ b
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        reps += 1
    gflops = 2 * n ** 3 * reps / (time.perf_counter() - t0) / 1e9
    return f"{model}, {torch.get_num_threads()} threads, fp32 matmul {gflops:.0f} GFLOP/s"


if __name__ == "__main__":
    print(f"machine: {machine_line()}")
    bar = Progress("demo", 20, every=0.1)
    for i in range(1, 21):
        time.sleep(0.02)
        bar.update(i, extra=f"step {i}")
