"""LIBERO-Plus-style perturbations of the UR7e world (arXiv 2510.13626): seven dimensions,
each with a *train* range (the plus training set, `perturb="plus"`) and a *test* range
(evaluation) that never overlap, plus two evaluation-only conditions.

A perturbed scene is the clean scene of the same seed plus the perturbation (its draws come
from a second RNG stream), so conditions pair episode by episode. sim_ur7e.UR7eEnv.reset
applies the functions below; this file imports nothing from the project.

Shapes: H, W image height/width.
"""
import math

import numpy as np

PERTURBATIONS = ("camera", "robot_init", "language", "lighting", "background", "noise", "layout")
# Evaluation-only conditions (never in a training set): wordings with words no training
# instruction uses, and the same scene with the instruction naming another block.
EVAL_ONLY = ("paraphrase", "grounding")
# Wordings with words no training instruction uses (the `paraphrase` condition).
PARAPHRASES = {
    "pick_place": ["could you move the {a} cube into the bin", "grab the {a} one and put it in the basket",
                   "the {a} block belongs in the basket"],
    "stack": ["set the {a} cube on the {b} cube", "pile the {a} block onto the {b} one",
              "the {a} block belongs on top of the {b} block"],
    "unstack": ["lift the {a} cube off and leave it on the desk", "the {a} one should sit on the tabletop",
                "remove the {a} cube from the pile"],
}

# Every continuous parameter has a full magnitude range below. The range is cut into SLICES
# equal slices, alternately train and test, and a draw lands inside one of its split's slices,
# SLICE_MARGIN of a slice away from the edges: no training value comes near a test value, as
# LIBERO-Plus keeps its training camera poses 5 deg from any test pose, yet training covers the
# whole range the test probes. Severity s in [0, 1] scales every magnitude (the suite: s = 1).
SLICES, SLICE_MARGIN = 6, 0.1
PLUS_RANGES = {            # parameter: full magnitude (unit); "+-" = either sign, drawn at random
    "camera_azimuth": 30.0,     # deg, +-: the front camera circles the vertical through the workspace
    "camera_elevation": 10.0,   # deg, +-: ... and rises or sinks on that sphere
    "camera_distance": 0.2,     # relative, +-: ... and moves nearer or farther
    "camera_turn": 4.0,         # deg: ... and turns away from the workspace centre, any direction
    "robot_init": 0.3,          # rad: joint offset at reset along a random unit direction (6 joints)
    "light_level": 1.25,        # log2 of the factor on all light, +-: x0.42 .. x2.4
    "light_direction": 50.0,    # deg the sun tilts away from its default direction, any way
    "light_colour": 0.5,        # relative RGB tint of the sun and the headlight, random hue
    "table_colour": 0.8,        # blend of the table colour towards a random colour
    "pixel_noise": 24.0,        # Gaussian pixel noise sigma (grey levels), front image only
    "blur": 1.5,                # Gaussian blur sigma (pixels), front image only (before the noise)
    "layout_shift": 0.08,       # m the named block sits beyond the edge of the usual block region
}
# Discrete choices, split the same way. Background: the table's texture (plus the colour
# above); layout: 1-2 distractor objects among free spots (plus the target shift above).
TABLE_TEXTURES = {"train": (None, "checker", "speckle"), "test": ("grid", "fine_checker")}
TABLE_TEXTURE_XML = (
    '<texture name="checker" type="2d" builtin="checker" rgb1="1 1 1" rgb2=".65 .65 .65" width="64" height="64"/>'
    '<texture name="speckle" type="2d" builtin="flat" mark="random" random=".2" rgb1="1 1 1" markrgb=".5 .5 .5" '
    'width="128" height="128"/>'
    '<texture name="grid" type="2d" builtin="flat" mark="edge" rgb1="1 1 1" markrgb=".4 .4 .4" width="64" height="64"/>'
    '<material name="checker" texture="checker" texrepeat="6 6"/><material name="speckle" texture="speckle" texrepeat="3 3"/>'
    '<material name="grid" texture="grid" texrepeat="12 12"/><material name="fine_checker" texture="checker" texrepeat="30 30"/>')
DISTRACTORS = {            # name: (geom, resting height); free bodies parked out of view until used
    "brick": ('<geom type="box" size=".035 .015 .015" mass=".04" rgba=".5 .2 .6 1"/>', .015),
    "can": ('<geom type="cylinder" size=".02 .03" mass=".04" rgba=".9 .9 .9 1"/>', .03),
    "ball": ('<geom type="sphere" size=".022" mass=".04" rgba="1 .5 0 1"/>', .022),
    "bar": ('<geom type="capsule" size=".012 .04" quat="1 0 1 0" mass=".04" rgba=".2 .8 .8 1"/>', .012),
}
LAYOUT_DISTRACTORS = {"train": ("spare_block", "brick", "can"), "test": ("ball", "bar")}
# Language: a grammar of phrasings x verbs x an optional clause (which may name a distractor
# block {c}). The plus training set uses most combinations; the `language` test wordings are
# the held-out ones, made only of words the training combinations use (a test checks this).
# The clean TEMPLATES are training combinations; PARAPHRASES (new words) are `paraphrase`.
GRAMMAR = {
    "stack": (("stack", "put", "place", "set"),
              ("{v} the {a} block on the {b} block", "{v} the {a} block on top of the {b} block",
               "{v} the {a} block onto the {b} block", "on the {b} block {v} the {a} block",
               "the {a} block goes on the {b} block")),
    "pick_place": (("put", "place", "drop", "move"),
                   ("{v} the {a} block in the basket", "{v} the {a} block into the basket",
                    "pick up the {a} block and {v} it in the basket", "into the basket {v} the {a} block",
                    "the {a} block goes in the basket")),
    "unstack": (("put", "place", "set", "move"),           # the chain world's third subtask (world/tasks.py)
                ("{v} the {a} block on the table", "{v} the {a} block back on the table",
                 "take the {a} block off the {b} block", "{v} the {a} block from the {b} block onto the table",
                 "on the table {v} the {a} block")),
}
CLAUSES = ("{x}", "please {x}", "{x} now", "ignore the {c} block and {x}", "{x} not the {c} block")
# The plus training set turns each dimension on with this probability. 0.3 left 8% of the
# scenes clean and cost most of the clean success; 0.1 (48% clean) at 6000 steps kept it (docs/EXPERIMENTS.md).
PLUS_P = 0.1


def plus_wordings(task, split, clean):
    """The grammar's instructions for `split`: every 4th combination (in a fixed order) that is
    not one of the task's clean wordings `clean` is test."""
    verbs, cores = GRAMMAR[task]
    combos = sorted({cl.replace("{x}", core.replace("{v}", v)) for core in cores for v in verbs for cl in CLAUSES})
    clean = set(clean)
    test = [c for c in combos if c not in clean][3::4]
    return test if split == "test" else [c for c in combos if c not in test]


def plus_draw(rng, split, s=1.0, signed=False):
    """A magnitude in [0, s] inside one of `split`'s slices (uniform within it)."""
    k = 2 * rng.integers(SLICES // 2) + (split == "test")
    u = rng.uniform(k + SLICE_MARGIN, k + 1 - SLICE_MARGIN) / SLICES
    return s * u * (rng.choice([-1.0, 1.0]) if signed else 1.0)


def plus_training_draw(rng, p=PLUS_P):
    """The dimensions one plus training scene perturbs (each with probability p), severity 1."""
    return {dim: 1.0 for dim in PERTURBATIONS if rng.random() < p}


def random_unit(rng, n=3):
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


def gaussian_blur(img, sigma):
    """Separable Gaussian blur of one uint8 image (H, W, 3)."""
    r = max(1, int(math.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    x = np.pad(img.astype(np.float32), ((r, r), (r, r), (0, 0)), mode="edge")
    x = sum(k[i] * x[i:i + img.shape[0]] for i in range(2 * r + 1))                 # (H, W + 2r, 3)
    return sum(k[i] * x[:, i:i + img.shape[1]] for i in range(2 * r + 1))          # (H, W, 3) float

# ------------------------------------------------------------------ applied by UR7eEnv
def checked(perturb, split, plus_p):
    """UR7eEnv's perturbation arguments, checked: "plus", or {dimension: severity in [0, 1]}."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    if not 0.0 <= plus_p <= 1.0:
        raise ValueError(f"plus_p must be a probability in [0, 1], got {plus_p!r}")
    if perturb == "plus":
        return perturb
    for k, v in dict(perturb or {}).items():
        if k not in PERTURBATIONS + EVAL_ONLY:
            raise ValueError(f"unknown perturbation {k!r}; choose from {PERTURBATIONS + EVAL_ONLY} or 'plus'")
        if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
            raise ValueError(f"perturbation severity for {k!r} must be a number in [0, 1], got {v!r}")
    return dict(perturb or {})


def model_defaults(m):
    """The MjModel fields perturb_visuals and perturb_layout edit, as built (restore_defaults)."""
    fields = {k: getattr(m, k).copy() for k in ("cam_pos", "body_pos", "light_diffuse", "light_dir", "geom_rgba",
                                                "geom_matid")}
    return fields, (m.vis.headlight.ambient.copy(), m.vis.headlight.diffuse.copy())


def restore_defaults(m, defaults):
    fields, (ambient, diffuse) = defaults
    for k, v in fields.items():
        getattr(m, k)[:] = v
    m.vis.headlight.ambient[:], m.vis.headlight.diffuse[:] = ambient, diffuse


VISUAL = ("camera", "lighting", "background", "noise")      # what a clean twin undoes (layout, robot init: physical)


class visual_defaults:
    """`with visual_defaults(m, defaults, look, table):` the model's camera, lights, headlight,
    table look and camera target as built, restored to the perturbed values on exit. The
    basket's body_pos is physical and stays as it is."""

    def __init__(self, m, defaults, look, table):
        self.m, (self.fields, self.head), self.look, self.table = m, defaults, look, table

    def __enter__(self):
        m, f = self.m, self.fields
        self.saved = ([m.cam_pos.copy(), m.light_diffuse.copy(), m.light_dir.copy(), m.body_pos[self.look].copy(),
                       m.geom_rgba[self.table].copy(), m.geom_matid[self.table].copy()],
                      m.vis.headlight.ambient.copy(), m.vis.headlight.diffuse.copy())
        m.cam_pos[:], m.light_diffuse[:], m.light_dir[:] = f["cam_pos"], f["light_diffuse"], f["light_dir"]
        m.body_pos[self.look], m.geom_rgba[self.table] = f["body_pos"][self.look], f["geom_rgba"][self.table]
        m.geom_matid[self.table] = f["geom_matid"][self.table]
        m.vis.headlight.ambient[:], m.vis.headlight.diffuse[:] = self.head
        return self

    def __exit__(self, *exc):
        m, (cam, diffuse, light_dir, look, rgba, matid), ambient, head = self.m, *self.saved
        m.cam_pos[:], m.light_diffuse[:], m.light_dir[:], m.body_pos[self.look] = cam, diffuse, light_dir, look
        m.geom_rgba[self.table], m.geom_matid[self.table] = rgba, matid
        m.vis.headlight.ambient[:], m.vis.headlight.diffuse[:] = ambient, head


def free_spot(rng, sample, spots, radius=0.03):
    """A sampled xy that keeps clear of every (centre, radius) in spots (None if none is found)."""
    for _ in range(200):
        xy = sample()
        if all(np.linalg.norm(xy - s) > r + radius + 0.04 for s, r in spots):
            return xy
    return None


def layout_plan(rng, split, sev, region, spots, own_xy):
    """The layout dimension's draws: the named block moves beyond the usual region's edge, and
    1-2 distractors join the scene, each clear of the occupied spots. region: the training range
    of block centres ((x0, x1), (y0, y1)); spots: [(centre (2,), radius)] taken, own_xy the named
    block's among them. Returns (the spots now taken, the named block's new xy or None where no
    free one was found, [(distractor name, xy, yaw)]); sim_ur7e.UR7eEnv places them."""
    (x0, x1), (y0, y1) = region
    shift = plus_draw(rng, split, sev) * PLUS_RANGES["layout_shift"]
    side = rng.integers(3)                      # 0: nearer the robot (x-), 1: farther (x+), 2: right (y-)

    def beyond():
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        x = x0 - shift if side == 0 else x1 + shift if side == 1 else x
        return np.array([x, y0 - shift if side == 2 else y])
    spots = [(c, r) for c, r in spots if not np.allclose(c, own_xy)]            # not its own
    xy = free_spot(rng, beyond, spots)
    spots.append(((own_xy if xy is None else xy).copy(), 0.03))
    placed = []
    for name in rng.choice(LAYOUT_DISTRACTORS[split], size=rng.integers(1, 3), replace=False):
        where = free_spot(rng, lambda: np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)]), spots)
        if where is None:
            continue
        spots.append((where, 0.03))
        placed.append((name, where, rng.uniform(-math.pi, math.pi)))
    return spots, xy, placed


def perturb_visuals(model, rng, split, p, look, table):
    """Camera, light and background edits of the MjModel (look: the body the front camera
    targets, table: the table geom). Returns the front image's (blur, noise sigma) or None."""
    m, draw = model, lambda key, sev, **kw: plus_draw(rng, split, sev, **kw) * PLUS_RANGES[key]
    if p.get("camera", 0) > 0:                  # the front camera on a sphere around the workspace
        s, cam = p["camera"], m.camera("front").id
        centre = m.body_pos[look].copy()
        off = m.cam_pos[cam] - centre
        r, az, el = np.linalg.norm(off), math.atan2(off[1], off[0]), math.asin(off[2] / np.linalg.norm(off))
        az += math.radians(draw("camera_azimuth", s, signed=True))
        el += math.radians(draw("camera_elevation", s, signed=True))
        r *= 1 + draw("camera_distance", s, signed=True)
        m.cam_pos[cam] = centre + r * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        view = -off / np.linalg.norm(off)       # turn: the camera looks at a point beside the centre
        u = np.cross(view, [0.0, 0.0, 1.0])
        u /= np.linalg.norm(u)
        phi = rng.uniform(0, 2 * math.pi)
        side = math.cos(phi) * u + math.sin(phi) * np.cross(u, view)
        m.body_pos[look] = centre + r * math.tan(math.radians(draw("camera_turn", s))) * side
    if p.get("lighting", 0) > 0:                # level, direction and colour of the light
        s = p["lighting"]
        tint = np.clip(1 + draw("light_colour", s) * random_unit(rng), 0.2, None)
        gain = 2 ** draw("light_level", s, signed=True) * tint
        m.light_diffuse[:] *= gain
        m.vis.headlight.ambient[:] *= gain
        m.vis.headlight.diffuse[:] *= gain
        d0 = m.light_dir[0] / np.linalg.norm(m.light_dir[0])
        w = np.cross(d0, random_unit(rng))
        t = math.radians(draw("light_direction", s))
        m.light_dir[0] = math.cos(t) * d0 + math.sin(t) * w / np.linalg.norm(w)
    if p.get("background", 0) > 0:              # table colour and texture
        s = p["background"]
        tex = TABLE_TEXTURES[split][rng.integers(len(TABLE_TEXTURES[split]))]
        m.geom_matid[table] = -1 if tex is None else m.material(tex).id
        mix = draw("table_colour", s)
        m.geom_rgba[table, :3] = (1 - mix) * m.geom_rgba[table, :3] + mix * rng.uniform(0.1, 1, 3)
    if p.get("noise", 0) > 0:                   # blur, then pixel noise, on the front image
        return draw("blur", p["noise"]), draw("pixel_noise", p["noise"])
    return None


def perturb_wording(rng, task, split, p, wording, clean):
    """The instruction's template under `language` (the grammar's `split` wordings) or
    `paraphrase` (unseen words); clean: the task's clean templates."""
    if p.get("language", 0) > 0:
        wordings = plus_wordings(task, split, clean)
        wording = wordings[rng.integers(len(wordings))]
    if p.get("paraphrase", 0) > 0:
        wording = PARAPHRASES[task][rng.integers(len(PARAPHRASES[task]))]
    return wording


def degrade_front(img, front_noise, rng):
    """LIBERO-Plus's image noise on the front camera only: blur, then Gaussian pixel noise.
    img uint8 (H, W, 3) -> uint8 (H, W, 3)."""
    blur, sigma = front_noise
    return np.clip(gaussian_blur(img, blur) + rng.normal(0, sigma, img.shape), 0, 255).astype(np.uint8)
