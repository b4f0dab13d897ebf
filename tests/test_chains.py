"""The chain world: its symbolic model (world/tasks.py) and the sim's scene, predicates and expert."""
import json
import os
import sys

import numpy as np
import pytest

import sim_ur7e as S
from world import scene, tasks
from world.scripted import run_expert


def test_preconditions_and_effects():
    s = {"red": "table", "green": "red", "blue": "green", "yellow": "basket"}
    assert not tasks.allowed(s, ("pick_place", "red", None))           # green sits on it
    assert not tasks.allowed(s, ("stack", "yellow", "blue"))           # in the basket: out of play
    assert not tasks.allowed(s, ("stack", "blue", "green"))            # already there
    assert tasks.allowed(s, ("unstack", "blue", "green")) and not tasks.allowed(s, ("unstack", "blue", "red"))
    assert tasks.allowed({**s, "blue": "table"}, ("stack", "blue", "green"))   # green clear, on one block
    t = {"red": "table", "green": "red", "blue": "table", "yellow": "table"}
    assert tasks.allowed(t, ("stack", "blue", "green"))                # a third block on a two-block tower
    assert not tasks.allowed(tasks.apply(t, ("stack", "blue", "green")), ("stack", "yellow", "blue"))  # no fourth
    assert not tasks.allowed(t, ("unstack", "blue", "table"))          # on the table already
    assert tasks.apply(t, ("pick_place", "green", None))["green"] == "basket"
    with pytest.raises(ValueError, match="not allowed"):
        tasks.apply(t, ("pick_place", "red", None))


def test_a_failed_subtask_is_told_apart_by_what_the_scene_became():
    start = {"red": "table", "green": "table", "blue": "table", "yellow": "basket"}
    sub = ("stack", "red", "green")
    goal = tasks.apply(start, sub)
    why = lambda **end: tasks.failure(start, goal, {**start, **end}, sub)
    assert why() == "nothing moved"
    assert why(blue="green") == "another block moved"                 # the instruction's other block
    assert why(red="basket") == "named block elsewhere"                # heading to the basket instead
    assert why(red="blue") == "named block elsewhere"                  # onto the wrong base
    assert why(red=None) == "named block held or fallen"
    assert why(red="green") == "at its goal, not settled"              # there, but the judge said no
    assert set(tasks.FAILURES) == {why(), why(blue="green"), why(red="basket"), why(red=None), why(red="green")}


def test_sampled_chains_follow_the_rules():
    rng = np.random.default_rng(0)
    for _ in range(200):
        state = tasks.initial_state(rng)
        chain = tasks.sample_chain(rng, state)
        assert len(chain) == 5 and len(set(chain)) == 5
        assert all(a[0] != b[0] for a, b in zip(chain, chain[1:]))
        for sub in chain:
            state = tasks.apply(state, sub)                              # raises if one is not allowed
            assert all(tasks.level(state, x) <= tasks.MAX_HEIGHT for x in state)


def test_chain_world_scene_and_subtasks():
    env = S.UR7eEnv("chain", render=False)
    for seed in range(4):
        obs, info = env.reset(seed=seed)
        assert env.read_state() == env.symbolic                     # towers built as the model says
        assert obs["instruction"] == env.instruction and env.kind == env.chain[0][0]
        assert set(obs["instruction"].split()) <= set(tasks.instruction_vocabulary("all")) | set(scene.COLOURS)
    with pytest.raises(ValueError, match="not done"):
        env.next_subtask()                                          # the first subtask is still to do
    expert = S.ScriptedExpert(env)
    for _ in range(env.cfg.max_steps):                              # the expert on the first subtask only
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if term or trunc:
            break
    assert info["success"]
    qpos = env.data.qpos.copy()
    obs, info = env.next_subtask()                                  # the scene carries over, counters restart
    assert np.array_equal(env.data.qpos, qpos) and env.steps == 0 and env.kind == env.chain[1][0]
    assert obs["instruction"] == env.instruction != env.chain[0]
    with pytest.raises(ValueError, match="layout"):
        S.UR7eEnv("chain", perturb={"layout": 1.0})
    done = run_expert(env, S.ScriptedExpert(env), seed=3)
    assert len(done) == 5 and all(i["success"] for _, i in done)
    with pytest.raises(IndexError):
        env.next_subtask()
    with pytest.raises(ValueError, match="chain"):
        S.UR7eEnv("chains")


def test_success_needs_the_whole_scene():
    """A subtask is judged on the scene it leaves: the block in place but a tower knocked over fails."""
    env = S.UR7eEnv("chain", render=False)
    seed = next(s for s in range(100) if env.reset(seed=s) and env.chain[0][0] == "stack")
    env.reset(seed=seed)
    _, a, b = env.chain[0]
    hold = np.array([*scene.HOME_TCP, 0.0, 0.0])
    pb = env.block_pose(b)[0]
    qa = env._block_q[a]
    env.data.qpos[qa:qa + 7] = [pb[0], pb[1], pb[2] + 2 * scene.HALF + 0.001, 1, 0, 0, 0]   # a set down on b
    for _ in range(8):
        _, _, term, _, info = env.step(hold)
    assert info["success"] and env.read_state() == env.goal_state
    env.reset(seed=seed)
    other = next(c for c in scene.COLOURS if c not in (a, b) and tasks.on(env.symbolic, c) is None)
    qo = env._block_q[other]
    env.data.qpos[qa:qa + 7] = [pb[0], pb[1], pb[2] + 2 * scene.HALF + 0.001, 1, 0, 0, 0]
    env.data.qpos[qo:qo + 3] = [*env.basket_xy, 0.005 + scene.HALF]        # ... and another block moved away
    infos = [env.step(hold)[-1] for _ in range(8)]
    assert not any(i["success"] for i in infos) and env.read_state()[other] == "basket"


def _chain_rollouts(env, seeds, noise):
    """Per subtask kind: [successes, tries], the expert running each chain until a failure."""
    out = {k: [0, 0] for k in tasks.KINDS}
    for seed in seeds:
        for kind, info in run_expert(env, S.ScriptedExpert(env, noise=noise, seed=seed), seed):
            out[kind][0] += info["success"]
            out[kind][1] += 1
    return out


def test_expert_runs_chains():
    counts = _chain_rollouts(S.UR7eEnv("chain", render=False), range(6), noise=0.005)
    assert sum(n for n, _ in counts.values()) >= 28                # of the 30 subtasks six chains hold


@pytest.mark.slow
def test_scripted_expert_200_seeds_per_subtask():
    """The issue's bar: >= 98% per subtask kind over >= 200 tries each (demo noise on)."""
    env, counts, seed = S.UR7eEnv("chain", render=False), {k: [0, 0] for k in tasks.KINDS}, 0
    while min(t for _, t in counts.values()) < 200:
        for k, (n, t) in _chain_rollouts(env, [seed], noise=0.005).items():
            counts[k][0] += n
            counts[k][1] += t
        seed += 1
    for kind, (n, t) in counts.items():
        assert n >= 0.98 * t, (kind, n, t)


def test_task_all_trains_one_policy_that_runs_chains_and_each_task(tmp_path, capsys):
    """Tiny sizes: demos cut from chains (one episode per finished subtask), a policy whose
    vocabulary has the unstacking words, chains on the test seeds, and both tasks' episodes."""
    import eval as E
    import train as T
    from tests.test_train import TINY
    out, data = tmp_path / "o", tmp_path / "d"
    T.main([a if a != "stack" else "all" for a in TINY] + ["--demos", "6", "--steps", "2", "--setting", "clean",
                                                             "--data", str(data), "--out", str(out)])
    demos = np.load(next(data.glob("demos_all_clean_6_*.npz")))
    assert len(demos["instructions"]) == len(demos["kinds"]) >= 5 and len(set(demos["kinds"])) >= 2
    ckpt = out / "all_cac" / "ckpt.pt"
    E.main(["--checkpoint", str(ckpt), "--chains", "2", "--out", str(out)])
    rec = json.load(open(out / "eval_chains.json"))[0]
    assert rec["chains"] == 2 and len(rec["records"]) == 2 and len(rec["rates"]) == 5
    assert all(1 <= len(r["instructions"]) <= 5 and len(r["steps"]) == len(r["instructions"]) for r in rec["records"])
    assert rec["avg_len"] == pytest.approx(np.mean([r["completed"] for r in rec["records"]]))
    for r in rec["records"]:                  # each chain's stop has a cause, counted under its kind
        assert (r["failure"] in tasks.FAILURES) == (r["completed"] < 5)
    assert sum(n for why in rec["failures"].values() for n in why.values()) == sum(r["completed"] < 5 for r in rec["records"])
    assert "by kind and cause" in capsys.readouterr().out
    row = next(ln for ln in (out / "eval_chains.md").read_text().splitlines() if "all_cac" in ln)
    assert row.rstrip(" |").endswith(f"{rec['avg_len']:.3f}")               # the table's length is the records'
    assert [f"{x:.1%}" for x in rec["rates"]] == row.split(" | ")[2:7]
    E.main(["--checkpoint", str(ckpt), "--episodes", "1", "--out", str(out)])
    rows = json.load(open(out / "eval_clean.json"))
    assert [r["task"] for r in rows] == ["pick_place", "stack"] and all(r["trained_on"] == "all" for r in rows)
    with pytest.raises(SystemExit):
        E.main(["--checkpoint", str(ckpt), "--chains", "2", "--suite", "plus"])
    assert "drop --suite" in capsys.readouterr().err
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
    import chain_losses                     # the diagnosis reads the same run back: frames and losses by kind
    chain_losses.main([str(ckpt), "--data", str(data), "--batches", "2", "--batch-size", "4"])
    rows = [ln.split(" | ") for ln in capsys.readouterr().out.splitlines() if ln.startswith("| ") and " | all | " in ln]
    assert {r[0][2:] for r in rows} == set(demos["kinds"].tolist())
    assert sum(int(r[2].split()[0]) for r in rows) == len(demos["episode"])
    assert all(float(r[5].split()[0]) > 0 for r in rows)                   # an L_act was measured for each kind
    import chain_starts                     # and the later-start split: one chain seed, its five positions
    chain_starts.main([str(ckpt), "--chains", "1", "--out", str(out / "starts.json")])
    starts = json.load(open(out / "starts.json"))["records"]
    assert [r["position"] for r in starts] == [1, 2, 3, 4, 5] and all(r["kind"] in tasks.KINDS for r in starts)
    assert "after the expert's prefix" in capsys.readouterr().out


def test_the_expert_prefix_hands_over_at_subtask_k_with_the_chains_own_words_and_goal():
    """benchmarks/chain_starts.py: the expert does subtasks 1..k-1 and the policy's episode is
    subtask k alone, with the instruction and goal that subtask has in a whole chain."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
    import chain_starts
    env, seen = S.UR7eEnv("chain", render=False), {}

    def note(obs):
        seen.setdefault(env.subtask, (env.instruction, env.goal_state, env.kind))
    run_expert(env, S.ScriptedExpert(env, noise=0.005, seed=500000), seed=500000, each_step=note)
    assert len(seen) == 5
    for k in (1, 3, 5):
        wrapped = chain_starts.ExpertPrefix(env, 500000, k)
        obs, _ = wrapped.reset(seed=123)                  # rollout's seed is not the chain's
        assert wrapped.ready and env.subtask == k - 1 and env.steps == 0
        assert (obs["instruction"], env.goal_state, wrapped.kind) == seen[k - 1]
        assert len(wrapped.chain) == 1 and wrapped.chain[0] == env.chain[k - 1]
