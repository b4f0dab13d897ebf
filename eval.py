"""Evaluate trained policies on held-out seeds (disjoint from every training seed).

    python eval.py                              # every checkpoint under out/
    python eval.py --checkpoint out/stack_cac/ckpt.pt --episodes 100 --perturb camera=0.5
    python eval.py --suite plus                 # the robustness table: 11 conditions x --episodes
    python eval.py --chains 100 --checkpoint out/all_cac/ckpt.pt   # CALVIN-style chains of five (rollout.py)

Prints task, variant, episodes, success with a 95% Wilson interval, mean episode length
and ms per action chunk; writes the table as JSON and Markdown and GIFs of both cameras
for one success and one failure. The rollouts themselves (episodes in lockstep batches, the
metrics, the gate profile) are rollout.py's; this file is the command line, the checks on a
checkpoint, the plus suite and the reports.
"""
import argparse
import glob
import json
import os
from dataclasses import replace

import numpy as np
import torch

import sim_ur7e
from checkpoint import load_policy
from progress import Progress, machine_line
from rollout import TEST_SEED0, chain_table, chunk_ms, evaluate, evaluate_chains, groups, run_groups, sensitivity, summarise
from runtime import refuse
from world import perturbations, tasks


def share_worker(job):
    """A worker process's job: some groups of one condition, its own copy of the policy, one thread."""
    path, args, task, name, perturb, grps, keep_frames = job
    torch.set_num_threads(1)
    policy, ck = load_for_eval(path, args)
    return name, run_groups(policy, task, perturb, grps, keep_frames)


def evaluate_conditions(policy, task, path, args, conditions, keep_frames=False):
    """{name: evaluate()'s result} for {name: perturb}: in this process with all its threads
    (--workers 1), or spread over --workers one-thread processes, since the sim renders and
    steps on one core and one process leaves the second core idle for most of an episode. A
    condition is split into shares of its groups only where there are fewer conditions than
    workers (each share builds its own environments). The outcomes are the same either way."""
    if args.workers == 1:
        return {name: evaluate(policy, task, args.episodes, args.seed, perturb, args.lockstep, keep_frames)
                for name, perturb in conditions.items()}
    grps = groups(args.episodes, args.seed, args.lockstep)
    shares = min(len(grps), -(-args.workers // len(conditions)))
    jobs = [(path, args, task, name, perturb, grps[i::shares], keep_frames) for name, perturb in conditions.items()
            for i in range(shares)]
    parts = {name: [] for name in conditions}
    bar = Progress(f"eval {len(conditions)} condition(s) in {args.workers} processes", len(jobs))
    with torch.multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        for i, (name, part) in enumerate(pool.imap_unordered(share_worker, jobs)):
            parts[name] += part
            bar.update(i + 1, "jobs")
    return {name: summarise(p, args.seed) for name, p in parts.items()}


def save_gif(frames, path):
    from PIL import Image
    pics = [Image.fromarray(np.concatenate(list(f), axis=1)).resize((256, 128), Image.NEAREST) for f in frames]
    pics[0].save(path, save_all=True, append_images=pics[1:], duration=100, loop=0)


def parse_perturb(items):
    out = {}
    for item in items or []:
        name, _, sev = item.partition("=")
        if name not in sim_ur7e.PERTURBATIONS + perturbations.EVAL_ONLY:
            refuse(f"unknown perturbation {name!r}; choose from {sim_ur7e.PERTURBATIONS + perturbations.EVAL_ONLY}")
        try:
            out[name] = float(sev)
        except ValueError:
            out[name] = -1.0
        if not 0.0 <= out[name] <= 1.0:
            refuse(f"--perturb {item!r}: the severity must be a number in [0, 1]")
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.error = refuse                                   # a usage error, too, in one line (not the whole usage)
    p.add_argument("--checkpoint", nargs="*", help="checkpoint files, or policy folders (config.json + "
                   "model.safetensors; train.py writes one beside each ckpt.pt); default: every out/*/ckpt.pt")
    p.add_argument("--out", default="out", help="folder searched for checkpoints and written with results")
    p.add_argument("--episodes", type=int, default=100, help="held-out episodes per checkpoint")
    p.add_argument("--seed", type=int, default=TEST_SEED0,
                   help=f"first evaluation seed ({TEST_SEED0} and up: the held-out test seeds; validation seeds start "
                        f"at {tasks.VAL_SEED0}; seeds that meet the checkpoint's training seeds are refused)")
    p.add_argument("--perturb", nargs="*", metavar="DIM=SEVERITY",
                   help=f"any of {sim_ur7e.PERTURBATIONS + perturbations.EVAL_ONLY}, drawn from the test ranges")
    p.add_argument("--suite", choices=("plus",), default=None,
                   help="plus: clean + the seven perturbation dimensions at the test ranges + unseen words + combined "
                        "+ grounding, --episodes each; writes eval_suite_plus.json/.md")
    p.add_argument("--chains", type=int, default=0,
                   help="a --task all checkpoint: N chains of five subtasks in one scene (CALVIN's protocol, "
                        "rollout.py) instead of episodes; writes eval_chains.json/.md")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes that roll the groups of --lockstep episodes side by side, one thread each (1: "
                        "this process, all its threads); the outcomes are the same either way")
    p.add_argument("--lockstep", type=int, default=25,
                   help="episodes stepped together, one inference batch; each group seeds its own flow noise")
    p.add_argument("--video", action="store_true", help="save GIFs of one success and one failure")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the sampler (tens of seconds per batch size; ms/chunk is then compiled)")
    p.add_argument("--n-action-steps", type=int, default=None,
                   help="actions executed per chunk before replanning (default: the checkpoint's)")
    return p.parse_args(argv)


def refuse_training_seeds(ck, seed0, episodes, path):
    """Evaluation seeds seed0 .. seed0 + episodes - 1 must miss the checkpoint's training seeds."""
    train_seeds = tasks.training_seeds(ck["meta"]["run"]["seed"], ck["meta"]["run"]["demos"])
    if range(max(seed0, train_seeds.start), min(seed0 + episodes, train_seeds.stop)):
        refuse(f"seeds {seed0}..{seed0 + episodes - 1} overlap {path}'s training seeds "
               f"{train_seeds.start}..{train_seeds.stop - 1}; use >= {TEST_SEED0} (test) or a disjoint range")


def open_checkpoint(path):
    """load_policy, with a missing or unreadable file refused in one line."""
    try:
        return load_policy(path)
    except FileNotFoundError:
        refuse(f"no checkpoint at {path}: train one with python train.py, or pass an existing --checkpoint")
    except ValueError as e:
        refuse(str(e))


def checkpoint_record(path, ck):
    """How a results file names a checkpoint: its output folder, run folder and file (train.py's
    --out/<task>_<variant>/ckpt.pt; no machine's absolute path) and the commit that trained it,
    so a reader can rebuild it."""
    parts = os.path.abspath(path).split(os.sep)[-3:]
    return {"checkpoint": "/".join(parts), "commit": ck.get("commit")}


def load_for_eval(path, args):
    """The checkpoint's EMA policy, checked against the requested seeds and overrides."""
    policy, ck = open_checkpoint(path)
    refuse_training_seeds(ck, args.seed, max(args.episodes, getattr(args, "chains", 0)), path)
    if args.n_action_steps is not None:
        if not 1 <= args.n_action_steps <= policy.cfg.horizon:
            refuse(f"--n-action-steps {args.n_action_steps}: choose 1..{policy.cfg.horizon} (the chunk)")
        policy.cfg = replace(policy.cfg, n_action_steps=args.n_action_steps)
    if args.compile:
        policy.compile_sampler()
    return policy, ck


# The plus suite (LIBERO-Plus, arXiv 2510.13626): the clean scene, each of the seven dimensions
# at the test ranges, words no training instruction has, several dimensions at once, and the
# same scene with the instruction naming another block. Every condition runs the same episode
# seeds, and a perturbed scene is that seed's clean scene plus the perturbation: paired.
SUITE = {"Clean": {}, "Camera": {"camera": 1.0}, "Robot": {"robot_init": 1.0}, "Language": {"language": 1.0},
         "Light": {"lighting": 1.0}, "Background": {"background": 1.0}, "Noise": {"noise": 1.0},
         "Layout": {"layout": 1.0}, "Unseen words": {"paraphrase": 1.0},
         "Combined": {"camera": 1.0, "lighting": 1.0, "noise": 1.0, "layout": 1.0}, "Grounding": {"grounding": 1.0}}
DIMENSIONS = ("Camera", "Robot", "Language", "Light", "Background", "Noise", "Layout")     # the paper's Avg.


def run_suite(policy, ck, path, args):
    """One checkpoint on every SUITE condition; a record with per-episode outcomes for each."""
    task = ck["meta"]["task"]
    done = evaluate_conditions(policy, task, path, args, {name: perturb or None for name, perturb in SUITE.items()})
    conditions = {}
    for name, res in done.items():
        print(f"suite: {name} {SUITE[name] or ''}: {res['success']:.0%} of {res['episodes']}", flush=True)
        keep = ("episodes", "success", "ci95", "task_score", "mean_length", "outcomes") + ("gate_profile",) * (not SUITE[name])
        conditions[name] = {"perturb": SUITE[name], **{k: res[k] for k in keep}}
    setting = ck["meta"]["run"].get("setting", "clean")
    return {"task": task, "variant": policy.cfg.variant, "setting": "plus-trained" if setting == "plus" else "zero-shot",
            **checkpoint_record(path, ck), "step": ck["step"], "seed0": args.seed, "conditions": conditions}


def print_suite(records):
    """The paper's robustness table (success with 95% Wilson intervals); returns it as Markdown."""
    cols = ["Clean", *DIMENSIONS, "Avg.", "Unseen words", "Combined", "Grounding"]
    lines = ["| task | variant | setting | " + " | ".join(cols) + " |", "|---" * (3 + len(cols)) + "|"]
    for r in records:
        c = r["conditions"]
        cell = lambda name: f"{c[name]['success']:.0%} [{c[name]['ci95'][0]:.0%}, {c[name]['ci95'][1]:.0%}]"
        avg = np.mean([c[d]["success"] for d in DIMENSIONS])
        # LIBERO-Plus: combinations hurt more than the product of the single dimensions' rates.
        product = np.prod([c[d]["success"] for d in ("Camera", "Light", "Noise", "Layout")])
        cells = [cell(n) for n in ("Clean", *DIMENSIONS)] + [f"{avg:.1%}", cell("Unseen words"),
                                                              f"{cell('Combined')} (product {product:.0%})", cell("Grounding")]
        lines.append(f"| {r['task']} | {r['variant']} | {r['setting']} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    return table


def print_report(rows):
    """The results table, the input-sensitivity line and the gate profile; returns the table."""
    metric = {"stack": "Stacking SR", "pick_place": "Full SR"}
    lines = ["| task | variant | episodes | success (95% CI) | task score | mean length | ms/chunk |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['variant']} | {r['episodes']} | {metric[r['task']]} {r['success']:.0%} "
                     f"[{r['ci95'][0]:.0%}, {r['ci95'][1]:.0%}] | {r['task_score']:.2f} | {r['mean_length']:.1f} | "
                     f"{r['ms_per_chunk']:.1f}{' (compiled)' if r['compiled'] else ''} |")
    table = "\n".join(lines)
    print(table)
    for r in rows:
        print(f"{r['task']}/{r['variant']} first-chunk shift (cm) when swapping an input with another episode's: "
              + ", ".join(f"{k} {v:.1f}" for k, v in r["sensitivity_cm"].items()) + " (noise = new flow-noise seed)")
        fails = [o for o in r["outcomes"] if not o["success"]]
        if fails:
            ended = {ph: sum(o["phase"] == ph for o in fails) for ph in ("approach", "grasp", "move", "drop")}
            print(f"{r['task']}/{r['variant']} failures by the phase they ended in: "
                  + ", ".join(f"{ph} {n}" for ph, n in ended.items())
                  + f"; the named block ended a median {np.median([o['goal_cm'] for o in fails]):.1f} cm from its goal")
        for ph in ("approach", "grasp", "move", "drop"):
            g = r["gate_profile"].get(ph)
            if g and r["variant"] != "baseline":
                gate, st = np.array(g["gate"]), np.array(g["strength"])          # (flow steps, layers)
                print(f"{r['task']}/{r['variant']} {ph:8s} gate per layer {gate.mean(0).round(3).tolist()}  "
                      f"||g*u||/||x|| first->last flow step {st.mean(1)[0]:.3f} -> {st.mean(1)[-1]:.3f}")
    return table


def write_tables(out, stem, obj, table):
    """out/<stem>.json (the records) and out/<stem>.md (the printed table)."""
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, stem + ".json"), "w") as f:
        json.dump(obj, f, indent=1)
    with open(os.path.join(out, stem + ".md"), "w") as f:
        f.write(table + "\n")


def save_beside(path, name, obj):
    """Each checkpoint's own result, next to it: out/eval_*.json holds the latest command's
    checkpoints only, and evaluating another checkpoint or seed range must not lose this one."""
    with open(os.path.join(os.path.dirname(path) or ".", name), "w") as f:
        json.dump(obj, f, indent=1)


def run_chains(paths, loaded, args):
    """--chains: each --task all checkpoint on the same chains; the table, and JSON per chain."""
    rows = []
    for path, (policy, ck) in zip(paths, loaded):
        if ck["meta"]["task"] != "all":
            refuse(f"--chains needs a checkpoint trained with --task all; {path} learnt {ck['meta']['task']}")
        res = evaluate_chains(policy, args.chains, args.seed, lockstep=args.lockstep)
        rec = {"variant": policy.cfg.variant, **checkpoint_record(path, ck), "step": ck["step"], **res}
        save_beside(path, f"eval_chains_seed{args.seed}.json", rec)
        rows.append((f"{policy.cfg.variant} ({rec['checkpoint']})", rec))
        print(f"{path}: by subtask kind (success, tries): {res['by_kind']}", flush=True)
        print(f"{path}: each chain's failed subtask, by kind and cause (world.tasks.failure): "
              + "; ".join(f"{k}: " + ", ".join(f"{c} {n}" for c, n in why.items() if n)
                          for k, why in res["failures"].items() if any(why.values())), flush=True)
    table = chain_table(rows)
    print(table)
    write_tables(args.out, "eval_chains", [r for _, r in rows], table)


def main(argv=None):
    args = parse_args(argv)
    perturb = parse_perturb(args.perturb)
    if args.suite and perturb:
        refuse("--suite runs its own perturbations; drop --perturb")
    for name in ("episodes", "workers", "lockstep"):
        if getattr(args, name) < 1:
            refuse(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.seed < 0 or args.chains < 0:
        refuse(f"--seed and --chains must be >= 0, got {args.seed} and {args.chains}")
    if args.chains and (args.suite or perturb):
        refuse("--chains runs clean chains: drop --suite and --perturb")
    paths = args.checkpoint or sorted(glob.glob(os.path.join(args.out, "*", "ckpt.pt")))
    if not paths:
        refuse(f"no checkpoints found under {args.out}/*/ckpt.pt; run python train.py first")
    loaded = [load_for_eval(path, args) for path in paths]     # every file checked before the first rollout
    print(f"machine: {machine_line()}", flush=True)
    if args.chains:
        return run_chains(paths, loaded, args)
    if args.suite:
        records = [run_suite(policy, ck, path, args) for path, (policy, ck) in zip(paths, loaded)]
        for path, rec in zip(paths, records):
            save_beside(path, f"eval_suite_{args.suite}_seed{args.seed}.json", rec)
        write_tables(args.out, f"eval_suite_{args.suite}", records, print_suite(records))
        return
    rows = []
    # A --task all policy is measured on each task's own test episodes, beside the per-task policies.
    runs = [(path, policy, ck, task) for path, (policy, ck) in zip(paths, loaded)
            for task in (sim_ur7e.TASKS if ck["meta"]["task"] == "all" else [ck["meta"]["task"]])]
    for path, policy, ck, task in runs:
        res = evaluate_conditions(policy, task, path, args, {"run": perturb}, keep_frames=args.video)["run"]
        res["ms_per_chunk"] = chunk_ms(policy, task)
        res["sensitivity_cm"] = sensitivity(policy, task, seed0=args.seed)
        for kind, (seed, frames) in res.pop("frames").items():
            gif = os.path.join(os.path.dirname(path), f"rollout_{kind}_seed{seed}.gif")
            save_gif(frames, gif)
            print(f"wrote {gif}")
        rows.append({"task": task, "variant": policy.cfg.variant, **checkpoint_record(path, ck), "step": ck["step"],
                     "trained_on": ck["meta"]["task"], "n_action_steps": policy.cfg.n_action_steps, "perturb": perturb,
                     "compiled": args.compile, **res})
    tag = "_".join(f"{k}{v}" for k, v in perturb.items()) or "clean"
    for (path, _, ck, task), row in zip(runs, rows):
        save_beside(path, f"eval_{tag}_seed{args.seed}" + (f"_{task}" if ck["meta"]["task"] == "all" else "") + ".json",
                    row)
    write_tables(args.out, f"eval_{tag}", rows, print_report(rows))


if __name__ == "__main__":
    main()
