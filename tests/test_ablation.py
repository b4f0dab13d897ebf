"""The ablation script (paired statistics on known data, one tiny run end to end) and the gate figure."""
import json
import os
import subprocess
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import ablation as A  # noqa: E402
import paired as P  # noqa: E402
import failure_phases  # noqa: E402
import gate_figure  # noqa: E402

TINY_TRAIN = ("--demos 2 --oat-steps 5 --batch-size 4 --width 32 --layers 1 --steps 2")


def _records(variant, p, seeds=3, n=40, rng=None, lifted=0.0, kind="plus"):
    rng = rng or np.random.default_rng(0)
    out = []
    for s in range(seeds):
        for cond in A.SUITE:
            ok = rng.random(n) < p
            out.append({"run": f"stack/{variant}/{kind}/s{s}", "task": "stack", "variant": variant, "kind": kind,
                        "seed": s, "condition": cond, "episodes": n, "successes": int(ok.sum()),
                        "outcomes": [{"seed": 10**6 + i, "success": bool(o), "task_score": 1.0 if o else lifted}
                                     for i, o in enumerate(ok)]})
    return out


def test_paired_difference_finds_a_real_gap_and_not_a_fake_one():
    assert P.paired_difference({0: np.ones(20), 1: np.ones(20)}, {0: np.zeros(20), 1: np.zeros(20)})[:3] == (1, 1, 1)
    rng = np.random.default_rng(1)
    same = {s: (rng.random(100) < 0.7).astype(float) for s in range(3)}
    other = {s: (rng.random(100) < 0.7).astype(float) for s in range(3)}
    mean, lo, hi, n = P.paired_difference(same, other)
    assert lo < 0 < hi and n == 3                              # same rate: the interval straddles zero
    report = A.analyse(_records("cac", 0.95) + _records("baseline", 0.5))
    assert "| stack | baseline | plus | Avg. | 3 |" in report and "cac better" in report
    per_dim = next(ln for ln in report.splitlines() if ln.startswith("| stack | baseline | plus | 3 |") and "[" in ln)
    assert per_dim.count("**+") == len(A.DIMENSIONS)         # 95% vs 50%: every dimension's interval misses 0


def test_setting_effects_find_what_the_summary_path_hides():
    rng = np.random.default_rng(2)
    records = (_records("cac", 0.9, rng=rng) + _records("cac", 0.5, rng=rng, kind="pure")
               + _records("baseline", 0.6, rng=rng) + _records("baseline", 0.6, rng=rng, kind="pure"))
    rows = {ln.split(" | ")[1] + " " + ln.split(" | ")[2]: ln for ln in A.analyse(records).splitlines()
            if ln.count(" | ") == 5 and " - plus" in ln}

    def interval(label):
        lo, hi = rows[label].split("[")[1].split("]")[0].split(", ")
        return float(lo[:-1]), float(hi[:-1])
    assert interval("cac: pure - plus Avg.")[1] < 0                    # 90% -> 50%: a real drop
    assert interval("cac - baseline: pure - plus Avg.")[1] < 0         # and only cac drops
    lo, hi = interval("baseline: pure - plus Avg.")
    assert lo < 0 < hi                                                  # 60% both: inside the noise


def test_seed_level_t_interval_is_the_t_interval_of_the_per_seed_differences():
    a = {s: np.full(10, p) for s, p in enumerate((0.8, 0.6, 0.9))}
    b = {s: np.full(10, 0.5) for s in range(4)}                              # seed 3 has no partner
    mean, lo, hi, n = P.seed_t_interval(a, b)
    d = np.array([0.3, 0.1, 0.4])
    half = 4.303 * d.std(ddof=1) / np.sqrt(3)
    assert n == 3 and np.isclose(mean, d.mean()) and np.isclose(lo, d.mean() - half) and np.isclose(hi, d.mean() + half)
    boot = P.paired_difference(a, b)                                         # no episode noise here, yet...
    assert hi - lo > boot[2] - boot[1]                                       # ... the bootstrap over 3 seeds is narrower
    assert np.isnan(P.seed_t_interval({0: np.ones(5)}, {0: np.zeros(5)})[1])  # one seed: no interval


def test_failures_split_by_whether_the_block_was_lifted():
    report = A.failures(_records("cac", 0.0, n=10, lifted=0.5) + _records("baseline", 1.0, n=10))
    assert "| stack | cac | plus | 210 | 0.0% | 100.0% |" in report
    assert "| stack | baseline | plus | 210 | 0.0% | 0.0% |" in report


def test_failure_phases_count_cac_on_the_seeds_each_variant_shares_with_it():
    recs = _records("cac", 0.0, seeds=3, n=10) + _records("baseline", 1.0, seeds=2, n=10, rng=np.random.default_rng(1))
    for r in recs:
        r["commit"] = "c0ffee0"
        for o in r["outcomes"]:
            o["phase"] = "approach" if r["seed"] == 0 else "move"
    rows = failure_phases.table(recs, "c0ffee0", "Clean")
    assert "| stack | plus | cac | 3 | 30 | 30 | - | 10 | 0 | 20 | 0 | 30 | 0 |" in rows      # every seed of its own
    assert "| stack | plus | baseline | 2 | 20 | 0 | 20 | 0 | 0 | 0 | 0 | 0 | 0 |" in rows   # cac on the 2 shared seeds
    assert failure_phases.table(recs, "other", "Clean").count("\n") == 1          # another commit's: no rows


def test_compare_pairs_two_suite_files_episode_by_episode(tmp_path):
    def suite(path, light_ok):
        conds = {c: {"outcomes": [{"seed": 10**6 + i, "success": c != "Light" or light_ok(i)} for i in range(50)]}
                 for c in A.SUITE}
        json.dump([{"conditions": conds}], open(path, "w"))
    suite(tmp_path / "a.json", lambda i: i < 10)                # light 20% -> 80%, the rest equal
    suite(tmp_path / "b.json", lambda i: i < 40)
    rows = {ln.split(" | ")[0][2:]: ln for ln in A.compare(tmp_path / "a.json", tmp_path / "b.json").splitlines()
            if ln.startswith("| ") and "%" in ln}
    light = rows["Light"].split(" | ")[3]                        # "+60.0% [lo, hi] |"
    assert light.startswith("+60.0% [+") and float(light.split("[")[1].split("%")[0]) > 30
    assert rows["Clean"].endswith("| +0.0% [+0.0%, +0.0%] |")
    assert rows["Avg."].split(" | ")[3].startswith(f"+{60 / 7:.1f}%")


def test_the_matrix_pairs_every_stack_variant_seed_by_seed():
    names = [name for name, _, required in A.matrix() if required]
    stack = [n for n in names if n.startswith("stack/") and "/plus/" in n]
    assert len(names) == len(set(names)) and len(stack) == 12 and names[:12] == stack
    for s in range(3):                         # all four variants at seed s before any at seed s + 1
        assert {n.split("/")[1] for n in stack[4 * s:4 * s + 4]} == {"cac", "no_gate", "no_latent", "baseline"}
        assert all(n.endswith(f"/s{s}") for n in stack[4 * s:4 * s + 4])
    extra = [name for name, _, required in A.matrix() if not required and "/plus/" in name]   # --extra: seeds 4-5, both tasks
    assert sorted(extra) == sorted(f"{t}/{v}/plus/s{s}" for t in ("stack", "pick_place") for v in ("cac", "baseline")
                                   for s in (3, 4))


def test_the_stage_one_comparison_has_its_fixed_seed_counts_and_pairs_seed_by_seed():
    runs = A.stage_one()
    names = [name for name, _, _ in runs]
    assert len(names) == len(set(names)) == 2 * (8 + 8 + 5) and all(req for *_, req in runs)
    for name, flags, _ in runs:
        task, variant, kind, seed = name.split("/")
        assert flags[flags.index("--task") + 1] == task and flags[flags.index("--seed") + 1] == seed[1:]
        assert ("--vlm-init" in flags) == (kind == "pretrained") and (kind == "pretrained" or variant == "cac")
    seeds = [int(n.rsplit("/s", 1)[1]) for n in names]
    assert seeds == sorted(seeds)                     # every cell of seed s before any of seed s + 1
    assert {int(n[-1]) for n in names if "/plus/" in n} == set(range(5))


def test_one_tiny_run_records_every_condition_and_is_skipped_next_time(tmp_path):
    res = tmp_path / "ablation.json"
    argv = ["--results", str(res), "--runs", str(tmp_path / "runs"), "--data", str(tmp_path / "data"),
            "--episodes", "1", "--train-args", TINY_TRAIN]
    A.main(argv + ["--only", "stack/cac/plus/s", "--max-runs", "1"])          # the first of them: s0
    recs = json.load(open(res))
    assert {r["condition"] for r in recs} == set(A.SUITE) and all(r["run"] == "stack/cac/plus/s0" for r in recs)
    assert all(len(r["outcomes"]) == 1 and r["commit"] and "GFLOP/s" in r["machine"] for r in recs)
    assert all(r["init"] == "scratch" for r in recs)            # the VLM the policy started from
    mtime = os.path.getmtime(res)
    A.main(argv + ["--only", "stack/cac/plus/s0"])             # finished runs are skipped
    assert os.path.getmtime(res) == mtime and len(json.load(open(res))) == len(recs)
    assert (f"runs: 1 of the 30 the matrix requires (commit {recs[0]['commit']}); next: stack/no_gate/plus/s0"
            in (tmp_path / "ablation.md").read_text())
    import matplotlib.pyplot as plt
    assert (tmp_path / f"ablation_dimensions_{recs[0]['commit']}.png").exists()
    bars = [p.get_height() for p in plt.gcf().axes[0].patches]                 # the chart draws the records
    won = {r["condition"]: r["successes"] / r["episodes"] for r in recs}
    ticks = list(A.SUITE)[:8] + ["Avg."] + list(A.SUITE)[8:]
    assert np.allclose(bars, [np.mean([won[d] for d in A.DIMENSIONS]) if c == "Avg." else won[c] for c in ticks])


def test_gate_figure_draws_every_layer_from_an_eval_profile(tmp_path):
    prof = {ph: {"gate": np.full((10, 3), 0.1).tolist(), "strength": np.random.rand(10, 3).tolist(), "chunks": 5}
            for ph in ("approach", "grasp", "move", "drop")}
    path = tmp_path / "eval_clean.json"
    json.dump([{"task": "stack", "variant": "cac", "gate_profile": prof},
               {"task": "stack", "variant": "baseline", "gate_profile": {}}], open(path, "w"))
    gate_figure.main([str(path), "--png", str(tmp_path / "g.png")])
    import matplotlib.pyplot as plt
    maps = [ax.images[0].get_array() for ax in plt.gcf().axes if ax.images]   # rows: gate, strength; columns: layers
    assert len(maps) == 6 and (tmp_path / "g.png").exists()                   # the baseline record has none
    for j, key in enumerate(("gate", "strength")):
        for layer in range(3):
            assert np.allclose(maps[3 * j + layer], np.array([prof[p][key] for p in gate_figure.PHASES])[:, :, layer])


def test_records_name_the_commit_of_the_checkout_that_runs(tmp_path):
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True, text=True)
    git("init", "-q")
    (tmp_path / "train.py").write_text("print()\n")
    git("add", "train.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    head = git("rev-parse", "--short", "HEAD").stdout.strip()
    assert A.commit(str(tmp_path)) == head != A.commit()
    (tmp_path / "train.py").write_text("print(1)\n")             # a changed tracked file marks the record
    assert A.commit(str(tmp_path)) == head + "-dirty"


def test_minutes_figure_draws_one_line_per_task_and_seed_by_policy_minutes(tmp_path):
    import minutes
    rec = {"recipe": {"width": 96}, "episodes": 100, "machine": "CPU X, 2 threads"}
    records = [dict(rec, task=t, seed=0, budget_min=m, steps=100 * m, policy_min=m - 0.5, success=y, ci95=[y - .1, y])
               for t, pts in (("stack", ((4, .5), (8, .9))), ("pick_place", ((8, .7), (4, .2), (12, .95))))
               for m, y in pts]
    import matplotlib.pyplot as plt
    minutes.plot(records + [dict(records[0], recipe={"width": 64})], str(tmp_path / "two.png"))
    labels = [c.get_label() for c in plt.gcf().axes[0].containers]         # two recipes: the label says which
    assert "stack, training seed 0, width 64" in labels and "stack, training seed 0, width 96" in labels
    minutes.plot(records, str(tmp_path / "m.png"))
    lines = {c.get_label(): c.lines[0].get_xydata() for c in plt.gcf().axes[0].containers}
    assert sorted(lines) == ["pick_place, training seed 0", "stack, training seed 0"]
    assert np.allclose(lines["stack, training seed 0"], [[3.5, 50], [7.5, 90]])
    assert np.allclose(lines["pick_place, training seed 0"], [[3.5, 20], [7.5, 70], [11.5, 95]])   # sorted by minutes
    assert (tmp_path / "m.png").exists()


def test_lever_runs_are_valid_train_commands_paired_with_a_plain_run_per_seed():
    import train
    runs = A.levers("stack")
    names = [n for n, _, _ in runs]
    assert len(names) == len(set(names)) == 2 * (len(A.LEVERS) + len(A.SHARED))   # + the baseline on shared ones
    for name, flags, required in runs:
        task, variant, lever, seed = name.split("/")
        args = train.parse_args(flags)                                       # every lever is a valid run
        assert required and args.task == task and args.variant == variant and args.seed == int(seed[1:])
        assert f"stack/{variant}/plus/{seed}" in names                      # its control, same seed
    flags = dict((n, f) for n, f, _ in runs)
    assert train.parse_args(flags["stack/cac/plus/s1"]).consistency == 1.0            # the recipe's default
    assert train.parse_args(flags["stack/cac/no-consistency/s1"]).consistency == 0.0
    assert train.parse_args(flags["stack/baseline/plus/s1"]).consistency == 0.0      # no latent queries


def test_records_of_another_commit_neither_count_as_done_nor_mix_into_the_analysis(tmp_path, capsys):
    res = tmp_path / "ablation.json"
    old = [dict(r, commit="aaaaaaa") for r in _records("cac", 0.6, seeds=1)]
    new = [dict(r, commit="bbbbbbb") for r in _records("cac", 0.9, seeds=1)]
    json.dump(old, open(res, "w"))
    argv = ["--results", str(res), "--analyse-only", "--code", str(tmp_path)]
    A.main(argv)
    assert "(commit aaaaaaa)" in capsys.readouterr().out                 # the one commit on record
    json.dump(old + new, open(res, "w"))
    A.main(argv)
    out = capsys.readouterr().out
    assert "## records of commit aaaaaaa" in out and "## records of commit bbbbbbb" in out
    assert "60%" in out.split("## records of commit bbbbbbb")[0] and "60%" not in out.split("## records of commit bbbbbbb")[1]


def test_chain_study_pairs_seeds_on_the_average_length():
    """The chain comparison's headline: per-seed differences of the chains' lengths, t-interval."""
    import chains_study as CS
    rng = np.random.default_rng(0)
    recs = []
    for s in range(5):
        for v, shift in (("cac", 1), ("baseline", 0)):
            done = np.clip(rng.integers(0, 5, 50) + shift * (rng.random(50) < 0.8), 0, 5)
            rates = [float((done >= k).mean()) for k in range(1, 6)]
            recs.append({"run": f"all/{v}/s{s}", "variant": v, "seed": s, "rates": rates, "avg_len": sum(rates),
                         "completed": done.tolist(), "phases_min": {"policy": 30.0}, "machine": "CPU, 2 threads"})
    text = CS.analyse(recs)
    assert "| all/cac | 5 |" in text and "over 5 paired seeds" in text
    lo = float(text.split("average length ")[1].split("[")[1].split(",")[0])
    assert lo > 0                                             # a real gain of ~0.8 clears zero at 5 seeds
    same = CS.analyse([dict(r, completed=recs[i - i % 2]["completed"]) for i, r in enumerate(recs)])
    assert "average length +0.000" in same


def test_lever_table_pairs_by_seed_and_refuses_unpaired_files(tmp_path, monkeypatch):
    """benchmarks/lever_table.py: the mean of the per-seed differences of the pooled seven
    dimensions, and a ValueError for two files that ran different episodes."""
    import lever_table as L

    def suite(p, n):
        return [{"conditions": {c: {"outcomes": [{"seed": 5 * 10**5 + i, "success": i < p * n} for i in range(n)]}
                                for c in A.SUITE}}]
    files = {"a0": suite(0.95, 20), "c0": suite(0.9, 20), "b0": suite(0.8, 20), "a1": suite(1.0, 20), "b1": suite(0.8, 20), "short": suite(0.5, 10)}
    monkeypatch.setattr(L, "ROOT", str(tmp_path))
    (tmp_path / "results").mkdir()
    for name, rec in files.items():
        (tmp_path / "results" / name).write_text(json.dumps(rec))
    line = L.row("stack", "x", "y", {0: ("a0", "b0"), 1: ("a1", "b1")}, "out")
    assert "+15.0%, +20.0%" in line and "**+17.5% [" in line and "| meets | out |" in line
    low_clean = L.row("stack", "x", "y", {0: ("c0", "b0"), 1: ("a1", "b1")}, "out")     # clean 90% < the 94% bar
    assert "**+15.0% [" in low_clean and "| fails | out |" in low_clean
    try:
        L.row("stack", "x", "y", {0: ("a0", "short")}, "out")
        raise AssertionError("unpaired files were accepted")
    except ValueError as e:
        assert "different episodes" in str(e)


def test_chain_study_never_pairs_across_commits():
    """A chain record of another commit is neither done at this one nor paired with it."""
    import chains_study as CS
    rec = lambda v, s, commit, done: {"run": f"all/{v}/s{s}", "variant": v, "seed": s, "extra": "", "commit": commit,
                                      "flags": ["--variant", v, "--seed", str(s), "--steps", "6000"],
                                      "rates": [float((np.array(done) >= k).mean()) for k in range(1, 6)],
                                      "completed": done, "phases_min": {"policy": 9.0}, "machine": "CPU, 2 threads"}
    recs = [rec("cac", 0, "old", [5, 5]), rec("baseline", 0, "new", [0, 0]), rec("cac", 1, "new", [1, 1]),
            rec("baseline", 1, "new", [1, 1])]
    text = CS.report(recs)
    assert "## commit old" in text and "## commit new" in text
    assert "over 1 paired seeds" in text.split("## commit new")[1]          # seed 1 only: seed 0's cac is old
    longer = [dict(r, flags=r["flags"][:5] + ["12000"]) if r["variant"] == "baseline" else r for r in recs]
    assert "paired seeds" not in CS.report(longer)        # 6000-step cac never pairs with a 12000-step baseline


def test_chain_curve_picks_the_fewest_steps_within_0_2_of_the_best():
    """The plan's budget rule, applied by the study itself once the curve's three points are in."""
    import chains_study as CS
    point = lambda n, length: {"run": f"curve/cac/steps{n}", "flags": ["--variant", "cac", "--seed", "0", "--steps", str(n)],
                               "rates": [length / 5] * 5}
    assert "waiting for the curve's [12000]" in CS.budget_rule([point(4000, 1.0), point(8000, 2.0)])
    assert "waiting for the curve's" in CS.budget_rule([point(2000, 0.6)])       # an older plan's steps: no budget
    assert "2.000): 8000 steps" in CS.budget_rule([point(4000, 1.0), point(8000, 1.9), point(12000, 2.0)])
    assert "): 4000 steps" in CS.budget_rule([point(4000, 2.3), point(8000, 2.1), point(12000, 2.45)])


def test_a_run_folder_of_another_commit_is_refused(tmp_path):
    """run_one will not resume a checkpoint another commit trained: one record, one code."""
    import argparse
    import torch
    (tmp_path / "stack_cac_plus_s0" / "stack_cac").mkdir(parents=True)
    torch.save({"commit": "aaaaaaa", "step": 3}, tmp_path / "stack_cac_plus_s0" / "stack_cac" / "ckpt.pt")
    args = argparse.Namespace(runs=str(tmp_path), commit="bbbbbbb", data=str(tmp_path), train_args="", code=".")
    try:
        A.run_one("stack/cac/plus/s0", ["--task", "stack"], args, [])
        raise AssertionError("another commit's checkpoint was resumed")
    except SystemExit as e:
        assert "commit aaaaaaa, not bbbbbbb" in str(e)
    assert A.checkpoint_commits(str(tmp_path / "stack_cac_plus_s0")) == {"aaaaaaa"}
    assert A.checkpoint_commits(str(tmp_path / "none")) == set()


def test_closed_loop_seed_rows_pair_each_intervention_with_deployed_by_training_seed():
    import latent_closed_loop as C

    def rec(seed, deployed, held):
        return {"task": "stack", "variant": "cac", "seed": seed, "condition": "Clean",
                "deployed": [{"success": o} for o in deployed], "held-gate": [{"success": o} for o in held]}
    rows = C.seed_rows([rec(0, [1, 1, 0, 0], [1, 1, 1, 0]), rec(1, [1, 0, 0, 0], [1, 1, 1, 0])])
    assert len(rows) == 1 and "| stack | cac | 2 seeds | Clean | 37.5% | held-gate | 75.0% | +37.5% [" in rows[0]
    assert C.seed_rows([rec(0, [1], [0])]) == []                 # one seed: no seed-level interval


def test_layout_parts_keep_only_their_part_of_the_same_draw():
    import layout_parts
    import sim_ur7e
    env, clean = sim_ur7e.UR7eEnv("stack", perturb={"layout": 1.0}, render=False), sim_ur7e.UR7eEnv("stack", render=False)
    for seed in (500_000, 500_001, 500_002):
        seen = {}
        for mode in layout_parts.MODES:
            log = []
            with layout_parts.layout_mode(mode, log):
                env.reset(seed=seed)
            seen[mode] = env.block_pose(env.target)[0][:2].copy(), log[-1][1]
        clean.reset(seed=seed)
        assert np.allclose(seen["shift"][0], seen["both"][0]) and seen["shift"][1] == []     # the shift alone
        assert np.allclose(seen["distractors"][0], clean.block_pose(clean.target)[0][:2])     # the block unmoved
        assert sorted(seen["distractors"][1]) == sorted(seen["both"][1]) != []                 # the same kinds
        assert not np.allclose(seen["both"][0], seen["distractors"][0])
    assert layout_parts.P.layout_plan.__name__ == "layout_plan"                                  # restored
