"""Feature probe: how much of what the robot needs do a VLM's frozen features already hold?

A stage-one VLM is judged by the robot it gives, but a robot run costs half an hour. This asks
the same question in a minute: freeze a VLM, and fit the robot's own grounding head (LayerNorm
+ Linear on the prefix summary, vlm.py) to the robot's grounding targets (demos.py:
grounding_targets, the named block's and its goal's xy, the block relative to the TCP, the
relative yaw) on scripted demo frames, then score it on the frames of other episodes. The
score is the mean squared error of the standardised targets: 1.0 is the constant predictor,
0 is perfect. A fine-tuned policy's VLM is the ceiling (its features were trained for this).

    python benchmarks/feature_probe.py --vlm pretrained runs/pre/no_invariance --policy out/stack_cac/policy

Scenes: plus-setting demos on validation seeds (from 5 * 10^5 + 5 * 10^4, past the episodes a
validation suite runs), never training or test seeds. Records go to --json.
"""
import argparse
import json
import os
import sys
import time
from dataclasses import replace

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import numpy as np  # noqa: E402

import sim_ur7e  # noqa: E402,F401  (before torch/mujoco users: sets MUJOCO_GL)
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

from checkpoint import git_commit, load_policy, load_pretrained, pretrained_config  # noqa: E402
from demos import generate_demos  # noqa: E402
from progress import machine_line  # noqa: E402
from vlm import VLM  # noqa: E402
from world import tasks  # noqa: E402

SEED0 = tasks.VAL_SEED0 + 50_000


def summaries(vlm, data, rows, state_indices=(4,)):
    """The frozen prefix summary of the given frames, (N, 3D), in eval mode without gradients."""
    text = vlm.tokenizer(list(data["instructions"]))[torch.from_numpy(data["episode"][rows])]
    images = torch.from_numpy(data["images"][rows])
    state = torch.from_numpy(data["state"][rows][:, list(state_indices)])
    vlm.eval()
    with torch.no_grad():
        return torch.cat([vlm(images[i:i + 256], text[i:i + 256], state[i:i + 256])["summary"]
                          for i in range(0, len(rows), 256)])


def probe(feats_tr, y_tr, feats_te, y_te, steps=2000, seed=0):
    """Fit LayerNorm + Linear by Adam on (feats_tr, y_tr); -> the test MSE per target dimension."""
    torch.manual_seed(seed)
    head = nn.Sequential(nn.LayerNorm(feats_tr.shape[1]), nn.Linear(feats_tr.shape[1], y_tr.shape[1]))
    opt = torch.optim.Adam(head.parameters(), 3e-3)
    for _ in range(steps):
        j = torch.randint(0, len(feats_tr), (256,))
        loss = ((head(feats_tr[j]) - y_tr[j]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return ((head(feats_te) - y_te) ** 2).mean(0)


def vlms(args):
    """(name, frozen VLM) for an untrained VLM, each --vlm folder and each --policy's VLM."""
    out = []
    if args.vlm:
        cfg = replace(pretrained_config(os.path.join(ROOT, "pretrained") if args.vlm[0] == "pretrained" else args.vlm[0]),
                      ground_dim=0)
        torch.manual_seed(0)
        out.append(("untrained", VLM(cfg)))
    for folder in args.vlm:
        path = os.path.join(ROOT, "pretrained") if folder == "pretrained" else folder
        v = VLM(replace(pretrained_config(path), ground_dim=0))
        load_pretrained(v, path)
        out.append((folder, v))
    for path in args.policy:
        out.append((path, load_policy(path)[0].vlm))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vlm", nargs="*", default=["pretrained"], help="pretrained VLM folders (pretrain.py --out)")
    ap.add_argument("--policy", nargs="*", default=[], help="trained policies (ckpt.pt or policy folders): the ceiling")
    ap.add_argument("--task", default="stack", choices=sim_ur7e.TASKS, help="whose scenes and targets")
    ap.add_argument("--demos", type=int, default=200, help="scripted episodes (4 in 5 fit the probe, 1 in 5 score it)")
    ap.add_argument("--steps", type=int, default=2000, help="probe optimisation steps")
    ap.add_argument("--json", default=os.path.join(ROOT, "results", "feature_probe.json"), help="records")
    args = ap.parse_args(argv)
    t0 = time.time()
    data = generate_demos(args.task, range(SEED0, SEED0 + args.demos), setting="plus")
    y = torch.from_numpy(data["objects"])
    y = (y - y.mean(0)) / y.std(0).clamp(min=1e-3)
    held = data["episode"] % 5 == 4
    tr, te = np.nonzero(~held)[0], np.nonzero(held)[0]
    print(f"{len(tr)} probe frames, {len(te)} scored, {time.time() - t0:.0f} s of demos; {machine_line(0.2)}", flush=True)
    rows = []
    for name, vlm in vlms(args):
        err = probe(summaries(vlm, data, tr), y[tr], summaries(vlm, data, te), y[te], args.steps)
        name = name if name in ("untrained", "pretrained") else os.path.relpath(name, ROOT)    # no machine paths
        rows.append({"vlm": name, "mse": float(err.mean()), "per_target": [round(float(e), 3) for e in err]})
        print(f"{name:40s} probe MSE {err.mean():.3f}  (xy of block {err[:2].mean():.2f}, of goal {err[2:4].mean():.2f}, "
              f"block - TCP {err[4:7].mean():.2f}, yaw {err[7:].mean():.2f})", flush=True)
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump({"commit": git_commit(), "task": args.task, "demos": args.demos, "seed0": SEED0, "steps": args.steps,
                   "cpu": machine_line(0.2), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
