"""The tasks of the UR7e world: what each asks and which episode seeds it may use (the task
names, instruction templates, the VLM's vocabulary, the training wordings, the seed ranges),
and the chain world's symbolic model.

The chain world (task="chain") is one scene of four blocks and the basket in which subtasks
follow one another. Its model says which subtasks a scene allows, what each does, and draws
random chains of five, as CALVIN samples its evaluation chains from a model of preconditions
and effects (Mees et al., arXiv 2112.03227). A scene's state says what each block rests on:
"table", "basket", or another block's colour. A subtask is a tuple (kind, a, b):
  ("pick_place", a, None)  put block a in the basket
  ("stack", a, b)          stack block a on block b
  ("unstack", a, b)        put block a, now resting on block b, on the table
Preconditions: a is clear (nothing on it) and not in the basket; for stack, b is clear, not in
the basket, not a itself nor what a already rests on, and a tower holds at most three blocks.
The model's functions take and return plain values; sim_ur7e.UR7eEnv builds a chain's scene
from them and reads its state back from the physics.

    python -m world.tasks     # three random chains, and the kinds' shares over 500
"""
import numpy as np

from world import perturbations as P
from world.scene import BASKET_IN, BASKET_WALL, BLOCK_X, BLOCK_Y, COLOURS, HALF

TASKS = ("pick_place", "stack")
# task="chain": the chain world, whose subtasks (KINDS) follow one another in one scene.
WORLDS = TASKS + ("chain",)
TEMPLATES = {
    "pick_place": ["put the {a} block in the basket", "place the {a} block into the basket",
                   "pick up the {a} block and drop it in the basket"],
    "stack": ["stack the {a} block on the {b} block", "put the {a} block on top of the {b} block",
              "place the {a} block onto the {b} block"],
    "unstack": ["put the {a} block on the table", "take the {a} block off the {b} block",
                "place the {a} block back on the table"],
}
# Episode seeds (one seed, one scene and one expert trajectory) in three disjoint ranges:
# training demos below 5 * 10^5 (training_seeds), choices made on validation seeds from
# 5 * 10^5, results reported on test seeds from 10^6.
TRAIN_SEED_STRIDE, VAL_SEED0, TEST_SEED0 = 100_000, 500_000, 1_000_000
TRAIN_SEEDS, MAX_DEMOS = range(10), TRAIN_SEED_STRIDE // 2


def training_seeds(seed, demos):
    """The scene seeds of `demos` training demonstrations for training seed `seed`. Seeds 0-4
    start at seed * 10^5 and seeds 5-9 halfway between, at (seed - 5) * 10^5 + 5 * 10^4, so
    ten training seeds of up to 5 * 10^4 demos each stay disjoint and below the validation
    seeds (an 8-seed comparison needs seeds 5-7). Anything else is a ValueError."""
    if seed not in TRAIN_SEEDS or not 1 <= demos <= MAX_DEMOS:
        raise ValueError(f"training seed must be in 0..{TRAIN_SEEDS[-1]} and demos in 1..{MAX_DEMOS}, "
                         f"got seed {seed} and {demos} demos")
    start = (seed % 5) * TRAIN_SEED_STRIDE + (seed // 5) * MAX_DEMOS
    return range(start, start + demos)


def instruction_vocabulary(task="stack"):
    """Every word of the training instructions (the VLM tokenizer's vocabulary): both tasks'
    for a per-task policy, and the unstacking subtask's too for the chain world's ("all")."""
    kinds = TASKS + (("unstack",) if task in ("all", "chain") else ())
    wordings = [t for k in kinds for t in TEMPLATES[k]] + [t for k in kinds for t in plus_wordings(k, "train")]
    words = {w for t in wordings for w in t.split() if "{" not in w}
    return sorted(words | set(COLOURS))


def training_wordings(task):
    """Every wording a training instruction of `task` may take: the clean templates and the plus
    grammar's training split (never a test wording)."""
    return sorted(set(TEMPLATES[task]) | set(plus_wordings(task, "train")))


def plus_wordings(task, split):
    """The plus grammar's `split` instructions for `task` (perturbations.plus_wordings)."""
    return P.plus_wordings(task, split, TEMPLATES[task])


# ---------------------------------------------------------------- the chain world's symbolic model
BLOCKS = tuple(COLOURS)                           # the chain world uses all four, in their order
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


FAILURES = ("nothing moved", "another block moved", "named block elsewhere", "named block held or fallen",
            "at its goal, not settled")


def failure(start, goal, end, sub):
    """Why a subtask failed, read from the symbolic states before it, of its goal and where the
    scene ended (rests_on): the instruction ignored (another block moved; the named block
    taken elsewhere, e.g. into the basket when told to stack) or the right act done badly (held,
    tilted or fallen; at its goal but not at rest, or the gripper still on it), or nothing done."""
    a = sub[1]
    if end[a] == goal[a]:
        return FAILURES[4]
    if end[a] is None:
        return FAILURES[3]
    if end[a] != start[a]:
        return FAILURES[2]
    return FAILURES[1] if any(end[x] != start[x] for x in start if x != a) else FAILURES[0]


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


def goal_xy(kind, rng, others, basket_xy):
    """Where a subtask's block should end up, (2,): unstack a free spot on the table, pick_place the
    basket's quarter farthest from what lies in it; None for stack (its base block says).
    others: the xy of every other block, (2,) each."""
    if kind == "unstack":
        spots = [(o, 0.03) for o in others] + [(basket_xy, BASKET_IN + 0.04)]
        xy = P.free_spot(rng, lambda: np.array([rng.uniform(*BLOCK_X), rng.uniform(*BLOCK_Y)]), spots)
        return xy if xy is not None else np.array([np.mean(BLOCK_X), np.mean(BLOCK_Y)])
    if kind == "pick_place":
        corners = [basket_xy + 0.03 * np.array(c) for c in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
        inside = [o for o in others if np.all(np.abs(o - basket_xy) < BASKET_IN)]
        return max(corners, key=lambda q: min([np.linalg.norm(q - o) for o in inside] or [1.0]))
    return None


def rests_on(poses, upright, basket_xy):
    """A scene's state from its blocks' centres (3,) and whether each stands upright: "table",
    "basket", the colour of the block below, or None (held, tilted, fallen off)."""
    out = {}
    for c, p in poses.items():
        if np.all(np.abs(p[:2] - basket_xy) < BASKET_IN) and p[2] < BASKET_WALL + HALF:
            out[c] = "basket"
        elif not upright[c]:
            out[c] = None
        elif abs(p[2] - HALF) < 0.006:
            out[c] = "table"
        else:
            out[c] = next((b for b, q in poses.items() if b != c and np.linalg.norm(p[:2] - q[:2]) < HALF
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
