"""Demonstrations: the scripted expert's episodes as training arrays, made once and cached.

    python demos.py            # four stack demos in plus scenes: shapes and the frames per episode

The expert reads the sim's true state (sim_ur7e.ScriptedExpert); a policy learns from its
cameras, words and gripper opening only. Demos are made on two worker processes (the sim
renders and steps on one core), kept only where the episode succeeded, and cached under
data/ by a key of every setting that makes them, the sim's source included. Below them: the
tensors a training batch is cut from (actions, tokens, OAT latents, clean twins)
and one batch (get_batch, with its augmentation), which train.py's loop draws; lerobot_format.py
writes the demos in LeRobot's format (--export-lerobot).

Shapes: N frames, E episodes, V cameras (2), S image size (64), H chunk, A action dim (5).
"""
import hashlib
import json
import math
import os
import time

import numpy as np
import torch

import sim_ur7e
from progress import Progress
from vlm import random_shifts, shift_images
from world import perturbations, scene, scripted, tasks
from world.scripted import run_expert

DATA_VERSION = 9          # part of the demo cache's key: bump it when the demo format changes
# Every file whose code makes a demo: the world, its scene, its expert, its tasks' wordings, seeds
# and chain model, and its perturbations. Their source is part of the cache key (demo_cache).
SIM_MODULES = (sim_ur7e, scene, scripted, tasks, perturbations)


def generate_demos(task, seeds, setting="clean", plus_p=perturbations.PLUS_P, image_size=64, noise=0.005, counter=None,
                   twins=False):
    """Run the scripted expert on each seed; keep successes. Returns a dict of arrays (None if
    it finished none). The plus
    setting perturbs a random subset of dimensions per scene, from the training ranges.
    twins: also the clean twin (sim_ur7e.UR7eEnv.clean_twin) of every frame of a scene with a
    camera, light, background or noise perturbation: twin_images (M, V, S, S, 3) and twin_of
    (N,), the row of a frame's twin or -1 where the frame is its own; and every episode's
    instruction in its clean wording, canonical (E,). The demos themselves do not change.
    slots (E, 3): the blocks an instruction's {a} {b} {c} name ("" for none);
    kinds (E,): the episode's subtask kind (its task, or in the chain world's "all" tasks.KINDS).
    task "all": each seed is a chain of the chain world (sim_ur7e, task="chain"), and each
    subtask the expert finishes is one episode with its own instruction, CALVIN style, until the
    chain's end or its first failure."""
    env = sim_ur7e.UR7eEnv("chain" if task == "all" else task, image_size=image_size,
                           perturb="plus" if setting == "plus" else None, plus_p=plus_p)
    acc = {k: [] for k in FRAME_KEYS + EPISODE_KEYS + ("twin_images",)}
    for seed in seeds:
        scene_demos(env, sim_ur7e.ScriptedExpert(env, noise=noise, seed=seed), seed, twins, acc)
        if counter is not None:
            with counter.get_lock():
                counter.value += 1
    env.close()
    return finish_demos(acc, twins)


FRAME_KEYS = ("images", "state", "actions", "episode", "phase", "objects", "twin_of")       # one row a frame
EPISODE_KEYS = ("instructions", "perturbed", "canonical", "slots", "kinds")                   # one row an episode


def scene_demos(env, expert, seed, twins, acc):
    """The expert on the scene of `seed`; each subtask it finishes, up to its first failure, is
    appended to `acc` as one episode."""
    rows, about = {}, {}                  # per subtask of the scene: its frames, and what it said

    def record(obs):
        if env.subtask not in rows:
            visual = twins and any(env.perturbed.get(k, 0) > 0 for k in perturbations.VISUAL)
            about[env.subtask] = (visual, env.instruction, ",".join(env.perturbed), env.canonical_instruction,
                                  [env.slots[k] or "" for k in "abc"], env.kind)
        where = grounding_targets(env)
        twin = env.clean_twin()["images"] if about[env.subtask][0] else None
        rows.setdefault(env.subtask, []).append((obs["images"], obs["state"], expert.clean_action.astype(np.float32),
                                                 expert.phase, where, twin))
    tried = run_expert(env, expert, seed, record)
    for sub, (_, info) in enumerate(tried):
        if not info["success"]:
            break
        for img, st, a, ph, where, twin in rows[sub]:
            twin_of = -1 if twin is None else len(acc["twin_images"])
            acc["twin_images"] += [] if twin is None else [twin]
            phase = ("approach", "grasp", "move", "drop").index(ph)
            for k, v in zip(FRAME_KEYS, (img, st, a, len(acc["instructions"]), phase, where, twin_of)):
                acc[k].append(v)
        for k, v in zip(EPISODE_KEYS, about[sub][1:]):
            acc[k].append(v)


def finish_demos(acc, twins):
    """The lists scene_demos filled as the demos' arrays (without the twins unless asked); None
    if the expert finished none of its scenes."""
    if not acc["images"]:
        return None
    out = {k: np.stack(acc[k]) for k in FRAME_KEYS}
    out.update({k: np.array(acc[k]) for k in ("instructions", "perturbed", "kinds")})
    out["slots"] = np.array(acc["slots"]).reshape(-1, 3)        # (E, 3): the blocks {a} {b} {c} of its wording
    if not twins:
        del out["twin_of"]
        return out
    out["twin_of"] = out["twin_of"].astype(np.int32)
    out["twin_images"] = (np.stack(acc["twin_images"]) if acc["twin_images"]
                          else np.zeros((0,) + out["images"].shape[1:], np.uint8))
    out["canonical"] = np.array(acc["canonical"])
    return out


def merge_demos(parts):
    """Demo dicts one after the other: episode indices and twin rows offset to stay their own."""
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    episodes = np.cumsum([0] + [len(p["instructions"]) for p in parts[:-1]])
    data["episode"] = np.concatenate([p["episode"] + e for p, e in zip(parts, episodes)])
    if "twin_of" in data:
        rows = np.cumsum([0] + [len(p["twin_images"]) for p in parts[:-1]])
        data["twin_of"] = np.concatenate([np.where(p["twin_of"] < 0, -1, p["twin_of"] + r).astype(np.int32)
                                          for p, r in zip(parts, rows)])
    return data


def demo_seeds(task, seed, demos):
    """The scene seeds that make `demos` demos: one each, or in the chain world one chain of up
    to five subtasks each."""
    return list(tasks.training_seeds(seed, -(-demos // tasks.CHAIN_LENGTH) if task == "all" else demos))


def grounding_targets(env):
    """What the VLM's grounding head regresses (training only; the policy never reads it), (9,):
    table xy of the named block and of its goal (base block / basket); the block relative to
    the TCP (xyz); the block's yaw relative to the gripper as cos/sin of 4x the angle (a cube
    looks the same every 90 deg)."""
    p, byaw = env.block_pose(env.target)
    tcp, tyaw = env.tcp_pose()
    rel = 4 * (byaw - tyaw)
    return np.array([*p[:2], *env.place_target()[:2], *(p - tcp), math.cos(rel), math.sin(rel)], dtype=np.float32)


def _init_worker(counter):
    global _COUNTER
    _COUNTER = counter


def _demo_worker(job):
    task, seeds, setting, plus_p, twins = job
    return generate_demos(task, seeds, setting, plus_p, counter=_COUNTER, twins=twins)


def demo_cache(args):
    """(path, key) of the demo cache: a key of the settings that make the demos. The source of
    SIM_MODULES is part of it: an edited expert or scene must never reuse old demos."""
    sim_src = hashlib.sha1()
    for module in SIM_MODULES:
        with open(module.__file__, "rb") as f:
            sim_src.update(f.read())
    sim_src = sim_src.hexdigest()
    key = hashlib.sha1(json.dumps([DATA_VERSION, args.task, args.demos, args.seed, sim_src]
                                  + ([args.setting, args.plus_p] if args.setting != "clean" else [])).encode()).hexdigest()[:10]
    # The twins are extra arrays beside the same demos: their own file, and the same key, so the
    # tokenizer cached for these demos serves both, and a run without twins can read that file.
    twins = "_twins" if wants_twins(args) else ""
    return os.path.join(args.data, f"demos_{args.task}_{args.setting}_{args.demos}_{key}{twins}.npz"), key


TWIN_KEYS = ("twin_of", "twin_images", "canonical")     # what generate_demos(twins=True) adds


def wants_twins(args):
    """Whether a run's losses read the clean twins (the consistency loss)."""
    return getattr(args, "consistency", 0) > 0


def load_or_make_demos(args, log):
    """Demos from the cache, or made by the scripted expert on two worker processes; a bad cache is rebuilt."""
    path, key = demo_cache(args)
    # A run without twins may read the twins file of the same key: the same demos, three arrays more.
    source = path if os.path.exists(path) or wants_twins(args) else path[:-len(".npz")] + "_twins.npz"
    if os.path.exists(source):
        try:
            with np.load(source) as f:
                data = {k: f[k] for k in f.files if source == path or k not in TWIN_KEYS}
            assert len(data["images"]) == len(data["actions"]) == len(data["episode"]) > 0
            log(f"demos: loaded {len(data['instructions'])} episodes from {source}"
                + ("" if source == path else " (without its twins)"))
            return data, key
        except Exception as e:  # a partial or corrupt cache: rebuild rather than train on garbage
            log(f"demos: cache {source} unreadable ({e!r}); rebuilding")
    seeds = demo_seeds(args.task, args.seed, args.demos)
    t0, ctx = time.time(), torch.multiprocessing.get_context("spawn")
    counter, bar = ctx.Value("i", 0), Progress("demos" if args.task != "all" else "demo chains", len(seeds))
    with ctx.Pool(2, initializer=_init_worker, initargs=(counter,)) as pool:       # one worker per core
        job = pool.map_async(_demo_worker, [(args.task, seeds[i::2], args.setting, args.plus_p, wants_twins(args))
                                            for i in range(min(2, len(seeds)))])
        while not job.ready():
            job.wait(1.0)
            bar.update(min(counter.value, len(seeds) - 1))
        parts = [p for p in job.get() if p is not None]
    bar.update(len(seeds))
    if not parts:
        raise ValueError(f"the scripted expert finished none of its {len(seeds)} scenes: ask for more --demos")
    data = merge_demos(parts)                    # the second worker's episodes and twins follow the first's
    os.makedirs(args.data, exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez(tmp, **data)
    os.replace(tmp, path)
    log(f"demos: {len(data['instructions'])}/{args.demos} successful episodes, {len(data['actions'])} frames "
        f"in {time.time() - t0:.0f}s -> {path}")
    return data, key


def relative_chunks(data, policy, horizon):
    """Chunks a[t:t+horizon] relative to the pose at t, and their masks."""
    chunks, masks = make_chunks(data, horizon)
    return policy.to_relative(chunks, policy.origin(torch.from_numpy(data["state"]))), masks


def make_chunks(data, horizon):
    """Action chunk a[t:t+H] for every frame, padded with the episode's last action and masked."""
    ep, acts = data["episode"], data["actions"]
    N = len(acts)
    idx = np.arange(N)[:, None] + np.arange(horizon)[None]                       # (N, H)
    last = np.array([np.nonzero(ep == e)[0].max() for e in range(ep.max() + 1)])[ep]  # (N,) episode end
    mask = idx <= last[:, None]
    idx = np.minimum(idx, last[:, None])
    return torch.from_numpy(acts[idx]), torch.from_numpy(mask)                       # (N, H, A), (N, H)


# ------------------------------------------------ the tensors a training batch is cut from, and a batch
def training_tensors(data, policy, oat, chunks, masks, z_chunks, device):
    """Everything a training batch is cut from, indexed by frame. z_chunks: what OAT encodes
    (the H_l-step chunks; the expert's own when H_l = H_e)."""
    norm_chunks = policy.normalizer.normalize(chunks.to(device))
    norm_z = policy.normalizer.normalize(z_chunks.to(device))
    with torch.no_grad():
        z_oat = torch.cat([oat.encode(norm_z[i:i + 4096]) for i in range(0, len(norm_z), 4096)])
    objects = torch.from_numpy(data["objects"])
    return {"images": torch.from_numpy(data["images"]),                                  # (N, V, H, W, 3) u8
            "text": policy.vlm.tokenizer(list(data["instructions"]))[torch.from_numpy(data["episode"])],
            "state": torch.from_numpy(data["state"][:, list(policy.cfg.state_indices)]),
            "actions": norm_chunks, "action_mask": masks.to(device), "z_oat": z_oat,
            "objects": ((objects - objects.mean(0)) / objects.std(0).clamp(min=1e-3)).to(device), **twins(data, policy)}


def twins(data, policy):
    """The clean twins, where the demos have them: per frame, the row of its twin image (-1: its
    own), the canonical instruction, and whether the twin differs at all."""
    if "twin_of" not in data:
        return {}
    text = policy.vlm.tokenizer(list(data["instructions"]))
    canonical = policy.vlm.tokenizer(list(data["canonical"]))
    ep, twin_of = torch.from_numpy(data["episode"]), torch.from_numpy(data["twin_of"]).long()
    return {"twin_of": twin_of, "twin_images": torch.from_numpy(data["twin_images"]), "twin_text": canonical[ep],
            "twin_mask": (twin_of >= 0) | (canonical != text).flatten(1).any(-1)[ep]}


def get_batch(tensors, i, g, device):
    """Frames i (local batch) -> a training batch; images get the random-shift augmentation,
    and clean twins (if any) the very same shifts, so a pair differs only by its perturbation.
    Only the M samples whose twin differs get one: twin_rows (M,), twin_images, twin_text."""
    j = i.to(device)
    raw = tensors["images"][i]                                                     # (B, V, H, W, 3) u8
    shifts = random_shifts(raw.shape[0] * raw.shape[1], g)                        # (2, B*V)
    batch = {"images": shift_images(raw, shifts).to(device), "text": tensors["text"][i].to(device),
             "state": tensors["state"][i].to(device),
             **{k: tensors[k][j] for k in ("actions", "action_mask", "z_oat", "objects")}}
    if "twin_of" in tensors:
        rows = tensors["twin_mask"][i].nonzero()[:, 0]                             # (M,)
        src, row = i[rows], tensors["twin_of"][i[rows]]
        twin = raw[rows]
        if len(tensors["twin_images"]):
            twin = torch.where((row >= 0)[:, None, None, None, None], tensors["twin_images"][row.clamp(min=0)], twin)
        twin_shifts = shifts.view(2, *raw.shape[:2])[:, rows].reshape(2, -1)       # (2, M*V): the frames' own
        batch.update(twin_rows=rows.to(device), twin_images=shift_images(twin, twin_shifts).to(device),
                     twin_text=tensors["twin_text"][src].to(device))
    return batch


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser(description="Scripted demos: print their arrays, or export them as a LeRobotDataset.")
    ap.add_argument("--task", default="stack", choices=sim_ur7e.TASKS + ("all",), help="sim task (all: the chain world)")
    ap.add_argument("--demos", type=int, default=4, help="demonstrations (made, or read from the --data cache)")
    ap.add_argument("--setting", default="plus", choices=("clean", "plus"), help="scenes as train.py makes them")
    ap.add_argument("--seed", type=int, default=0, help="training seed (train.py's --seed)")
    ap.add_argument("--data", default="data", help="the demo cache train.py uses")
    ap.add_argument("--export-lerobot", metavar="DIR", help="write the demos as a LeRobotDataset v3.0 into DIR")
    args = ap.parse_args()
    args.plus_p, args.consistency = perturbations.PLUS_P, 0.0
    data, _ = load_or_make_demos(args, print)
    for k, v in data.items():
        print(f"{k:12s} {tuple(v.shape)} {v.dtype}")                   # images (N, V, S, S, 3) uint8 ...
    if args.export_lerobot:
        from lerobot_format import CAMERAS, export_lerobot
        info = export_lerobot(data, args.export_lerobot)
        import av
        errors = []
        for v, cam in enumerate(CAMERAS):            # what the codec changed: decode, compare with the demos
            path = os.path.join(args.export_lerobot, info["video_path"].format(
                video_key=f"observation.images.{cam}", chunk_index=0, file_index=0))
            with av.open(path) as container:
                decoded = np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
            errors.append(np.abs(decoded.astype(int) - data["images"][:, v]).mean())
        print(f"wrote {args.export_lerobot}: LeRobotDataset {info['codebase_version']}, {info['total_episodes']} "
              f"episodes, {info['total_frames']} frames, {info['total_tasks']} tasks; decoded video against the "
              f"demos: mean |error| " + ", ".join(f"{c} {e:.2f}" for c, e in zip(CAMERAS, errors)) + " grey levels")
