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
sim_ur7e.UR7eEnv(task="chain") builds the scene, reads this state back from the physics and
judges a subtask by it; this file imports nothing from the project.
"""
import numpy as np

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
