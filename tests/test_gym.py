"""The tasks as gymnasium environments: the API checker, the sim's own seeding, a vector env."""
import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gym_ur7e  # noqa: F401  (registers nanovla/Stack-v0 and nanovla/PickPlace-v0)
import sim_ur7e
from world import scene


@pytest.mark.parametrize("env_id", ["nanovla/Stack-v0", "nanovla/PickPlace-v0"])
def test_registered_tasks_pass_gymnasiums_env_checker(env_id):
    env = gymnasium.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=0)
    assert env.render().shape == (64, 128, 3)
    env.close()


def test_a_seed_gives_the_sims_scene_and_kwargs_reach_the_sim():
    env = gymnasium.make("nanovla/PickPlace-v0", perturb={"lighting": 1.0}, split="test")
    obs, info = env.reset(seed=1_000_003)
    sim = sim_ur7e.UR7eEnv("pick_place", perturb={"lighting": 1.0})
    ref, _ = sim.reset(seed=1_000_003)
    assert np.array_equal(obs["images"], ref["images"]) and obs["instruction"] == ref["instruction"]
    assert env.action_space.contains(np.asarray(scene.ACTION_LOW, np.float32))
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and set(info) >= {"success", "task_score", "phase"}
    with pytest.raises(ValueError, match="unknown perturbation"):
        gymnasium.make("nanovla/Stack-v0", perturb={"gravity": 1.0})
    env.close()
    sim.close()


def test_a_vector_env_steps_both_copies():
    envs = gymnasium.make_vec("nanovla/Stack-v0", num_envs=2, vectorization_mode="sync")
    obs, _ = envs.reset(seed=[5, 6])
    assert obs["images"].shape == (2, 2, 64, 64, 3) and len(obs["instruction"]) == 2
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert reward.shape == (2,) and obs["state"].shape == (2, 11)
    envs.close()
