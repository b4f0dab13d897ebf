"""The pretraining corpus: the sim's stand-in for the web (pretrain.py's stage one).

A web VLM has seen objects, words and questions long before it sees a robot. Here the same
role falls to cheap scenes that need no expert: 1-4 blocks of the four colours anywhere on the
table (some stacked, some in the basket), 0-2 of the *training* distractor kinds, the arm in a
random pose (so the wrist camera sees many views), and the training slices of the plus
dimensions on with a high probability. Each scene is rendered twice: perturbed, and as the
clean twin of the same state (UR7eEnv.clean_twin). Text comes from a grammar much richer than
the tasks' templates: synonyms, new verbs, word orders, relational phrases ("the leftmost
block", "the block under the red block"), counts and questions. Its vocabulary holds every
word of the training instructions and fixes the VLM's tokenizer before any robot data.

Fairness (tests/test_pretrain.py checks each): scenes draw only training slices and training
distractor kinds; no string equals an instruction of the `language` test condition; no
held-out word of `paraphrase` enters the vocabulary. "Left" and "right" are as the front
camera sees the table (image left is world -y).

Shapes: S scenes, V cameras (2), H, W image size; a scene's facts hold 4 block slots in
COLOURS order.
"""
import hashlib
import inspect
import itertools
import json
import math
import multiprocessing
import os
import time

import mujoco
import numpy as np

from world import perturbations as P
from world import tasks as T
from world.scene import BASKET_IN, COLOURS, FINGER_OPEN, HALF, PARK

SHARD = 1000                                 # scenes per cached corpus file
NAMES = tuple(COLOURS)                       # block slot i is colour NAMES[i]
TABLE_X, TABLE_Y = (0.30, 0.64), (-0.28, 0.28)   # the whole table the arm reaches and the front camera sees
NOUNS = ("block", "piece", "box")
VERBS = {"pick_place": ("carry", "bring", "drop", "move", "put"), "stack": ("carry", "bring", "set", "put", "place")}
WORDINGS = {k: T.training_wordings(k) for k in ("pick_place", "stack")}   # clean templates + plus training grammar
ANSWERS = NAMES + ("yes", "no", "0", "1", "2", "3", "4")      # the question head's classes
# Every literal word the grammar below writes (the instructions' own words come from world.tasks).
GRAMMAR_WORDS = ("piece box that is leftmost rightmost nearest farthest from under carry bring into onto "
                 "what colour is there how many blocks pieces are stacked which left right of yes no "
                 "in the basket on table top a").split()


def vocabulary():
    """The pretrained tokenizer's words: the training instructions of every task and the grammar's."""
    return sorted(set(T.instruction_vocabulary("all")) | set(GRAMMAR_WORDS))


def held_out_words():
    """The `paraphrase` condition's words that no training instruction uses: never pretrained."""
    said = {w for ws in P.PARAPHRASES.values() for t in ws for w in t.split() if "{" not in w}
    return sorted(said - set(T.instruction_vocabulary("all")))


def test_instructions():
    """Every instruction the `language` test condition can give, for any blocks."""
    out = set()
    for kind in T.KINDS:
        for w in T.plus_wordings(kind, "test"):
            for a, b, c in itertools.permutations(NAMES, 3):
                out.add(w.format(a=a, b=b, c=c))
    return out


# ---------------------------------------------------------------- scenes
def random_scene(env, rng):
    """Rebuild the scene of an env just reset (its visual perturbations stay) as a corpus scene.
    Returns its facts: present (4,) bool, pos (4, 3), below (4,) "table" | "basket" | a colour
    | "", basket (2,) or None, opening (gripper, in [0, 1])."""
    m, d = env.model, env.data
    for name, a in list(env._block_q.items()) + list(env._distractor_q.items()):
        d.qpos[a:a + 7] = m.qpos0[a:a + 7]                      # everything parked out of view first
    basket = np.array([rng.uniform(0.38, 0.60), rng.uniform(-0.25, 0.27)]) if rng.random() < 0.5 else None
    m.body_pos[m.body("basket").id] = [*basket, 0.0] if basket is not None else [PARK[0], -PARK[1], 0.0]
    env.basket_xy = basket
    spots = [(basket, BASKET_IN + 0.04)] if basket is not None else []
    present, pos, below = np.zeros(4, bool), np.zeros((4, 3)), [""] * 4
    for i in rng.permutation(4)[:rng.integers(1, 5)]:
        clear = [j for j in range(4) if present[j] and below[j] != "basket" and NAMES[j] not in below
                 and pos[j, 2] < 4 * HALF]                           # towers of at most three
        if clear and rng.random() < 0.3:
            j = clear[rng.integers(len(clear))]
            xyz, below[i] = pos[j] + [*rng.uniform(-0.004, 0.004, 2), 2 * HALF], NAMES[j]
        elif basket is not None and "basket" not in below and rng.random() < 0.2:
            xyz, below[i] = np.array([*(basket + rng.uniform(-0.03, 0.03, 2)), HALF + 0.005]), "basket"
        else:
            xyz, below[i] = np.array([*free_spot(rng, spots), HALF]), "table"
        present[i], pos[i] = True, xyz
        yaw = rng.uniform(-0.6, 0.6)
        a = env._block_q[NAMES[i]]
        d.qpos[a:a + 7] = [*xyz, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
    kinds = [k for k in P.LAYOUT_DISTRACTORS["train"] if k in P.DISTRACTORS]   # the spare block is a block here
    for name in (rng.choice(kinds, rng.integers(1, 3), replace=False) if rng.random() < 0.5 else []):
        xy, yaw, a = free_spot(rng, spots), rng.uniform(-math.pi, math.pi), env._distractor_q[name]
        d.qpos[a:a + 7] = [*xy, P.DISTRACTORS[name][1], math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
    tcp = [rng.uniform(0.30, 0.65), rng.uniform(-0.30, 0.30), rng.uniform(0.10, 0.40)]
    d.qpos[env._arm_q] = env._solve_ik(env.home_q, np.array(tcp), rng.uniform(-math.pi / 2, math.pi / 2), iters=30)
    opening = rng.uniform()
    d.qpos[env._fingers] = FINGER_OPEN * opening
    mujoco.mj_forward(m, d)
    return {"present": present, "pos": pos, "below": below, "basket": basket, "opening": opening}


def task_scene(env):
    """The facts of a task scene just reset (the held-out benchmark's scenes: the robot's own)."""
    present = np.array([c in env.active for c in NAMES])
    pos = np.array([env.block_pose(c)[0] for c in NAMES])
    below = ["table" if p else "" for p in present]
    return {"present": present, "pos": pos, "below": below, "basket": env.basket_xy, "opening": env.gripper_opening()}


def free_spot(rng, spots, gap=0.07):
    """A table xy at least `gap` from every spot (and its radius) taken; the spot is taken."""
    for _ in range(200):
        xy = np.array([rng.uniform(*TABLE_X), rng.uniform(*TABLE_Y)])
        if all(np.linalg.norm(xy - s) > r + gap for s, r in spots):
            break
    spots.append((xy, 0.03))
    return xy


# ---------------------------------------------------------------- text
def refer(f, i, rng, relational=True):
    """A phrase naming block i: its colour in one of several forms, or (relational) its place."""
    c, n = NAMES[i], NOUNS[rng.integers(len(NOUNS))]
    forms = [f"the {c} {n}", f"the {n} that is {c}"]
    on_table = [j for j in range(4) if f["present"][j]]
    if relational and len(on_table) > 1:
        ys = {j: f["pos"][j, 1] for j in on_table}
        forms += [f"the leftmost {n}"] * (i == min(ys, key=ys.get)) + [f"the rightmost {n}"] * (i == max(ys, key=ys.get))
        above = [j for j in on_table if f["below"][j] == c]
        forms += [f"the {n} under the {NAMES[above[0]]} block"] if above else []
        if f["basket"] is not None:
            dist = {j: np.linalg.norm(f["pos"][j, :2] - f["basket"]) for j in on_table if f["below"][j] != "basket"}
            if i in dist:
                forms += [f"the {n} nearest the basket"] * (i == min(dist, key=dist.get))
                forms += [f"the {n} farthest from the basket"] * (i == max(dist, key=dist.get))
    return forms[rng.integers(len(forms))]


def describe(f, rng, banned=frozenset(), kind=None):
    """One text about scene f and what it asks: {text, plain (the same in the tasks' plain
    wording, for the invariance term), ground (2, 3) poses of the referred objects, ground_mask
    (2,), answer (an ANSWERS index, or -1)}. Never a string in `banned`. kind: "question" for a
    question, else drawn (instructions, referring expressions and questions)."""
    for _ in range(20):
        s = _draw(f, rng, kind)
        if s["text"] not in banned and s["plain"] not in banned and len(s["text"].split()) <= 16:
            return s
    raise RuntimeError("describe: no allowed text after 20 draws")


def _draw(f, rng, kind=None):
    idx = [j for j in range(4) if f["present"][j]]
    a = idx[rng.integers(len(idx))]
    others = [j for j in idx if j != a]
    goal = np.zeros((2, 3))
    goal[0] = f["pos"][a]
    out = {"ground_mask": np.array([1.0, 0.0]), "answer": -1}
    kind = kind or rng.choice(["pick_place", "stack", "refer", "question"], p=[0.2, 0.2, 0.2, 0.4])
    free_b = [j for j in others if f["below"][j] != "basket" and NAMES[j] not in f["below"]]
    if kind == "stack" and free_b and f["below"][a] != "basket":
        b = free_b[rng.integers(len(free_b))]
        goal[1], out["ground_mask"] = f["pos"][b], np.array([1.0, 1.0])
        plain = T.TEMPLATES["stack"][0].format(a=NAMES[a], b=NAMES[b])
        if rng.random() < 0.5:
            text = _wording("stack", rng, a, b, [j for j in others if j != b])
        else:
            v = VERBS["stack"][rng.integers(len(VERBS["stack"]))]
            text = f"{v} {refer(f, a, rng)} {rng.choice(['onto', 'on', 'on top of'])} {refer(f, b, rng)}"
    elif kind == "pick_place" and f["basket"] is not None and f["below"][a] != "basket":
        goal[1], out["ground_mask"] = [*f["basket"], 0.0], np.array([1.0, 1.0])
        plain = T.TEMPLATES["pick_place"][0].format(a=NAMES[a])
        if rng.random() < 0.5:
            text = _wording("pick_place", rng, a, None, others)
        else:
            v = VERBS["pick_place"][rng.integers(len(VERBS["pick_place"]))]
            text = f"{v} {refer(f, a, rng)} {rng.choice(['in', 'into'])} the basket"
    elif kind == "question":
        text, plain, answer = _question(f, a, others, rng)
        out["answer"] = ANSWERS.index(answer)
        out["ground_mask"] = np.array([0.0, 0.0]) if text.startswith(("how", "is there")) else out["ground_mask"]
    else:
        text, plain = refer(f, a, rng), f"the {NAMES[a]} block"
    return {"text": text, "plain": plain, "ground": goal, **out}


def _wording(task, rng, a, b, thirds):
    """A training instruction of `task` for blocks a (and b); a clause naming a third block only if there is one."""
    ws = [w for w in WORDINGS[task] if thirds or "{c}" not in w]
    c = NAMES[thirds[rng.integers(len(thirds))]] if thirds else None
    return ws[rng.integers(len(ws))].format(a=NAMES[a], b=None if b is None else NAMES[b], c=c)


def _question(f, a, others, rng):
    """(question, its plain wording, answer) about block a and the others present."""
    c = NAMES[a]
    q = rng.integers(6)
    if q == 0:
        return f"what colour is {refer(f, a, rng)}", f"what colour is the {c} block", c
    if q == 1:
        n = int(f["present"].sum()) if rng.random() < 0.5 else sum(b == "table" for b in f["below"])
        where = " on the table" if n != int(f["present"].sum()) else rng.choice(["", " on the table"])
        text = f"how many {rng.choice(['blocks', 'pieces'])} are there{where}"
        return text, text, str(n)
    if q == 2:
        x = rng.integers(4)
        text = f"is there a {NAMES[x]} {NOUNS[rng.integers(len(NOUNS))]}"
        return text, f"is there a {NAMES[x]} block", "yes" if f["present"][x] else "no"
    if q == 3 and f["basket"] is not None:
        return (f"is {refer(f, a, rng)} in the basket", f"is the {c} block in the basket",
                "yes" if f["below"][a] == "basket" else "no")
    if others:
        b = others[rng.integers(len(others))]
        if q in (3, 4):
            side = rng.choice(["left", "right"])
            yes = (f["pos"][a, 1] < f["pos"][b, 1]) == (side == "left")
            return (f"is {refer(f, a, rng, False)} {side} of {refer(f, b, rng, False)}",
                    f"is the {c} block {side} of the {NAMES[b]} block", "yes" if yes else "no")
        if f["below"][a] in NAMES and rng.random() < 0.5:      # half the time ask about what it does rest on
            b = NAMES.index(f["below"][a])
        return (f"is {refer(f, a, rng, False)} on {refer(f, b, rng, False)}",
                f"is the {c} block on the {NAMES[b]} block", "yes" if f["below"][a] == NAMES[b] else "no")
    return f"what colour is {refer(f, a, rng)}", f"what colour is the {c} block", c


# ---------------------------------------------------------------- rendering and caching the corpus
def render_scenes(seeds, perturb="plus", split="train", plus_p=0.8, task=None):
    """Scenes of `seeds`: corpus scenes (random_scene) or, with a task, that task's own after a
    reset (pretrain.py's benchmark). -> {images, twins (S, V, H, W, 3) u8, facts [dict]}."""
    import sim_ur7e                       # the env sits on top of world/: imported where it is used
    task_scenes = task is not None
    env = sim_ur7e.UR7eEnv(task or "pick_place", perturb=perturb, split=split, plus_p=plus_p)
    images, twins, facts = [], [], []
    for s in seeds:
        env.reset(int(s))
        f = task_scene(env) if task_scenes else random_scene(env, np.random.default_rng([s, 2]))
        if task_scenes:
            f["instruction"], f["slots"] = env.instruction, (env.target, env.base_block)
        images.append(env.render())
        twins.append(env.clean_twin()["images"])
        facts.append(f)
    env.close()
    return {"images": np.stack(images), "twins": np.stack(twins), "facts": facts}


def _shard_worker(job):
    seeds, plus_p, path = job
    part = render_scenes(seeds, plus_p=plus_p)
    np.savez(path + ".tmp.npz", images=part["images"], twins=part["twins"],
             facts=np.array(json.dumps([{k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in f.items()}
                                        for f in part["facts"]])))
    os.replace(path + ".tmp.npz", path)
    return path


def corpus_shards(scenes, plus_p, data_dir, seed0, log=print):
    """The corpus's `scenes` scenes from seed `seed0` on, in shards of SHARD rendered on two
    processes and cached under data_dir (an interrupted run keeps its shards; the folder's key
    hashes what draws and renders a scene, not the grammar, which is drawn per step).
    -> ([{images, twins, facts}] per shard, minutes spent rendering)."""
    import sim_ur7e
    from world import scene
    src = hashlib.sha1(inspect.getsource(random_scene).encode() + inspect.getsource(free_spot).encode())
    for module in (P, scene, sim_ur7e):
        with open(module.__file__, "rb") as f:
            src.update(f.read())
    key = hashlib.sha1(json.dumps([plus_p, src.hexdigest()]).encode()).hexdigest()[:10]
    folder = os.path.join(data_dir, f"pretrain_corpus_{key}")
    os.makedirs(folder, exist_ok=True)
    jobs = [(range(seed0 + i, seed0 + min(i + SHARD, scenes)), plus_p, os.path.join(folder, f"shard_{i // SHARD:04d}.npz"))
            for i in range(0, scenes, SHARD)]
    todo, minutes = [j for j in jobs if not os.path.exists(j[2])], 0.0
    if todo:
        from progress import Progress
        t0, bar = time.time(), Progress("corpus", len(jobs))
        with multiprocessing.get_context("spawn").Pool(2) as pool:          # one worker per core
            for n, _ in enumerate(pool.imap_unordered(_shard_worker, todo)):
                bar.update(len(jobs) - len(todo) + n + 1, f"shards of {SHARD} scenes")
        minutes = (time.time() - t0) / 60
        log(f"corpus: rendered {sum(len(j[0]) for j in todo)} scenes in {minutes:.1f} min -> {folder}")
    parts = []
    for _, _, path in jobs:
        with np.load(path) as f:
            parts.append({"images": f["images"], "twins": f["twins"], "facts": json.loads(str(f["facts"]))})
    return parts, minutes
