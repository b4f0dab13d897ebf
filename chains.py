"""The chain world's symbolic model: which subtasks a scene of four blocks and a basket allows,
what each does, and random chains of five, as CALVIN samples its evaluation chains from a
model of preconditions and effects (Mees et al., arXiv 2112.03227).

A scene's state says what each block rests on: "table", "basket", or another block's colour.
A subtask is a tuple (kind, a, b):
  ("pick_place", a, None)  put block a in the basket
  ("stack", a, b)          stack block a on block b
  ("unstack", a, b)        put block a, now resting on block b, on the table
Preconditions: a is clear (nothing on it) and not in the basket; for stack, b is clear, not in
the basket, not a itself nor what a already rests on, and a tower holds at most three blocks.

The model's functions take and return plain dicts. Below them, three functions put the chain
world into a sim_ur7e.UR7eEnv(task="chain"), as plus.py's perturbations do: build_scene (the
start as towers, and the chain), begin (a subtask's goal) and read_scene (the state read back
from the physics, by which a subtask is judged). This file imports the scene's geometry
(scene_ur7e.py), never sim_ur7e.py.
"""
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: offscreen rendering on CPU (Mesa)
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import plus  # noqa: E402
from scene_ur7e import BASKET_IN, BASKET_WALL, BLOCK_X, BLOCK_Y, COLOURS, HALF  # noqa: E402

BLOCKS = ("red", "green", "blue", "yellow")       # sim_ur7e.COLOURS, in its order
KINDS = ("pick_place", "stack", "unstack")
MAX_HEIGHT = 3                                    # blocks in one tower
CHAIN_LENGTH = 5


def on(state, b):
    """The block resting on b, or None."""
    return next((x for x, s in state.items() if s == b), None)


def level(state, x):
    """1 for a block on the table, 2 on top of one, ...; 0 in the basket."""
    s = state[x]
    return 0 if s == "basket" else 1 if s == "table" else 1 + level(state, s)


def allowed(state, sub):
    kind, a, b = sub
    if on(state, a) is not None or state[a] == "basket":
        return False
    if kind == "pick_place":
        return b is None
    if kind == "unstack":
        return b in state and state[a] == b
    return (kind == "stack" and b in state and b != a and state[a] != b and on(state, b) is None
            and state[b] != "basket" and level(state, b) < MAX_HEIGHT)


def apply(state, sub):
    """The state after the subtask (a new dict); ValueError if its preconditions fail."""
    if not allowed(state, sub):
        raise ValueError(f"subtask {sub} is not allowed in state {state}")
    kind, a, b = sub
    return {**state, a: {"pick_place": "basket", "stack": b, "unstack": "table"}[kind]}


def subtasks(state):
    """Every subtask the state allows, in a fixed order."""
    subs = [("pick_place", a, None) for a in state] + [("unstack", a, state[a]) for a in state]
    subs += [("stack", a, b) for a in state for b in state]
    return [s for s in subs if allowed(state, s)]


def initial_state(rng, blocks=BLOCKS):
    """A chain's first scene: every block on the table, or (half the time) one two-block tower."""
    state = {x: "table" for x in blocks}
    if rng.random() < 0.5:
        top, base = rng.choice(len(blocks), 2, replace=False)
        state[blocks[top]] = blocks[base]
    return state


def sample_chain(rng, state, n=CHAIN_LENGTH):
    """n subtasks that follow one another from `state`: each allowed where the last leaves the
    scene, all distinct, and no kind twice in a row (CALVIN's rules). Depth-first with random
    order, so every chain the model allows can come out; None if there is none."""
    def extend(state, chain):
        if len(chain) == n:
            return chain
        options = [s for s in subtasks(state) if s not in chain and (not chain or s[0] != chain[-1][0])]
        for i in rng.permutation(len(options)):
            found = extend(apply(state, options[i]), chain + [options[i]])
            if found:
                return found
        return None
    return extend(dict(state), [])


def towers(state):
    """The towers bottom-up (lists of blocks on the table), and the blocks in the basket."""
    out = []
    for x in state:
        if state[x] == "table":
            tower = [x]
            while on(state, tower[-1]) is not None:
                tower.append(on(state, tower[-1]))
            out.append(tower)
    return out, [x for x in state if state[x] == "basket"]


# ---------------------------------------------------------------- the chain world in the sim
def build_scene(env, rng):
    """Four blocks and the basket in env; the symbolic start (initial_state) built as towers;
    the chain of five subtasks it allows; the first of them set."""
    start = initial_state(rng)
    env.active = [c for c in COLOURS if start[c] == "table"]     # _place_objects spreads what stands on the table
    env._place_objects(rng)
    env.active = list(COLOURS)
    for c, below in start.items():
        if below != "table":                  # a tower: on its base, nudged, turned a little
            a, b = env._block_q[c], env._block_q[below]
            xy = env.data.qpos[b:b + 2] + rng.uniform(-0.004, 0.004, 2)
            yaw = rng.uniform(-0.3, 0.3)
            env.data.qpos[a:a + 7] = [*xy, 3 * HALF, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
    env.symbolic, env._chain_rng = start, np.random.default_rng(rng.integers(2**32))
    env.chain = sample_chain(rng, start)
    begin(env, env.chain[0])


def begin(env, sub):
    """Set subtask sub = (kind, a, b) as env's one to do now (its wording comes after): its goal
    state, and where the block should go (unstack: a free spot on the table; pick_place: the
    basket's quarter farthest from what lies in it)."""
    env.kind, env.target, env.base_block = sub
    env.goal_state = apply(env.symbolic, sub)
    env._start_z = env.block_pose(env.target)[0][2]
    others = [env.block_pose(c)[0] for c in COLOURS if c != env.target]
    rng = env._chain_rng
    if env.kind == "unstack":
        spots = [(o[:2], 0.03) for o in others] + [(env.basket_xy, BASKET_IN + 0.04)]
        xy = plus.free_spot(rng, lambda: np.array([rng.uniform(*BLOCK_X), rng.uniform(*BLOCK_Y)]), spots)
        env._goal_xy = xy if xy is not None else np.array([np.mean(BLOCK_X), np.mean(BLOCK_Y)])
    elif env.kind == "pick_place":
        corners = [env.basket_xy + 0.03 * np.array(c) for c in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
        inside = [o[:2] for o in others if np.all(np.abs(o[:2] - env.basket_xy) < BASKET_IN)]
        env._goal_xy = max(corners, key=lambda q: min([np.linalg.norm(q - o) for o in inside] or [1.0]))


def read_scene(env):
    """What each block of env rests on, read from the physics as this file spells it: "table",
    "basket", a block's colour, or None (held, tilted, fallen off)."""
    pose = {c: env.block_pose(c)[0] for c in COLOURS}
    out = {}
    for c, p in pose.items():
        a = env._block_q[c]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, env.data.qpos[a + 3:a + 7])
        upright = np.abs(R.reshape(3, 3)[2]).max() > 0.97          # some face within ~14 deg of up
        if np.all(np.abs(p[:2] - env.basket_xy) < BASKET_IN) and p[2] < BASKET_WALL + HALF:
            out[c] = "basket"
        elif not upright:
            out[c] = None
        elif abs(p[2] - HALF) < 0.006:
            out[c] = "table"
        else:
            out[c] = next((b for b, q in pose.items() if b != c and np.linalg.norm(p[:2] - q[:2]) < HALF
                           and abs(p[2] - q[2] - 2 * HALF) < 0.006), None)
    return out


if __name__ == "__main__":
    rng = np.random.default_rng(0)
    for _ in range(3):
        s = initial_state(rng)
        chain = sample_chain(rng, s)
        print("start:", towers(s)[0])
        for sub in chain:
            s = apply(s, sub)
            print(f"  {sub[0]:10s} {sub[1]:6s} {sub[2] or '':6s} -> towers {towers(s)[0]}, basket {towers(s)[1]}")
    kinds = [sub[0] for _ in range(500) for sub in sample_chain(rng, initial_state(rng))]
    print("kind shares over 500 chains:", {k: round(kinds.count(k) / len(kinds), 2) for k in KINDS})
