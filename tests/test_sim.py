"""The sim: kinematics, determinism, expert, metrics, perturbations, bad input."""
import math

import mujoco
import numpy as np
import pytest

import sim_ur7e as S


@pytest.fixture(scope="module")
def stack_env():
    env = S.UR7eEnv("stack")
    yield env
    env.close()


@pytest.fixture(scope="module")
def pp_env():
    env = S.UR7eEnv("pick_place")
    yield env
    env.close()


def test_fk_matches_ur_dh_table(stack_env):
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(50):
        q = rng.uniform(-math.pi, math.pi, 6)
        p, R = stack_env.flange_in_base(q)
        T = S.dh_forward(q)
        worst = max(worst, np.abs(p - T[:3, 3]).max())
        assert np.abs(R - T[:3, :3]).max() < 1e-6
    assert worst < 1e-3


def _rollout(env, seed, noise=0.0):
    ex = S.ScriptedExpert(env, noise=noise, seed=seed)
    obs, info = env.reset(seed=seed)
    states, phases = [obs["state"]], []
    for _ in range(env.cfg.max_steps):
        obs, _, term, trunc, info = env.step(ex.act(obs))
        states.append(obs["state"])
        phases.append(info["phase"])
        if term or trunc:
            break
    return np.array(states), info, phases, obs


def test_same_seed_same_scene_and_trajectory():
    a, b = S.UR7eEnv("stack", render=False), S.UR7eEnv("stack", render=False)
    sa, ia, _, oa = _rollout(a, 3, noise=0.01)
    sb, ib, _, ob = _rollout(b, 3, noise=0.01)
    assert np.array_equal(sa, sb) and oa["instruction"] == ob["instruction"]
    sc, _, _, _ = _rollout(a, 4, noise=0.01)
    assert sc.shape != sa.shape or not np.allclose(sc, sa)


@pytest.mark.parametrize("task", S.TASKS)
def test_scripted_expert_succeeds(task):
    env = S.UR7eEnv(task, render=False)
    results = [_rollout(env, seed, noise=0.005)[1] for seed in range(1000, 1012)]
    assert sum(r["success"] for r in results) >= 11
    assert all(r["task_score"] == 1.0 for r in results if r["success"])
    phases = _rollout(env, 1000)[2]
    assert set(phases) == {"approach", "grasp", "move", "drop"}


def _settle(env, colour, pos, grip=0.0, tcp=None, steps=12):
    """Teleport `colour` to pos, park the gripper (open) above, let physics settle."""
    a = env._block_q[colour]
    env.data.qpos[a:a + 7] = [*pos, 1, 0, 0, 0]
    env.data.qvel[env._block_v[colour]:env._block_v[colour] + 6] = 0
    tcp = np.array([0.45, 0.0, 0.3]) if tcp is None else np.asarray(tcp)
    q = env._solve_ik(env.data.qpos[env._arm_q].copy(), tcp, 0.0, iters=100)
    env.data.qpos[env._arm_q], env._q_cmd = q, q
    env.data.ctrl[:6] = q
    mujoco.mj_forward(env.model, env.data)
    info = None
    for _ in range(steps):
        _, _, term, _, info = env.step(np.array([*tcp, 0.0, grip]))
        if term:
            break
    return info


def test_pick_place_metric_edge_cases(pp_env):
    env = pp_env
    env.reset(seed=5)
    bx, by = env.basket_xy
    assert _settle(env, env.target, [bx, by, 0.03])["success"]                     # control: placed
    env.reset(seed=5)
    info = _settle(env, env.target, [bx + S.BASKET_IN + 0.005, by, S.BASKET_WALL + S.HALF + 0.002])
    assert not info["success"]                                                      # on the rim
    env.reset(seed=5)
    assert not _settle(env, env.target, [bx - S.BASKET_IN - 0.03, by, S.HALF])["success"]  # touching, outside
    env.reset(seed=5)
    wrong = env.active[1]
    assert not _settle(env, wrong, [bx, by, 0.03])["success"]                       # wrong block placed
    env.reset(seed=5)
    env.data.qpos[env._fingers] = 0.02                                              # held in the air over it
    info = _settle(env, env.target, [bx, by, 0.12], grip=1.0, tcp=[bx, by, 0.12])
    assert not info["success"] and env._touching(env.target)[1] and info["task_score"] == 0.5


def test_stack_metric_edge_cases(stack_env):
    env = stack_env
    env.reset(seed=7)
    b, _ = env.block_pose(env.base_block)
    assert _settle(env, env.target, [b[0], b[1], b[2] + 2 * S.HALF + 0.002])["success"]
    env.reset(seed=7)
    b, _ = env.block_pose(env.base_block)
    assert not _settle(env, env.target, [b[0] + 2 * S.HALF + 0.01, b[1], S.HALF])["success"]  # beside it
    env.reset(seed=7)
    b, _ = env.block_pose(env.base_block)
    assert not _settle(env, env.active[2], [b[0], b[1], b[2] + 2 * S.HALF + 0.002])["success"]  # wrong block
    env.reset(seed=7)
    b, _ = env.block_pose(env.base_block)
    env.data.qpos[env._fingers] = 0.02
    top = [b[0], b[1], b[2] + 2 * S.HALF + 0.001]
    info = _settle(env, env.target, top, grip=1.0, tcp=top)                         # stacked, still grasped
    assert not info["success"] and env._touching(env.target)[1]


def test_every_perturbation_changes_what_it_claims():
    ref = S.UR7eEnv("pick_place")
    o0, _ = ref.reset(seed=11)
    for dim in S.PERTURBATIONS:
        env = S.UR7eEnv("pick_place", perturb={dim: 1.0})
        o, _ = env.reset(seed=11)
        front_changed = not np.array_equal(o["images"][0], o0["images"][0])
        if dim == "camera":
            assert front_changed and np.array_equal(o["images"][1], o0["images"][1])
        elif dim == "robot_init":
            assert np.abs(o["state"][5:] - ref.home_q).max() > np.abs(o0["state"][5:] - ref.home_q).max()
        elif dim == "language":
            assert o["instruction"] not in [t.format(a=ref.target, b=None) for t in S.TEMPLATES["pick_place"]]
            assert ref.target in o["instruction"]
        elif dim in ("lighting", "background"):
            assert abs(o["images"].astype(float).mean() - o0["images"].astype(float).mean()) > 2
        elif dim == "noise":
            assert front_changed and np.array_equal(o["state"], o0["state"])
        elif dim == "layout":
            assert len(env.active) == 4
        obs, *_ = env.step(np.array([0.45, 0.0, 0.25, 0.0, 0.0]))
        assert np.isfinite(obs["state"]).all()
        env.close()
    ref.close()


def test_bad_input_is_a_clear_error(stack_env):
    with pytest.raises(ValueError, match="pick_place"):
        S.UR7eEnv("juggle")
    with pytest.raises(ValueError, match="camera"):
        S.UR7eEnv("stack", perturb={"earthquake": 0.5})
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        S.UR7eEnv("stack", perturb={"noise": 2.0})
    stack_env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        stack_env.step(np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        stack_env.step(np.array([0.4, 0.0, np.nan, 0.0, 0.0]))
    obs, *_ = stack_env.step(np.array([9.0, -9.0, 9.0, 9.0, 9.0]))                 # clipped, documented
    assert np.isfinite(obs["state"]).all()


def test_physics_blowup_truncates_with_a_flag():
    env = S.UR7eEnv("stack", render=False)
    env.reset(seed=0)
    env.data.qvel[env._block_v[env.target]:env._block_v[env.target] + 3] = 1e30
    obs, _, term, trunc, info = env.step(np.array([0.45, 0.0, 0.25, 0.0, 0.0]))
    assert trunc and not term and info["physics_error"] and np.isfinite(obs["state"]).all()


@pytest.mark.slow
@pytest.mark.parametrize("task", S.TASKS)
def test_scripted_expert_200_seeds(task):
    env = S.UR7eEnv(task, render=False)
    wins = sum(_rollout(env, seed, noise=0.005)[1]["success"] for seed in range(200))
    assert wins >= 196
