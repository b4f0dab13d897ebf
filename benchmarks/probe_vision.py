"""Vision probe: can the VLM's image path find the block the instruction names?

Regress the named block's table xy (and, for stack, the base block's) from the first frame
of fresh scenes, through the VLM's own stem and per-camera global tokens, with and without
FiLM on the instruction. The head also gets the instruction (flattened word slots), so the
no-FiLM run could in principle pick the right block after pooling; it is a check of where
language must enter, measured on held-out scenes (seeds from 10**6, never trained on).

    python benchmarks/probe_vision.py --task pick_place      # ~2 min on 2 cores
"""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np  # noqa: E402

import sim_ur7e  # noqa: E402  (before torch/mujoco users: sets MUJOCO_GL)
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from world import tasks  # noqa: E402

from vlm import VLM, VLMConfig  # noqa: E402


def scenes(task, seeds):
    """First frames and the named blocks' xy. -> images u8 (N, V, H, W, 3), instructions, xy (N, 4)."""
    env = sim_ur7e.UR7eEnv(task)
    images, texts, xy = [], [], []
    for s in seeds:
        obs, _ = env.reset(seed=s)
        second = env.block_pose(env.base_block)[0][:2] if task == "stack" else env.basket_xy
        images.append(obs["images"])
        texts.append(obs["instruction"])
        xy.append(np.concatenate([env.block_pose(env.target)[0][:2], second]))
    env.close()
    return torch.from_numpy(np.stack(images)), texts, torch.tensor(np.array(xy), dtype=torch.float32)


class Probe(nn.Module):
    def __init__(self, film):
        super().__init__()
        self.vlm = VLM(VLMConfig(film=film, vocab=tuple(tasks.instruction_vocabulary())))
        cfg = self.vlm.cfg
        self.words = nn.Embedding(len(self.vlm.tokenizer.itos), 16)
        self.head = nn.Sequential(nn.Linear(2 * cfg.width + 16 * cfg.max_text, 256), nn.GELU(), nn.Linear(256, 4))

    def forward(self, images, text):
        tok = self.vlm.embed_images(images, text).reshape(len(images), 2, -1, self.vlm.cfg.width)  # (B, V, P+1, D)
        return self.head(torch.cat([tok[:, :, -1].flatten(1), self.words(text).flatten(1)], -1))   # global tokens


def error_cm(model, images, text, y, sd):
    with torch.no_grad():
        pred = torch.cat([model(images[i:i + 256], text[i:i + 256]) for i in range(0, len(images), 256)])
    return (((pred - y) * sd).reshape(-1, 2, 2).norm(dim=-1).mean(0) * 100).tolist()   # cm per named object


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="pick_place", choices=sim_ur7e.TASKS, help="which sim task's scenes")
    ap.add_argument("--train", type=int, default=1500, help="training scenes (seeds 0..N-1)")
    ap.add_argument("--test", type=int, default=300, help="held-out scenes (seeds from 10**6)")
    ap.add_argument("--steps", type=int, default=1200, help="AdamW steps at batch 64")
    args = ap.parse_args()
    tr, te = scenes(args.task, range(args.train)), scenes(args.task, range(tasks.TEST_SEED0, tasks.TEST_SEED0 + args.test))
    mu, sd = tr[2].mean(0), tr[2].std(0)
    mean_err = ((te[2] - mu).reshape(-1, 2, 2).norm(dim=-1).mean(0) * 100).tolist()
    print(f"{args.task}: {args.train} train / {args.test} held-out scenes; predicting the training mean: "
          f"named block {mean_err[0]:.1f} cm, {'base block' if args.task == 'stack' else 'basket'} {mean_err[1]:.1f} cm")
    for film in (False, True):
        torch.manual_seed(0)
        model = Probe(film)
        text_tr, text_te = model.vlm.tokenizer(tr[1]), model.vlm.tokenizer(te[1])
        opt = torch.optim.AdamW(model.parameters(), 1e-3)
        g, t0 = torch.Generator().manual_seed(0), time.time()
        for step in range(args.steps):
            for gp in opt.param_groups:
                gp["lr"] = 1e-3 * min(1, (step + 1) / 100) * 0.5 * (1 + np.cos(np.pi * step / args.steps))
            i = torch.randint(args.train, (64,), generator=g)
            loss = F.smooth_l1_loss(model(tr[0][i], text_tr[i]), (tr[2][i] - mu) / sd, beta=0.1)
            opt.zero_grad()
            loss.backward()
            opt.step()
        err = error_cm(model, te[0], text_te, (te[2] - mu) / sd, sd)
        fit = error_cm(model, tr[0][:args.test], text_tr[:args.test], (tr[2][:args.test] - mu) / sd, sd)
        print(f"FiLM {'on ' if film else 'off'}: held-out error {err[0]:.2f} / {err[1]:.2f} cm "
              f"(training scenes {fit[0]:.2f} / {fit[1]:.2f} cm), {args.steps} steps in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
