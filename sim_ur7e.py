"""A self-contained MuJoCo UR7e tabletop world: pick-and-place and block stacking.

Everything is built from primitive geoms in this file (no meshes, no downloads).
The arm is an exact UR7e kinematic chain (UR7e = UR5e kinematics, 7.5 kg payload);
a two-finger parallel gripper sits on the tool flange; two cameras (front, wrist).

Shapes: H, W image height/width; S state dim (11); A action dim (5).

Observation (dict):
  images       uint8 (2, H, W, 3)  cameras in order (front, wrist)
  state        float32 (11,):  0-2 TCP position x, y, z (world, m)
                               3   TCP yaw about world z (rad)
                               4   gripper opening in [0, 1] (1 = fully open)
                               5-10 arm joint angles (rad, UR DH convention)
  instruction  str
Action float (5,), absolute targets, clipped to ACTION_LOW / ACTION_HIGH:
  0-2 TCP target position x, y, z (world, m)
  3   TCP target yaw (rad); the tool always points straight down
  4   gripper command in [0, 1] (0 = open, 1 = closed)
Each action is held for 1/10 s (10 Hz control); damped-least-squares IK turns the
TCP target into joint targets for the position servos, rate-limited to pi rad/s.

task="chain" (the same observation and action): four blocks and the basket, a chain of five
subtasks (chains.py) done one after the other in one scene; next_subtask() moves on without
resetting the robot, and success is the whole scene reading as the subtask's effect.
"""
import atexit
import copy
import math
import os
import weakref
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering on CPU (Mesa)
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import chains  # noqa: E402  (the chain world's symbolic model; it never imports this file)
import plus  # noqa: E402  (the LIBERO-Plus perturbations; plus.py never imports this file)
from plus import EVAL_ONLY, PERTURBATIONS, PLUS_P, PLUS_RANGES, plus_draw, random_unit  # noqa: E402,F401  (re-exported)

TASKS = ("pick_place", "stack")
# task="chain": one scene of four blocks and the basket in which subtasks follow one another
# (chains.py: put a block in the basket, stack one on another, put one back on the table).
WORLDS = TASKS + ("chain",)
COLOURS = {"red": (0.85, 0.1, 0.1), "green": (0.1, 0.7, 0.15), "blue": (0.1, 0.25, 0.9), "yellow": (0.95, 0.85, 0.1)}
TEMPLATES = {
    "pick_place": ["put the {a} block in the basket", "place the {a} block into the basket",
                   "pick up the {a} block and drop it in the basket"],
    "stack": ["stack the {a} block on the {b} block", "put the {a} block on top of the {b} block",
              "place the {a} block onto the {b} block"],
    "unstack": ["put the {a} block on the table", "take the {a} block off the {b} block",
                "place the {a} block back on the table"],
}
ARM_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
              "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
HALF = 0.025             # block half size (5 cm cubes: ~6 px in the 64 px front view)
BASKET_IN = 0.07         # basket inner half width
BASKET_WALL = 0.05       # basket wall height
TCP_OFFSET = 0.065       # flange -> TCP along the tool z axis (between the finger tips)
FINGER_OPEN = 0.04       # finger slide travel: half gap when open
ACTION_LOW = np.array([0.25, -0.35, 0.005, -math.pi / 2, 0.0])
ACTION_HIGH = np.array([0.75, 0.35, 0.45, math.pi / 2, 1.0])
HOME_TCP = np.array([0.45, 0.0, 0.25])
BLOCK_X, BLOCK_Y = (0.35, 0.58), (-0.2, 0.12)      # training range of block centres
PARK = np.array([-2.0, 2.0, HALF])                   # unused blocks wait out of view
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


def dh_forward(q):
    """UR DH forward kinematics: base -> tool flange as a 4x4 matrix (reference for tests)."""
    T = np.eye(4)
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        T = T @ np.array([[ct, -st * ca, st * sa, DH_A[i] * ct], [st, ct * ca, -ct * sa, DH_A[i] * st],
                          [0, sa, ca, DH_D[i]], [0, 0, 0, 1]])
    return T


def _block_xml(name, rgb):
    return (f'<body name="{name}" pos="{PARK[0]} {PARK[1]} {HALF}"><freejoint/>'
            f'<geom type="box" size="{HALF} {HALF} {HALF}" mass="0.05" rgba="{rgb[0]} {rgb[1]} {rgb[2]} 1" '
            f'friction="1.2 0.01 0.001" condim="4"/></body>')


def build_xml(image_size=64):
    """The scene as MJCF. Arm chain: parent-frame offsets in MuJoCo Menagerie's convention,
    whose root is the DH base frame turned 180 deg about z (hence quat 0 0 0 1 under `base`).
    The `base` body itself is turned 180 deg in the world so the arm works towards +x."""
    arm = """
<body name="mroot" quat="0 0 0 1">
 <geom type="cylinder" size=".075 .045" pos="0 0 .045" class="vis"/>
 <body name="shoulder" pos="0 0 .1625"><inertial pos="0 0 0" mass="3.7" diaginertia=".0103 .0103 .0067"/>
  <joint name="shoulder_pan_joint" axis="0 0 1" class="big"/><geom type="cylinder" size=".06 .06" class="vis"/>
  <body name="upper_arm" pos="0 .138 0" quat="1 0 1 0"><inertial pos="0 0 .2125" mass="8.393" diaginertia=".134 .134 .0151"/>
   <joint name="shoulder_lift_joint" axis="0 1 0" class="big"/>
   <geom type="capsule" fromto="0 0 0 0 0 .425" size=".054" class="vis"/>
   <body name="forearm" pos="0 -.131 .425"><inertial pos="0 0 .196" mass="2.275" diaginertia=".0312 .0312 .004"/>
    <joint name="elbow_joint" axis="0 1 0" class="big" range="-3.1416 3.1416"/>
    <geom type="capsule" fromto="0 0 0 0 0 .3922" size=".04" class="vis"/>
    <body name="wrist1" pos="0 0 .3922" quat="1 0 1 0"><inertial pos="0 .127 0" mass="1.219" diaginertia=".0025 .0025 .0021"/>
     <joint name="wrist_1_joint" axis="0 1 0" class="small"/><geom type="cylinder" size=".04 .05" quat="1 1 0 0" pos="0 .07 0" class="vis"/>
     <body name="wrist2" pos="0 .1263 0"><inertial pos="0 0 .1" mass="1.219" diaginertia=".0025 .0025 .0021"/>
      <joint name="wrist_2_joint" axis="0 0 1" class="small"/><geom type="cylinder" size=".04 .05" pos="0 0 .05" class="vis"/>
      <body name="wrist3" pos="0 0 .0997"><inertial pos="0 .077 0" mass=".1889" diaginertia=".0001 .0001 .0001"/>
       <joint name="wrist_3_joint" axis="0 1 0" class="small"/><geom type="cylinder" size=".04 .04" quat="1 1 0 0" pos="0 .06 0" class="vis"/>
       <site name="flange" pos="0 .0996 0" quat="-1 1 0 0"/>
       <body name="gripper" pos="0 .0996 0" quat="-1 1 0 0"><inertial pos="0 0 .03" mass=".3" diaginertia=".0003 .0003 .0003"/>
        <geom type="box" size=".055 .02 .015" pos="0 0 .015" rgba=".2 .2 .2 1"/>
        <camera name="wrist" pos="0 -.06 .0" quat="0 1 0 0" fovy="80"/>
        <site name="tcp" pos="0 0 %(tcp)s" size=".005"/>
        <body name="finger_l"><joint name="finger_l" type="slide" axis="1 0 0" class="finger"/>
         <geom name="finger_l" type="box" size=".006 .012 .025" pos=".006 0 .055" class="pad"/></body>
        <body name="finger_r"><joint name="finger_r" type="slide" axis="-1 0 0" class="finger"/>
         <geom name="finger_r" type="box" size=".006 .012 .025" pos="-.006 0 .055" class="pad"/></body>
       </body></body></body></body></body></body></body></body>""" % {"tcp": TCP_OFFSET}
    arm = arm.replace("<body name=", '<body gravcomp="1" name=')  # servos track without gravity sag
    wall = [(f"{BASKET_IN + .005} 0 {BASKET_WALL / 2}", f".005 {BASKET_IN + .01} {BASKET_WALL / 2}"),
            (f"-{BASKET_IN + .005} 0 {BASKET_WALL / 2}", f".005 {BASKET_IN + .01} {BASKET_WALL / 2}"),
            (f"0 {BASKET_IN + .005} {BASKET_WALL / 2}", f"{BASKET_IN} .005 {BASKET_WALL / 2}"),
            (f"0 -{BASKET_IN + .005} {BASKET_WALL / 2}", f"{BASKET_IN} .005 {BASKET_WALL / 2}"),
            ("0 0 .0025", f"{BASKET_IN} {BASKET_IN} .0025")]
    basket = "".join(f'<geom type="box" pos="{p}" size="{s}" rgba=".55 .35 .2 1"/>' for p, s in wall)
    blocks = "".join(_block_xml(n, c) for n, c in COLOURS.items())
    # Distractors park inside the box the parked blocks and basket already span: a larger model
    # extent would move the cameras' clip planes and change every clean image.
    blocks += "".join(f'<body name="{n}" pos="{PARK[0] + 0.1 * i} {PARK[1] - 0.3} {HALF}"><freejoint/>{g}</body>'
                      for i, (n, (g, _)) in enumerate(plus.DISTRACTORS.items()))
    return f"""<mujoco model="ur7e_tabletop">
<compiler angle="radian" autolimits="true"/>
<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
<visual><global offwidth="{max(image_size, 256)}" offheight="{max(image_size, 256)}"/><quality shadowsize="0" offsamples="0" numslices="12" numstacks="4" numquads="1"/></visual>
<asset>{plus.TABLE_TEXTURE_XML}</asset>
<default>
 <joint armature="0.1" damping="0" range="-6.2832 6.2832"/>
 <geom condim="4" friction="1.0 0.01 0.001"/>
 <default class="vis"><geom contype="0" conaffinity="0" rgba=".6 .65 .7 1"/></default>
 <default class="pad"><geom friction="1.5 0.02 0.002" rgba=".15 .15 .15 1" condim="4"/></default>
 <default class="big"><joint/></default><default class="small"><joint/></default>
 <default class="finger"><joint range="0 {FINGER_OPEN}" damping="4" armature="0.01"/></default>
</default>
<worldbody>
 <light name="sun" pos="0.5 0.5 1.5" dir="-0.2 -0.3 -1" directional="true" castshadow="false" diffuse=".6 .6 .6"/>
 <geom name="table" type="plane" size="1.5 1.5 .05" rgba=".55 .53 .5 1"/>
 <body name="look_at" pos="0.47 0.03 0"/>
 <camera name="front" pos="0.8 0.04 0.7" mode="targetbody" target="look_at" fovy="42"/>
 <body name="base" quat="0 0 0 1">{arm}</body>
 <body name="basket" pos="{PARK[0]} {-PARK[1]} 0">{basket}</body>
 {blocks}
</worldbody>
<actuator>
 {"".join(f'<position name="{j}" joint="{j}" kp="{kp}" kv="{kv}" forcerange="-{f} {f}" ctrlrange="-6.2832 6.2832"/>'
          for j, kp, kv, f in zip(ARM_JOINTS, [2000] * 3 + [500] * 3, [150] * 3 + [30] * 3, [150] * 3 + [28] * 3))}
 <position name="finger_l" joint="finger_l" kp="300" kv="10" forcerange="-15 15" ctrlrange="0 {FINGER_OPEN}"/>
 <position name="finger_r" joint="finger_r" kp="300" kv="10" forcerange="-15 15" ctrlrange="0 {FINGER_OPEN}"/>
</actuator>
</mujoco>"""


@dataclass
class SimConfig:
    task: str = "stack"
    image_size: int = 64
    control_hz: int = 10
    substeps: int = 50                 # 50 x 2 ms physics steps per 10 Hz action
    max_steps: int = 100               # episode step limit (10 s); the expert needs ~45
    stable_steps: int = 5              # success must hold for 0.5 s after release
    perturb: dict = field(default_factory=dict)   # or "plus"
    split: str = "test"                # which perturbation ranges: "train" or "test"
    plus_p: float = PLUS_P             # perturb="plus": the chance each dimension is on in a scene


class UR7eEnv:
    """The tabletop world. `reset(seed)` -> (obs, info); `step(action)` -> gym-style 5-tuple."""

    def __init__(self, task="stack", image_size=64, perturb=None, render=True, max_steps=100, split="test",
                 plus_p=PLUS_P):
        """perturb: {dimension: severity in [0, 1]} drawn from `split`'s ranges ("test" or
        "train"), or "plus": every reset perturbs a random subset of dimensions (each with
        probability plus_p), train ranges."""
        if task not in WORLDS:
            raise ValueError(f"unknown task {task!r}; choose one of {WORLDS}")
        if task == "chain" and isinstance(perturb, dict) and perturb.get("layout", 0) > 0:
            raise ValueError("the chain world has no layout perturbation: it moves the one named block")
        perturb = plus.checked(perturb, split, plus_p)
        self.cfg = SimConfig(task=task, image_size=image_size, perturb=perturb, max_steps=max_steps,
                             split="train" if perturb == "plus" else split, plus_p=plus_p)
        self.task, self.render_images = task, render
        self.model = mujoco.MjModel.from_xml_string(build_xml(image_size))
        self.data = mujoco.MjData(self.model)
        self._ik = mujoco.MjData(self.model)
        m = self.model
        self.action_dim, self.state_dim = 5, 11
        self._arm_q = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._arm_v = np.array([m.joint(j).dofadr[0] for j in ARM_JOINTS])
        self._fingers = [m.joint("finger_l").qposadr[0], m.joint("finger_r").qposadr[0]]
        self._tcp = m.site("tcp").id
        self._blocks = {c: m.body(c).id for c in COLOURS}
        self._block_q = {c: m.joint(m.body(c).jntadr[0]).qposadr[0] for c in COLOURS}
        self._block_v = {c: m.joint(m.body(c).jntadr[0]).dofadr[0] for c in COLOURS}
        self._geom_body = m.geom_bodyid
        self._gripper_list = [m.body(b).id for b in ("gripper", "finger_l", "finger_r")]
        self._finger_geoms = (m.geom("finger_l").id, m.geom("finger_r").id)
        self._distractor_q = {n: m.joint(m.body(n).jntadr[0]).qposadr[0] for n in plus.DISTRACTORS}
        self._look, self._table = m.body("look_at").id, m.geom("table").id
        self._defaults = plus.model_defaults(m)            # what the visual perturbations edit
        self._renderer, self._front_noise, self._twin = None, None, None
        self.home_q = self._solve_ik(np.array([0.0, -1.2, 1.9, -2.27, -1.57, 0.0]), HOME_TCP, 0.0, iters=200)

    # ---------------------------------------------------------------- kinematics
    def _solve_ik(self, q, pos, yaw, iters=8):
        """Damped least squares on the 6-D TCP pose error (position + tool-down orientation)."""
        d, m = self._ik, self.model
        c, s = math.cos(yaw), math.sin(yaw)
        R_des = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])  # columns: x=(c,s,0), y=(s,-c,0), z=down
        q = q.copy()
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(iters):
            d.qpos[self._arm_q] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            R = d.site_xmat[self._tcp].reshape(3, 3)
            err = np.concatenate([pos - d.site_xpos[self._tcp], 0.5 * np.cross(R, R_des, axisb=0, axisa=0).sum(0)])
            if np.abs(err).max() < 1e-5:
                break
            mujoco.mj_jacSite(m, d, jp, jr, self._tcp)
            J = np.vstack([jp, jr])[:, self._arm_v]                                   # (6, 6)
            q += J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), err)
        return q

    def flange_in_base(self, q):
        """Model forward kinematics: tool flange pose (p (3,), R (3, 3)) in the `base` body's
        frame for arm joints q, computed on scratch data (compare with dh_forward)."""
        m, d = self.model, self._ik
        d.qpos[self._arm_q] = q
        mujoco.mj_kinematics(m, d)
        b, f = m.body("base").id, m.site("flange").id
        Rb = d.xmat[b].reshape(3, 3)
        return Rb.T @ (d.site_xpos[f] - d.xpos[b]), Rb.T @ d.site_xmat[f].reshape(3, 3)

    def tcp_pose(self):
        R = self.data.site_xmat[self._tcp].reshape(3, 3)
        return self.data.site_xpos[self._tcp].copy(), math.atan2(R[1, 0], R[0, 0])

    def block_pose(self, colour):
        """Block centre (3,) and yaw folded into [-pi/4, pi/4] (a cube looks the same every 90 deg)."""
        a = self._block_q[colour]
        w, x, y, z = self.data.qpos[a + 3:a + 7]
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        return self.data.qpos[a:a + 3].copy(), (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4

    def gripper_opening(self):
        return float(self.data.qpos[self._fingers].sum() / (2 * FINGER_OPEN))

    # ---------------------------------------------------------------- episodes
    def reset(self, seed=0):
        rng = np.random.default_rng(seed)
        prng = np.random.default_rng([seed, 1])     # the perturbations' own stream: the clean scene stays
        m, d = self.model, self.data
        p = plus.plus_training_draw(prng, self.cfg.plus_p) if self.cfg.perturb == "plus" else self.cfg.perturb
        self.perturbed = dict(p)                    # this episode's dimensions and severities
        plus.restore_defaults(m, self._defaults)
        mujoco.mj_resetData(m, d)
        colours = list(rng.permutation(list(COLOURS)))
        self.active = colours[:3]
        self.target = self.active[0]
        self.base_block = self.active[1] if self.task == "stack" else None
        self.kind, self.chain, self.subtask = self.task, None, 0
        if self.task == "chain":
            p.pop("layout", None)                   # layout moves the named block: no sense in a chain
            self.perturbed.pop("layout", None)
            self._reset_chain(rng)
        else:
            self._place_objects(rng)
        q0 = self.home_q + rng.uniform(-1, 1, 6) * 0.03
        wording = TEMPLATES[self.kind][rng.integers(len(TEMPLATES[self.kind]))]
        self._noise_rng = np.random.default_rng(rng.integers(2**32))
        split = self.cfg.split
        if p.get("layout", 0) > 0:
            plus.perturb_layout(self, prng, split, p["layout"], colours[3], (BLOCK_X, BLOCK_Y), HALF)
        if p.get("robot_init", 0) > 0:
            q0 = q0 + plus_draw(prng, split, p["robot_init"]) * PLUS_RANGES["robot_init"] * random_unit(prng, 6)
        d.qpos[self._arm_q] = q0
        d.qpos[self._fingers] = FINGER_OPEN
        d.ctrl[:6], d.ctrl[6:] = q0, FINGER_OPEN
        self._front_noise = plus.perturb_visuals(m, prng, split, p, self._look, self._table)
        if p.get("grounding", 0) > 0 and self.task != "chain":     # same scene, the instruction names another block
            self.target = self.active[2]
        self._prng = prng
        self._word(wording)
        mujoco.mj_forward(m, d)
        self.steps, self._stable, self.lifted, self.phase = 0, 0, False, "approach"
        self._q_cmd = q0.copy()
        return self._obs(), self._info(False)

    def _word(self, wording):
        """The instruction from the clean `wording`, perturbed where the scene's language is."""
        canonical = wording
        wording = plus.perturb_wording(self._prng, self.kind, self.cfg.split, self.perturbed, wording,
                                       TEMPLATES[self.kind])
        other = [c for c in self.active if c not in (self.target, self.base_block)]
        self.instruction = wording.format(a=self.target, b=self.base_block, c=other[0])
        self.canonical_instruction = canonical.format(a=self.target, b=self.base_block, c=other[0])
        self.slots = {"a": self.target, "b": self.base_block, "c": other[0]}     # what the wording's {a} {b} {c} name

    # ---------------------------------------------------------------- the chain world (task="chain")
    def _reset_chain(self, rng):
        """Four blocks and the basket; the symbolic start (chains.initial_state) built as towers;
        the chain of five subtasks it allows; the first of them set."""
        start = chains.initial_state(rng)
        on_table = [c for c in COLOURS if start[c] == "table"]
        self.active = on_table                    # _place_objects spreads what stands on the table
        self._place_objects(rng)
        self.active = list(COLOURS)
        for c, below in start.items():
            if below != "table":                  # a tower: on its base, nudged, turned a little
                a, b = self._block_q[c], self._block_q[below]
                xy = self.data.qpos[b:b + 2] + rng.uniform(-0.004, 0.004, 2)
                yaw = rng.uniform(-0.3, 0.3)
                self.data.qpos[a:a + 7] = [*xy, 3 * HALF, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
        self.symbolic, self._chain_rng = start, np.random.default_rng(rng.integers(2**32))
        self.chain = chains.sample_chain(rng, start)
        self._begin(self.chain[0])

    def _begin(self, sub):
        """Set subtask sub = (kind, a, b) as the one to do now (its wording comes after)."""
        self.kind, self.target, self.base_block = sub
        self.goal_state = chains.apply(self.symbolic, sub)
        self._start_z = self.block_pose(self.target)[0][2]
        others = [self.block_pose(c)[0] for c in COLOURS if c != self.target]
        if self.kind == "unstack":                # a free spot on the table, clear of blocks and basket
            spots = [(o[:2], 0.03) for o in others] + [(self.basket_xy, BASKET_IN + 0.04)]
            xy = plus.free_spot(self._chain_rng, lambda: np.array([self._chain_rng.uniform(*BLOCK_X),
                                                                    self._chain_rng.uniform(*BLOCK_Y)]), spots)
            self._goal_xy = xy if xy is not None else np.array([np.mean(BLOCK_X), np.mean(BLOCK_Y)])
        elif self.kind == "pick_place":           # the basket's quarter farthest from what lies in it
            corners = [self.basket_xy + 0.03 * np.array(c) for c in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
            inside = [o[:2] for o in others if np.all(np.abs(o[:2] - self.basket_xy) < BASKET_IN)]
            self._goal_xy = max(corners, key=lambda q: min([np.linalg.norm(q - o) for o in inside] or [1.0]))

    def next_subtask(self):
        """After a finished subtask, go on to the chain's next one in the same scene: the robot
        is not reset. Returns the observation with the new instruction. IndexError past the
        chain's end; ValueError while the scene does not read as the last subtask's effect (a
        chain stops at its first failure)."""
        if self.chain is None or self.subtask + 1 >= len(self.chain):
            raise IndexError("no next subtask: the chain world's chain is over (or this is no chain world)")
        if self.read_state() != self.goal_state:
            raise ValueError(f"subtask {self.subtask + 1} ({self.instruction!r}) is not done: the scene reads "
                             f"{self.read_state()}, not {self.goal_state}; a chain stops at its first failure")
        self.subtask += 1
        self.symbolic = self.goal_state
        self._begin(self.chain[self.subtask])
        self._word(TEMPLATES[self.kind][self._chain_rng.integers(len(TEMPLATES[self.kind]))])
        self.steps, self._stable, self.lifted = 0, 0, False
        return self._obs(), self._info(False)

    def read_state(self):
        """What each block rests on, read from the physics as chains.py spells it: "table",
        "basket", a block's colour, or None (held, tilted, fallen off)."""
        pose = {c: self.block_pose(c)[0] for c in COLOURS}
        out = {}
        for c, p in pose.items():
            a = self._block_q[c]
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, self.data.qpos[a + 3:a + 7])
            upright = np.abs(R.reshape(3, 3)[2]).max() > 0.97          # some face within ~14 deg of up
            if np.all(np.abs(p[:2] - self.basket_xy) < BASKET_IN) and p[2] < BASKET_WALL + HALF:
                out[c] = "basket"
            elif not upright:
                out[c] = None
            elif abs(p[2] - HALF) < 0.006:
                out[c] = "table"
            else:
                out[c] = next((b for b, q in pose.items() if b != c and np.linalg.norm(p[:2] - q[:2]) < HALF
                               and abs(p[2] - q[2] - 2 * HALF) < 0.006), None)
        return out

    def clear_height(self):
        """How high a carried block must pass to clear every other block (-inf outside the chain
        world, where the expert's paths stay as they were)."""
        if self.task != "chain":
            return -math.inf
        return max(self.block_pose(c)[0][2] for c in COLOURS if c != self.target) + 2 * HALF + 0.02

    def _place_objects(self, rng):
        """Non-overlapping block centres with random yaw; the basket (pick_place) too."""
        self._spots = spots = []
        if self.task in ("pick_place", "chain"):
            basket = np.array([rng.uniform(0.42, 0.55), rng.uniform(0.22, 0.27)])
            self.model.body_pos[self.model.body("basket").id] = [basket[0], basket[1], 0.0]
            spots.append((basket, BASKET_IN + 0.04))
        self.basket_xy = spots[0][0] if spots else None
        for c in COLOURS:
            a = self._block_q[c]
            if c not in self.active:
                self.data.qpos[a:a + 7] = [*(PARK + [0.1 * list(COLOURS).index(c), 0, 0]), 1, 0, 0, 0]
                continue
            for _ in range(1000):
                xy = np.array([rng.uniform(*BLOCK_X), rng.uniform(*BLOCK_Y)])
                if all(np.linalg.norm(xy - s) > r + 0.07 for s, r in spots):
                    break
            spots.append((xy, 0.03))
            yaw = rng.uniform(-0.6, 0.6)   # within +-34 deg the grasp yaw is unique (a cube repeats every 90)
            self.data.qpos[a:a + 7] = [xy[0], xy[1], HALF, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a}")
        a = np.clip(a, ACTION_LOW, ACTION_HIGH)
        m, d = self.model, self.data
        q = d.qpos[self._arm_q].copy()
        q_des = self._solve_ik(q, a[:3], a[3])
        max_dq = math.pi / self.cfg.control_hz                     # joint speed limit: pi rad/s
        q_des = q + np.clip(q_des - q, -max_dq, max_dq)
        d.ctrl[6:] = FINGER_OPEN * (1.0 - a[4])
        q_prev, n = self._q_cmd, 5                                 # ramp the servo targets in 5 slices
        for i in range(1, n + 1):
            d.ctrl[:6] = q_prev + (q_des - q_prev) * i / n
            mujoco.mj_step(m, d, nstep=self.cfg.substeps // n)
        self._q_cmd = q_des
        self.steps += 1
        self._gripper_cmd = a[4]
        W = mujoco.mjtWarning                                      # MuJoCo resets itself on these: catch them
        bad = (not np.all(np.isfinite(d.qpos))) or any(
            d.warning[w].number > 0 for w in (W.mjWARN_BADQACC, W.mjWARN_BADQVEL, W.mjWARN_BADQPOS))
        if bad:  # never hand garbage to the caller: end the episode and flag it
            info = self._info(False)
            info["physics_error"] = True
            return self._obs(safe=True), 0.0, False, True, info
        ok = self._success_now()
        self._stable = self._stable + 1 if ok else 0
        success = self._stable >= self.cfg.stable_steps
        info = self._info(success)
        truncated = self.steps >= self.cfg.max_steps and not success
        return self._obs(), float(success), success, truncated, info

    # ---------------------------------------------------------------- metrics
    def _touching(self, colour):
        """Which gripper parts touch the block: (any gripper geom, both finger pads)."""
        g = self.data.contact.geom[:self.data.ncon]                               # (ncon, 2) geom ids
        bodies = self._geom_body[g]
        other = np.where(bodies[:, :1] == self._blocks[colour], g[:, 1:], g[:, :1])[:, 0]
        hits = other[(bodies == self._blocks[colour]).any(1)]
        any_ = bool(np.isin(self._geom_body[hits], self._gripper_list).any())
        return any_, all(f in hits for f in self._finger_geoms)

    def _at_rest(self, colour):
        v = self.data.qvel[self._block_v[colour]:self._block_v[colour] + 6]
        return np.linalg.norm(v[:3]) < 0.02 and np.linalg.norm(v[3:]) < 0.5

    def in_basket(self, colour):
        p, _ = self.block_pose(colour)
        inside = np.all(np.abs(p[:2] - self.basket_xy) < BASKET_IN - HALF + 0.006)
        return bool(inside and p[2] < 0.005 + HALF + 0.01)

    def _success_now(self):
        """The paper's real-robot criteria, judged on the settled state after release. In the
        chain world: the whole scene reads as the subtask's effect (chains.apply), every block
        at rest."""
        top = self.target
        touch, pinched = self._touching(top)
        p, _ = self.block_pose(top)
        if pinched and p[2] > (HALF if self.task != "chain" else self._start_z) + 0.03:
            self.lifted = True
        released = self._gripper_cmd < 0.5 and self.gripper_opening() > 0.6 and not touch
        if not (released and self._at_rest(top)):
            return False
        if self.task == "chain":
            return all(self._at_rest(c) for c in COLOURS) and self.read_state() == self.goal_state
        if self.task == "pick_place":
            return self.in_basket(top) and not any(self.in_basket(c) for c in self.active if c != top)
        b, _ = self.block_pose(self.base_block)
        on_top = np.linalg.norm(p[:2] - b[:2]) < HALF and abs(p[2] - b[2] - 2 * HALF) < 0.006
        return bool(on_top and b[2] < HALF + 0.005 and self._at_rest(self.base_block)
                    and not self._touching(self.base_block)[0])

    def place_target(self):
        """Where the target block's centre should end up (xy) and its resting height. In the
        chain world a block goes into the basket from above its walls, so the fingers clear them."""
        if self.task == "chain" and self.kind != "stack":
            return np.array([*self._goal_xy, HALF + (BASKET_WALL + 0.01 if self.kind == "pick_place" else 0.0)])
        if self.task == "pick_place":
            return np.array([*self.basket_xy, 0.005 + HALF])
        b, _ = self.block_pose(self.base_block)
        return np.array([b[0], b[1], b[2] + 2 * HALF])

    def _phase(self):
        """Task phase judged from the true state, so any policy's rollout can be labelled."""
        tcp, _ = self.tcp_pose()
        p, _ = self.block_pose(self.target)
        _, pinched = self._touching(self.target)
        place = self.place_target()
        if (self.lifted or pinched) and np.linalg.norm(p[:2] - place[:2]) < 0.04:
            return "drop"
        if pinched and p[2] > HALF + 0.01:
            return "move"
        if np.linalg.norm(tcp[:2] - p[:2]) < 0.03 and tcp[2] < p[2] + 0.06:
            return "grasp"
        return "approach"

    def _info(self, success):
        score = 1.0 if success else (0.5 if self.lifted else 0.0)
        self.phase = self._phase()
        return {"success": bool(success), "task_score": score, "phase": self.phase, "steps": self.steps,
                "lifted": self.lifted, "physics_error": False, "instruction": self.instruction}

    # ---------------------------------------------------------------- observations
    def render(self, data=None):
        """Both cameras as uint8 (2, H, W, 3) of `data` (default: the episode's); shadows and
        reflections off (they cost ~40x on CPU)."""
        if self._renderer is None:
            s = self.cfg.image_size
            self._renderer = mujoco.Renderer(self.model, s, s)
            for f in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                self._renderer.scene.flags[f] = 0
            ref = weakref.ref(self)          # free the GL context before EGL itself is torn down at exit
            atexit.register(lambda: ref() is not None and ref().close())
        imgs = []
        for cam in ("front", "wrist"):
            self._renderer.update_scene(self.data if data is None else data, camera=cam)
            imgs.append(self._renderer.render())
        imgs = np.stack(imgs)
        if self._front_noise is not None:           # LIBERO-Plus: the wrist camera is never degraded
            imgs[0] = plus.degrade_front(imgs[0], self._front_noise, self._noise_rng)
        return imgs

    def clean_twin(self):
        """The observation of this very physical state without the episode's camera, light,
        background and noise perturbations, and with its instruction in the clean wording it
        was drawn from: the clean twin of a perturbed frame (consistency training, after SODA,
        arXiv 2011.13389). It renders a scratch copy of the state, so the episode, its RNG
        streams and what render() returns next are untouched. Layout and robot init are
        physical and stay."""
        m, look = self.model, self._look
        t = self._twin = copy.copy(self.data)     # the poses render() draws (those from before the last substep)
        front_noise, self._front_noise = self._front_noise, None
        try:
            with plus.visual_defaults(m, self._defaults, look, self._table):
                # the camera's target is a bare child of the world: its pose is its body_pos
                t.xipos[look] += m.body_pos[look] - t.xpos[look]
                t.xpos[look] = m.body_pos[look]
                mujoco.mj_camlight(m, t)
                size = self.cfg.image_size
                imgs = self.render(t) if self.render_images else np.zeros((2, size, size, 3), np.uint8)
        finally:
            self._front_noise = front_noise
        return {"images": imgs, "state": self._state(), "instruction": self.canonical_instruction}

    def _obs(self, safe=False):
        """safe=True (after a physics blow-up): blank images and a zero state, never NaNs."""
        s = self.cfg.image_size
        imgs = np.zeros((2, s, s, 3), np.uint8) if safe or not self.render_images else self.render()
        state = np.zeros(self.state_dim, np.float32) if safe else self._state()
        return {"images": imgs, "state": state, "instruction": self.instruction}

    def _state(self):
        tcp, yaw = self.tcp_pose()
        return np.concatenate([tcp, [yaw, self.gripper_opening()], self.data.qpos[self._arm_q]]).astype(np.float32)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class ScriptedExpert:
    """Waypoints on the true object state: approach -> grasp -> move -> drop.

    Closed-loop: if the block slips out before the drop it starts over. With `noise`
    > 0 the executed action is perturbed (DART-style diverse demos) while
    `clean_action` keeps the label to imitate."""

    def __init__(self, env, noise=0.0, seed=0):
        self.env, self.noise = env, noise
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self):
        self.phase, self.timer, self.cmd, self.drift = "approach", 0, None, np.zeros(4)
        self.speed = self.rng.uniform(0.035, 0.05)      # metres per 0.1 s step
        self.hover = self.rng.uniform(0.08, 0.12)

    def _toward(self, goal, yaw, grip):
        delta = goal - self.cmd[:3]
        n = np.linalg.norm(delta)
        self.cmd[:3] += delta * min(1.0, self.speed / max(n, 1e-9))
        self.cmd[3] += np.clip(yaw - self.cmd[3], -0.15, 0.15)
        self.cmd[4], self.goal = grip, goal
        tcp, _ = self.env.tcp_pose()                    # wait for the arm's position, not just the command;
        # not for its yaw: a 5 cm cube fits the 8 cm opening up to 45 deg off, and with the yaw
        # drift below the demos must show closing on a block the gripper is not square to.
        return (np.linalg.norm(goal - self.cmd[:3]) < 1e-3 and abs(yaw - self.cmd[3]) < 1e-3
                and np.linalg.norm(goal - tcp) < 0.008)

    def act(self, obs):
        env = self.env
        if self.cmd is None or env.steps == 0:
            if env.steps == 0:
                self.reset()
            tcp, yaw = env.tcp_pose()
            self.cmd = np.array([*tcp, yaw, 0.0])
        p, byaw = env.block_pose(env.target)
        byaw = self.cmd[3] + (byaw - self.cmd[3] + math.pi / 4) % (math.pi / 2) - math.pi / 4  # nearest grasp yaw
        place = env.place_target()
        _, pinched = env._touching(env.target)
        lost = not pinched and p[2] < HALF + 0.005 and np.linalg.norm(p[:2] - place[:2]) > 0.02
        if self.phase in ("move", "drop") and lost and not (env.task == "chain" and self.phase == "drop"):
            self.phase, self.timer = "approach", 0        # dropped it on the way: start over
        if self.phase == "approach":
            above, high = p + [0, 0, self.hover], env.clear_height()     # high: -inf but in the chain world
            if high > above[2] and np.linalg.norm(self.cmd[:2] - p[:2]) > 0.01:
                # over the towers: rise first, then across, then down
                self._toward(np.array([*(self.cmd[:2] if self.cmd[2] < high - 0.01 else p[:2]), high]), byaw, 0.0)
            elif self._toward(above, byaw, 0.0):
                self.phase = "grasp"
        elif self.phase == "grasp":
            if self.timer == 0 and self._toward(p + [0, 0, -0.005], byaw, 0.0):
                self.timer = 1
            elif self.timer > 0:
                self._toward(self.cmd[:3].copy(), self.cmd[3], 1.0)
                self.timer += 1
                if self.timer > 4:
                    tcp, _ = env.tcp_pose()
                    self.phase, self.timer, self.offset, self.lifting = "move", 0, tcp - p, True
        elif self.phase == "move":
            lift = max(place[2], env.clear_height()) + self.hover
            goal = np.array([place[0], place[1], lift])
            goal += self.offset                             # carry the grasp offset: place the block, not the TCP
            self.lifting = self.cmd[2] < lift - 0.03
            if self.lifting:
                goal[:2] = self.cmd[:2]                    # lift first, then translate
            if self._toward(goal, self.cmd[3], 1.0):
                self.phase, self.wait = "drop", 0
        elif self.phase == "drop":
            self.wait += 1                                  # a block in the way must not stall the drop
            if self.timer == 0 and (self._toward(place + [0, 0, 0.006] + self.offset, self.cmd[3], 1.0)
                                    or self.wait > 15):
                self.timer = 1
            elif self.timer > 0:
                up = self.cmd[:3] + [0, 0, 0.1] if self.timer > 3 else self.cmd[:3].copy()
                self._toward(up, self.cmd[3], 0.0)
                self.timer += 1
        self.clean_action = np.clip(self.cmd, ACTION_LOW, ACTION_HIGH)
        act = self.clean_action.copy()
        if self.noise > 0:
            # DART (arXiv 1703.09327): execute a perturbed action, label the clean one. Besides
            # white noise, a drift resampled every second pushes the arm off its path while it is
            # still > 3 cm from the phase goal, so the demos show how to recover from misalignment.
            # The drift turns the gripper too, through the descent and the close: policies that
            # never saw a yawed-off approach sat beside the block and never closed.
            if env.steps % 10 == 0:
                self.drift = self.rng.normal(0, 4 * self.noise, 4) * [1, 1, 1, 12.5]
            far = self.phase in ("approach", "move") and np.linalg.norm(self.goal - self.cmd[:3]) > 0.03
            if env.task == "chain" and self.phase == "move" and self.lifting:
                far = False                                 # a drift while lifting drags the tower below along
            act[:3] += self.drift[:3] * far
            act[3] += self.drift[3] * (far or self.phase in ("approach", "grasp"))
            act[:4] += self.rng.normal(0, self.noise, 4) * [1, 1, 1, 3]
        return np.clip(act, ACTION_LOW, ACTION_HIGH)


def run_episode(env, policy, seed):
    """Roll one episode (seed None: go on from the current state, e.g. a chain's next subtask);
    returns the final info."""
    obs, info = env.reset(seed=seed) if seed is not None else (env._obs(), env._info(False))
    for _ in range(env.cfg.max_steps):
        obs, _, term, trunc, info = env.step(policy(obs))
        if term or trunc:
            break
    return info


def run_chain(env, act, seed):
    """Roll one chain of the chain world: its subtasks one after the other in one scene until
    the first failure. act(obs) -> action (e.g. ScriptedExpert(env).act, which restarts itself
    at every subtask). Returns [(kind, info)] for the subtasks tried."""
    env.reset(seed=seed)
    out = []
    for i in range(len(env.chain)):
        info = run_episode(env, act, None)
        out.append((env.kind, info))
        if not info["success"] or i + 1 == len(env.chain):
            return out
        env.next_subtask()


if __name__ == "__main__":
    import time
    from PIL import Image
    os.makedirs("out", exist_ok=True)
    frames = []
    for task in TASKS:
        env = UR7eEnv(task)
        expert = ScriptedExpert(env)
        t0 = time.time()
        info = run_episode(env, expert.act, seed=0)
        dt = time.time() - t0
        print(f"{task:10s} '{env.instruction}': success={info['success']} steps={info['steps']} "
              f"({info['steps'] / dt:.0f} env steps/s with two {env.cfg.image_size}px cameras)")
        env.reset(seed=0)
        frames.append(np.concatenate(list(env.render()), axis=1))                 # (H, 2W, 3)
        env.close()
    env = UR7eEnv("chain")
    done = run_chain(env, ScriptedExpert(env).act, seed=0)
    print(f"chain world: the expert finished {sum(i['success'] for _, i in done)} of {len(env.chain)} subtasks "
          f"in one scene: " + "; ".join(f"{k} {'ok' if i['success'] else 'failed'}" for k, i in done)
          + f"; the scene now {env.read_state()}")
    env.close()
    Image.fromarray(np.concatenate(frames, axis=0)).resize((512, 512), Image.NEAREST).save("out/sim_cameras.png")
    print("obs: images (2, 64, 64, 3) uint8, state (11,) float32; wrote out/sim_cameras.png (rows: tasks; front | wrist)")
