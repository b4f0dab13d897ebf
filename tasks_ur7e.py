"""What each task of the UR7e world asks and which episode seeds it may use: the task names, the
instruction templates, the VLM's vocabulary, the training wordings and the seed ranges.

sim_ur7e.py re-exports every name here (`from sim_ur7e import TEMPLATES` holds); this file imports
no project file but the scene's colours and the plus grammar (plus.py), which never import it.
"""
import plus
from scene_ur7e import COLOURS

TASKS = ("pick_place", "stack")
# task="chain": one scene of four blocks and the basket in which subtasks follow one another
# (chains.py: put a block in the basket, stack one on another, put one back on the table).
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
    """The plus grammar's `split` instructions for `task` (plus.plus_wordings)."""
    return plus.plus_wordings(task, split, TEMPLATES[task])
