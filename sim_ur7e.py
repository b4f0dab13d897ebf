"""A self-contained MuJoCo UR7e tabletop world: pick-and-place and block stacking.

Everything is built from primitive geoms (world/scene.py: no meshes, no downloads). The arm
is an exact UR7e kinematic chain (UR7e = UR5e kinematics, 7.5 kg payload); a two-finger
parallel gripper sits on the tool flange; two cameras (front, wrist). This file is the world
itself: resets and the scenes they build, physics steps, renders and success. Its parts are in
world/: the scene, the scripted expert (world/scripted.py), the tasks with the chain world's
symbolic model (world/tasks.py) and the perturbations (world/perturbations.py). The public API
is what this file exports: UR7eEnv, ScriptedExpert, PERTURBATIONS and TASKS.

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
subtasks (world/tasks.py) done one after the other in one scene; next_subtask() moves on without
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

from world import perturbations as P  # noqa: E402
from world import tasks as T  # noqa: E402
from world.perturbations import PERTURBATIONS, PLUS_P, PLUS_RANGES  # noqa: E402
from world.scene import (ACTION_HIGH, ACTION_LOW, ARM_JOINTS, BASKET_IN, BASKET_WALL, BLOCK_X, BLOCK_Y,  # noqa: E402
                         COLOURS, FINGER_OPEN, HALF, HOME_TCP, PARK, build_xml, flange_in_base, solve_ik)
from world.scripted import ScriptedExpert, run_expert  # noqa: E402
from world.tasks import TASKS, TEMPLATES, WORLDS  # noqa: E402

__all__ = ["UR7eEnv", "ScriptedExpert", "PERTURBATIONS", "TASKS"]     # the world's public API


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
        perturb = P.checked(perturb, split, plus_p)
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
        self._distractor_q = {n: m.joint(m.body(n).jntadr[0]).qposadr[0] for n in P.DISTRACTORS}
        self._look, self._table = m.body("look_at").id, m.geom("table").id
        self._defaults = P.model_defaults(m)            # what the visual perturbations edit
        self._renderer, self._front_noise, self._twin = None, None, None
        self.home_q = self._solve_ik(np.array([0.0, -1.2, 1.9, -2.27, -1.57, 0.0]), HOME_TCP, 0.0, iters=200)

    # ---------------------------------------------------------------- kinematics
    def _solve_ik(self, q, pos, yaw, iters=8):
        """Joint angles that put the TCP at pos, yaw and pointing down (world.scene.solve_ik)."""
        return solve_ik(self.model, self._ik, self._arm_q, self._arm_v, self._tcp, q, pos, yaw, iters)

    def flange_in_base(self, q):
        """The tool flange pose in the `base` frame for arm joints q (world.scene.flange_in_base)."""
        return flange_in_base(self.model, self._ik, self._arm_q, q)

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
        p = P.plus_training_draw(prng, self.cfg.plus_p) if self.cfg.perturb == "plus" else self.cfg.perturb
        self.perturbed = dict(p)                    # this episode's dimensions and severities
        P.restore_defaults(m, self._defaults)
        mujoco.mj_resetData(m, d)
        colours = list(rng.permutation(list(COLOURS)))
        self.active = colours[:3]
        self.target = self.active[0]
        self.base_block = self.active[1] if self.task == "stack" else None
        self.kind, self.chain, self.subtask = self.task, None, 0
        if self.task == "chain":
            p.pop("layout", None)                   # layout moves the named block: no sense in a chain
            self.perturbed.pop("layout", None)
            self._build_chain(rng)
        else:
            self._place_objects(rng)
        q0 = self.home_q + rng.uniform(-1, 1, 6) * 0.03
        wording = TEMPLATES[self.kind][rng.integers(len(TEMPLATES[self.kind]))]
        self._noise_rng = np.random.default_rng(rng.integers(2**32))
        split = self.cfg.split
        if p.get("layout", 0) > 0:
            self._perturb_layout(prng, p["layout"], colours[3])
        if p.get("robot_init", 0) > 0:
            q0 = q0 + P.plus_draw(prng, split, p["robot_init"]) * PLUS_RANGES["robot_init"] * P.random_unit(prng, 6)
        d.qpos[self._arm_q] = q0
        d.qpos[self._fingers] = FINGER_OPEN
        d.ctrl[:6], d.ctrl[6:] = q0, FINGER_OPEN
        self._front_noise = P.perturb_visuals(m, prng, split, p, self._look, self._table)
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
        wording = P.perturb_wording(self._prng, self.kind, self.cfg.split, self.perturbed, wording,
                                       TEMPLATES[self.kind])
        other = [c for c in self.active if c not in (self.target, self.base_block)]
        self.instruction = wording.format(a=self.target, b=self.base_block, c=other[0])
        self.canonical_instruction = canonical.format(a=self.target, b=self.base_block, c=other[0])
        self.slots = {"a": self.target, "b": self.base_block, "c": other[0]}     # what the wording's {a} {b} {c} name

    # ---------------------------------------------------------------- the chain world (task="chain": world/tasks.py)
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
        """What each block rests on (world.tasks.rests_on); upright: some face within ~14 deg of up."""
        poses, upright = {}, {}
        for c in COLOURS:
            R, a = np.zeros(9), self._block_q[c]
            mujoco.mju_quat2Mat(R, self.data.qpos[a + 3:a + 7])
            poses[c], upright[c] = self.block_pose(c)[0], np.abs(R.reshape(3, 3)[2]).max() > 0.97
        return T.rests_on(poses, upright, self.basket_xy)

    def _build_chain(self, rng):
        """The symbolic start (world.tasks.initial_state) built as towers; its chain, the first subtask set."""
        start = T.initial_state(rng)
        self.active = [c for c in COLOURS if start[c] == "table"]     # _place_objects spreads these
        self._place_objects(rng)
        self.active = list(COLOURS)
        for c, below in start.items():
            if below != "table":                  # a tower: on its base, nudged, turned a little
                a, b = self._block_q[c], self._block_q[below]
                xy = self.data.qpos[b:b + 2] + rng.uniform(-0.004, 0.004, 2)
                yaw = rng.uniform(-0.3, 0.3)
                self.data.qpos[a:a + 7] = [*xy, 3 * HALF, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
        self.symbolic, self._chain_rng = start, np.random.default_rng(rng.integers(2**32))
        self.chain = T.sample_chain(rng, start)
        self._begin(self.chain[0])

    def _begin(self, sub):
        """Subtask sub = (kind, a, b) to do now: its goal state and where its block goes (wording after)."""
        self.kind, self.target, self.base_block = sub
        self.goal_state = T.apply(self.symbolic, sub)
        self._start_z = self.block_pose(self.target)[0][2]
        others = [self.block_pose(c)[0][:2] for c in COLOURS if c != self.target]
        self._goal_xy = T.goal_xy(self.kind, self._chain_rng, others, self.basket_xy)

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

    def _perturb_layout(self, rng, severity, spare):
        """The layout dimension (world.perturbations.layout_plan); the spare block is the fourth colour."""
        qpos, a = self.data.qpos, self._block_q[self.target]
        self._spots, xy, placed = P.layout_plan(rng, self.cfg.split, severity, (BLOCK_X, BLOCK_Y), self._spots,
                                                qpos[a:a + 2])
        if xy is not None:
            qpos[a:a + 2] = xy
        for name, xy, yaw in placed:
            if name == "spare_block":
                self.active.append(spare)
                a, z = self._block_q[spare], HALF
            else:
                a, z = self._distractor_q[name], P.DISTRACTORS[name][1]
            qpos[a:a + 7] = [xy[0], xy[1], z, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]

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
        chain world: the whole scene reads as the subtask's effect (world.tasks.apply), every block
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
            imgs[0] = P.degrade_front(imgs[0], self._front_noise, self._noise_rng)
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
            with P.visual_defaults(m, self._defaults, look, self._table):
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



if __name__ == "__main__":
    import time
    from PIL import Image
    os.makedirs("out", exist_ok=True)
    frames = []
    for task in WORLDS:
        env, t0 = UR7eEnv(task), time.time()
        tried = run_expert(env, ScriptedExpert(env), seed=0)
        steps = sum(i["steps"] for _, i in tried)
        print(f"{task:10s} the expert: " + "; ".join(f"{k} {'ok' if i['success'] else 'failed'}" for k, i in tried)
              + f" ({steps / (time.time() - t0):.0f} env steps/s with two {env.cfg.image_size}px cameras)")
        env.reset(seed=0)
        frames.append(np.concatenate(list(env.render()), axis=1))                 # (H, 2W, 3)
        env.close()
    Image.fromarray(np.concatenate(frames, axis=0)).resize((512, 768), Image.NEAREST).save("out/sim_cameras.png")
    print("obs: images (2, 64, 64, 3) uint8, state (11,) float32; wrote out/sim_cameras.png (rows: worlds; front | wrist)")
