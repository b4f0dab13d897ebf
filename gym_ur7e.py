"""The UR7e tasks as gymnasium environments, so the standard wrappers and vector envs apply.

    import gymnasium, gym_ur7e
    env = gymnasium.make("nanovla/Stack-v0", perturb={"lighting": 1.0}, split="test")
    obs, info = env.reset(seed=1_000_000)          # the same scene as sim_ur7e.UR7eEnv.reset(seed)

Importing this file registers "nanovla/Stack-v0" and "nanovla/PickPlace-v0"; gymnasium.make
also takes "gym_ur7e:nanovla/Stack-v0" and imports it itself. Keyword arguments (perturb,
split, image_size, max_steps) go to sim_ur7e.UR7eEnv; observations, actions, rewards and
info are the sim's own (its docstring lays them out index by index).
"""
import string

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import sim_ur7e
from world import scene


# The sim's state (sim_ur7e docstring): TCP x, y, z (m), TCP yaw, gripper opening, six joint angles.
STATE_BOUNDS = (np.array([-2, -2, -2, -np.pi, 0] + [-2 * np.pi] * 6, np.float32),
                np.array([2, 2, 2, np.pi, 1] + [2 * np.pi] * 6, np.float32))


class UR7eGymEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task="stack", perturb=None, split="test", image_size=64, max_steps=100, render_mode=None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.sim = sim_ur7e.UR7eEnv(task, image_size, perturb, max_steps=max_steps, split=split)
        self.render_mode, s = render_mode, image_size
        self.observation_space = spaces.Dict({
            "images": spaces.Box(0, 255, (2, s, s, 3), np.uint8),                  # (front, wrist)
            "state": spaces.Box(*STATE_BOUNDS, dtype=np.float32),
            "instruction": spaces.Text(max_length=200, charset=string.ascii_lowercase + " ")})
        self.action_space = spaces.Box(scene.ACTION_LOW.astype(np.float32), scene.ACTION_HIGH.astype(np.float32))

    def reset(self, *, seed=None, options=None):
        """seed: the sim's scene seed; without one, the next draw of the env's seeded RNG."""
        super().reset(seed=seed)
        return self.sim.reset(seed=int(self.np_random.integers(2**31)) if seed is None else seed)

    def step(self, action):
        return self.sim.step(action)

    def render(self):
        """Front | wrist camera side by side, uint8 (H, 2W, 3)."""
        return np.concatenate(list(self.sim.render()), axis=1) if self.render_mode == "rgb_array" else None

    def close(self):
        self.sim.close()


for _name, _task in (("Stack", "stack"), ("PickPlace", "pick_place")):
    if f"nanovla/{_name}-v0" not in gym.registry:
        gym.register(f"nanovla/{_name}-v0", entry_point=UR7eGymEnv, kwargs={"task": _task})
