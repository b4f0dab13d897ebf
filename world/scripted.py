"""The scripted expert that makes the demonstrations, and its episode loop (run_expert). The
expert is part of the world's public API: `from sim_ur7e import ScriptedExpert`.

The expert reads the true state through the environment's accessors (block_pose, tcp_pose,
place_target, clear_height) and plans waypoints: approach -> grasp -> move -> drop. The four
phase names are what `info["phase"]` reports and what eval.py profiles the gate by. Actions
follow sim_ur7e.py's layout: TCP target x, y, z, yaw and the gripper command (0 open, 1 closed).

    python sim_ur7e.py        # the expert on one episode of each task and on one chain
"""
import math

import numpy as np

from world.scene import ACTION_HIGH, ACTION_LOW, HALF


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


def run_expert(env, expert, seed, each_step=None):
    """The scripted expert's episode loop: the scene of `seed`, and in the chain world its
    subtasks one after the other in that scene until the first failure (the expert restarts
    itself at every subtask). each_step(obs), if given, is called once the expert has chosen its
    action for obs and before the world steps (demos.py records the frames there).
    Returns [(subtask kind, final info)] for the subtasks tried."""
    obs, _ = env.reset(seed=seed)
    tried = []
    while True:
        for _ in range(env.cfg.max_steps):
            act = expert.act(obs)
            if each_step is not None:
                each_step(obs)
            obs, _, term, trunc, info = env.step(act)
            if term or trunc:
                break
        tried.append((env.kind, info))
        if not info["success"] or env.chain is None or len(tried) == len(env.chain):
            return tried
        obs, _ = env.next_subtask()
