"""The sim: kinematics, determinism, expert, metrics, perturbations, bad input."""
import inspect
import math
import os
import sys

import mujoco
import numpy as np
import pytest

import sim_ur7e as S
from world import perturbations, scene, tasks
from world.scene import dh_forward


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
        T = dh_forward(q)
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
    info = _settle(env, env.target, [bx + scene.BASKET_IN + 0.005, by, scene.BASKET_WALL + scene.HALF + 0.002])
    assert not info["success"]                                                      # on the rim
    env.reset(seed=5)
    assert not _settle(env, env.target, [bx - scene.BASKET_IN - 0.03, by, scene.HALF])["success"]  # touching, outside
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
    assert _settle(env, env.target, [b[0], b[1], b[2] + 2 * scene.HALF + 0.002])["success"]
    env.reset(seed=7)
    b, _ = env.block_pose(env.base_block)
    assert not _settle(env, env.target, [b[0] + 2 * scene.HALF + 0.01, b[1], scene.HALF])["success"]  # beside it
    env.reset(seed=7)
    b, _ = env.block_pose(env.base_block)
    assert not _settle(env, env.active[2], [b[0], b[1], b[2] + 2 * scene.HALF + 0.002])["success"]  # wrong block
    env.reset(seed=7)
    b, _ = env.block_pose(env.base_block)
    env.data.qpos[env._fingers] = 0.02
    top = [b[0], b[1], b[2] + 2 * scene.HALF + 0.001]
    info = _settle(env, env.target, top, grip=1.0, tcp=top)                         # stacked, still grasped
    assert not info["success"] and env._touching(env.target)[1]


def test_every_perturbation_changes_what_it_claims():
    # Each condition is the clean scene of the same seed plus the perturbation: only what the
    # dimension names may change.
    ref = S.UR7eEnv("pick_place")
    o0, _ = ref.reset(seed=11)
    blocks0 = {c: ref.block_pose(c)[0] for c in ref.active}
    for dim in S.PERTURBATIONS + perturbations.EVAL_ONLY:
        env = S.UR7eEnv("pick_place", perturb={dim: 1.0})
        o, _ = env.reset(seed=11)
        front, wrist = (not np.array_equal(o["images"][k], o0["images"][k]) for k in (0, 1))
        same_state = np.array_equal(o["state"], o0["state"])
        same_blocks = all(np.array_equal(env.block_pose(c)[0], p) for c, p in blocks0.items())
        if dim in ("camera", "noise"):             # the front camera only, LIBERO-Plus's rule
            assert front and not wrist and same_state and same_blocks
        elif dim == "robot_init":
            assert np.abs(o["state"][5:] - o0["state"][5:]).max() > 0.05 and same_blocks
        elif dim == "language":
            assert o["instruction"] in [w.format(a=env.target, b=None, c=c) for w in tasks.plus_wordings("pick_place", "test")
                                        for c in scene.COLOURS]
        elif dim == "paraphrase":
            assert set(o["instruction"].split()) - set(tasks.instruction_vocabulary())
        elif dim in ("lighting", "background"):
            assert abs(o["images"].astype(float).mean() - o0["images"].astype(float).mean()) > 2 and same_state
        elif dim == "layout":
            assert not np.array_equal(env.block_pose(env.target)[0], blocks0[env.target])
        elif dim == "grounding":
            assert env.target != ref.target and env.target in o["instruction"] and same_blocks and same_state
        if dim not in ("language", "paraphrase", "grounding"):
            assert o["instruction"] == o0["instruction"]
        obs, *_ = env.step(np.array([0.45, 0.0, 0.25, 0.0, 0.0]))
        assert np.isfinite(obs["state"]).all()
        env.close()
    ref.close()


def test_a_clean_twin_is_the_same_physical_state_rendered_without_the_visual_perturbations():
    # Visual dimensions leave the clean scene of a seed as it is, so the twin of a perturbed
    # frame must be the clean env's frame exactly, pixel for pixel, after the same actions;
    # layout is physical, so the twin keeps its moved block and distractors.
    act = np.array([0.45, 0.05, 0.2, 0.3, 1.0])
    for task in S.TASKS:
        ref = S.UR7eEnv(task)
        ref.reset(seed=5)
        clean = ref.step(act)[0]
        for dims in ({"camera": 1.0}, {"lighting": 1.0}, {"background": 1.0}, {"noise": 1.0},
                     {"camera": 1.0, "lighting": 1.0, "background": 1.0, "noise": 1.0, "language": 1.0}):
            env = S.UR7eEnv(task, perturb=dims)
            env.reset(seed=5)
            o = env.step(act)[0]
            twin = env.clean_twin()
            assert not np.array_equal(o["images"], clean["images"])
            assert np.array_equal(twin["images"], clean["images"]) and np.array_equal(twin["state"], o["state"])
            assert twin["instruction"] == clean["instruction"]
            assert np.array_equal(env.render(), o["images"]) or "noise" in dims   # the episode's own view is back
            env.close()
        ref.close()
    env = S.UR7eEnv("pick_place", perturb={"layout": 1.0, "lighting": 1.0})
    env.reset(seed=5)
    env.step(act)
    env.clean_twin()
    for k in ("qpos", "qvel", "xpos", "xquat", "geom_xpos"):
        assert np.array_equal(getattr(env._twin, k), getattr(env.data, k)), k             # every physical quantity
    nxt, *_ = env.step(act)
    again = S.UR7eEnv("pick_place", perturb={"layout": 1.0, "lighting": 1.0})
    again.reset(seed=5)
    again.step(act)
    assert np.array_equal(again.step(act)[0]["images"], nxt["images"])                 # the episode is untouched
    env.close(), again.close()


def test_plus_train_and_test_ranges_never_meet():
    rng = np.random.default_rng(0)
    train = np.array([perturbations.plus_draw(rng, "train") for _ in range(2000)])
    test = np.array([perturbations.plus_draw(rng, "test") for _ in range(2000)])
    gap = np.abs(train[:, None] - test[None]).min()
    assert gap >= 2 * perturbations.SLICE_MARGIN / perturbations.SLICES - 1e-9                    # a margin apart, never touching
    assert train.max() > 0.75 and test.max() > 0.9 and test.min() < 0.3     # both cover the whole range
    assert not set(perturbations.TABLE_TEXTURES["train"]) & set(perturbations.TABLE_TEXTURES["test"])
    assert not set(perturbations.LAYOUT_DISTRACTORS["train"]) & set(perturbations.LAYOUT_DISTRACTORS["test"])
    vocab = set(tasks.instruction_vocabulary())
    for task in S.TASKS:
        tr, te = tasks.plus_wordings(task, "train"), tasks.plus_wordings(task, "test")
        assert te and not set(tr) & set(te) and set(tasks.TEMPLATES[task]) <= set(tr)
        for w in tr + te:                        # test wordings: new combinations of known words
            words = w.format(a="red", b="blue", c="green").split()
            assert set(words) <= vocab and len(words) <= 16
        assert not set(perturbations.PARAPHRASES[task]) & set(tr + te)


def test_training_seeds_of_ten_runs_are_disjoint_and_below_the_validation_seeds():
    runs = [set(tasks.training_seeds(s, tasks.MAX_DEMOS)) for s in tasks.TRAIN_SEEDS]
    assert sum(map(len, runs)) == len(set().union(*runs))                       # disjoint
    assert max(max(r) for r in runs) < tasks.VAL_SEED0
    assert tasks.training_seeds(3, 1000) == range(300_000, 301_000)       # seeds 0-4 as before
    for seed, demos in ((10, 5), (-1, 5), (0, 0), (0, tasks.MAX_DEMOS + 1)):
        with pytest.raises(ValueError, match="training seed must be"):
            tasks.training_seeds(seed, demos)


def test_plus_scenes_draw_a_subset_from_the_training_ranges():
    env = S.UR7eEnv("stack", perturb="plus", render=False)
    assert env.cfg.split == "train"
    drawn = []
    for seed in range(40):
        env.reset(seed=seed)
        drawn.append(frozenset(env.perturbed))
    assert len(set(drawn)) > 10
    assert set().union(*drawn) == set(S.PERTURBATIONS)
    env.reset(seed=3)
    again = dict(env.perturbed)
    env.reset(seed=3)
    assert env.perturbed == again


def test_plus_p_sets_how_many_dimensions_a_training_scene_perturbs():
    sizes = {}
    for p in (0.0, 0.1, 0.6, 1.0):
        env = S.UR7eEnv("stack", perturb="plus", render=False, plus_p=p)
        sizes[p] = []
        for seed in range(30):
            env.reset(seed=seed)
            sizes[p].append(len(env.perturbed))
    assert set(sizes[0.0]) == {0} and set(sizes[1.0]) == {len(S.PERTURBATIONS)}
    assert sum(sizes[0.1]) < sum(sizes[0.6])
    with pytest.raises(ValueError, match="plus_p"):
        S.UR7eEnv("stack", perturb="plus", render=False, plus_p=1.5)


@pytest.mark.parametrize("dim", ["robot_init", "layout", "grounding"])
def test_scripted_expert_succeeds_under_the_perturbations_that_move_things(dim):
    # Camera, light, background, noise and language change only what the policy sees; the
    # expert reads the true state (the 100-episode figures per dimension: benchmarks/bench_sim.py).
    for task in S.TASKS:
        env = S.UR7eEnv(task, perturb={dim: 1.0}, render=False)
        wins = sum(_rollout(env, seed, noise=0.005)[1]["success"] for seed in range(2000, 2008))
        assert wins >= 7, (task, dim)


def test_bad_input_is_a_clear_error(stack_env):
    with pytest.raises(ValueError, match="pick_place"):
        S.UR7eEnv("juggle")
    with pytest.raises(ValueError, match="camera"):
        S.UR7eEnv("stack", perturb={"earthquake": 0.5})
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        S.UR7eEnv("stack", perturb={"noise": 2.0})
    with pytest.raises(ValueError, match="split"):
        S.UR7eEnv("stack", perturb={"noise": 1.0}, split="validation")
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


def test_the_demo_cache_key_reads_every_project_file_the_world_is_made_of():
    """An edit to the scene, the expert or anything else the sim imports from the project must
    change the demos' cache key, so that no run trains on demos an older sim made."""
    import demos
    root = os.path.dirname(os.path.abspath(S.__file__))

    def project_modules(mod, seen):
        for v in vars(mod).values():
            m = v if inspect.ismodule(v) else sys.modules.get(getattr(v, "__module__", None) or "")
            f = getattr(m, "__file__", None)
            inside = os.path.abspath(f).startswith(root + os.sep) if f else False        # the root or world/
            if inside and not os.path.abspath(f).startswith(os.path.join(root, "tests")) and m not in seen:
                seen.add(m)
                project_modules(m, seen)
        return seen

    made_of = project_modules(S, {S})
    assert {m.__name__ for m in made_of} >= {"sim_ur7e", "world.scene", "world.scripted", "world.tasks", "world.perturbations"}
    missing = made_of - set(demos.SIM_MODULES)
    assert not missing, f"demos.SIM_MODULES does not hash {sorted(m.__name__ for m in missing)}"
