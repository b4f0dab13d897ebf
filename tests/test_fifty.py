"""The fifty-demonstration benchmark: its run matrix, its statistics on known records, and one
tiny run end to end (train.py and eval.py as subprocesses, the record they leave)."""
import json
import os
import re
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import fifty_demos as F  # noqa: E402

from test_ablation import TINY_TRAIN  # noqa: E402


def _records(variant, p, init="scratch", seeds=5, n=50, steps=1000, rng=None):
    rng = rng or np.random.default_rng(0)
    out = []
    for s in range(seeds):
        ok = rng.random(n) < p
        out.append({"run": f"stack/{variant}/{init}/s{s}", "task": "stack", "variant": variant, "init": init, "seed": s,
                    "steps": steps, "episodes": n, "success": ok.mean(), "task_score": ok.mean(),
                    "outcomes": ok.tolist(), "train_minutes": 4.0})
    return out


def test_matrix_pairs_every_cell_of_a_seed_on_its_own_fifty_demos():
    runs = F.table_runs(1500)
    assert len(runs) == 2 * 2 * 2 * 5 and len({n for n, _ in runs}) == len(runs)
    seeds = [int(f[f.index("--seed") + 1]) for _, f in runs]
    assert seeds == sorted(seeds)                              # seed by seed: a stopped table still pairs
    assert all(f[f.index("--demos") + 1] == "50" and f[f.index("--steps") + 1] == "1500" for _, f in runs)
    val = F.validation_runs()
    assert {int(f[f.index("--steps") + 1]) for _, f in val} == set(F.CANDIDATE_STEPS) == {1000, 2000, 6000}
    assert all("--vlm-init" not in f for _, f in val)          # the recipe is chosen from scratch, for both variants


def test_analysis_finds_a_real_gap_and_not_a_fake_one():
    rng = np.random.default_rng(1)
    report = F.analyse(_records("cac", 0.9, rng=rng) + _records("baseline", 0.3, rng=rng)
                       + _records("cac", 0.9, "pretrained", rng=rng) + _records("baseline", 0.9, "pretrained", rng=rng))
    rows = {ln.split(" | ")[0][2:]: ln for ln in report.splitlines() if ": " in ln and ln.startswith("| stack,")}
    lo = lambda label: float(rows[label].split("[")[1].split("%")[0])
    hi = lambda label: float(rows[label].split(", ")[-1].split("%")[0])
    assert lo("stack, scratch: cac - baseline") > 0                       # 90% against 30%: real
    assert lo("stack, pretrained: cac - baseline") < 0 < hi("stack, pretrained: cac - baseline")   # the same rate
    assert lo("stack, cac: pretrained - scratch") < 0 < hi("stack, cac: pretrained - scratch")
    assert "| stack | scratch | cac | 1000 | 5 | Stacking SR" in report
    short = F.summary(_records("cac", 0.9, rng=rng) + _records("baseline", 0.3, rng=rng)
                      + _records("cac", 0.3, "pretrained", rng=rng))
    cols = lambda start: [c.strip() for c in next(ln for ln in short.splitlines() if ln.startswith(start)).split("|")]
    bounds = lambda cell: [float(v) for v in re.findall(r"[-+]\d+\.\d", cell)[1:3]]          # "+m% [lo%, hi%], n"
    row = cols("| stack | scratch |")
    assert row[4].endswith("(5)") and bounds(row[6])[0] > 0                  # README's row: a real gap, lower end > 0
    pre = cols("| stack | pretrained | 1000 |")
    assert pre[6] == "-" and bounds(pre[7])[1] < 0                           # no pretrained baseline; pretrained worse


def test_minutes_leave_out_resumed_runs_whose_record_times_only_the_remainder():
    rs = [{"train_minutes": 4.0}, {"train_minutes": 3.0, "resumed": False}, {"train_minutes": 0.5, "resumed": True}]
    assert F.minutes(rs) == "3.5" and F.minutes(rs[2:]) == "-"


def _validation(steps, p, seeds=(0, 1)):
    """Records of a full validation candidate: every task, variant and seed at success p."""
    return [{"run": f"steps{steps}/{t}/{v}/s{s}", "task": t, "variant": v, "seed": s, "steps": steps,
             "success": p} for s in seeds for t in F.TASKS for v in F.VARIANTS]


def test_the_validation_rule_takes_the_best_mean_and_breaks_ties_toward_fewer_steps():
    a = _validation(1000, 0.5) + _validation(2000, 0.8)
    assert F.choose_steps(a)[0] is None                                         # round two not run: no choice yet
    stopped = _validation(6000, 0.85, seeds=(0,))                               # round two short of its gate
    assert F.choose_steps(a + stopped)[0] == 2000                               # seed 0 alone does not compete
    assert F.choose_steps(_validation(1000, 0.6) + _validation(2000, 0.6) + _validation(6000, 0.65, seeds=(0,)))[0] == 1000
    assert F.choose_steps([])[0] is None
    assert F.choose_steps(a + _validation(6000, 0.9, seeds=(0,)))[0] is None    # past the gate: seed 1 to come


def test_round_two_runs_its_second_seed_only_past_the_gate():
    names = lambda records: {n for n, _ in F.validation_runs(records)}
    one = _validation(1000, 0.03) + _validation(2000, 0.04)
    assert {n for n in names(one) if n.startswith("steps6000")} == {f"steps6000/{t}/{v}/s0" for t in F.TASKS
                                                                  for v in F.VARIANTS}
    assert not F.gate(one, 6000)                                           # its seed-0 runs not on record yet
    assert not F.gate(one + _validation(6000, 0.13, seeds=(0,)), 6000)     # +9 points over 4%: stops at seed 0
    passed = one + _validation(6000, 0.14, seeds=(0,))
    assert F.gate(passed, 6000) and "steps6000/stack/cac/s1" in names(passed)
    assert F.choose_steps(passed)[0] is None
    assert F.choose_steps(passed + _validation(6000, 0.14, seeds=(1,)))[0] == 6000


def test_one_tiny_run_end_to_end_leaves_a_record_and_a_rerun_skips_it(tmp_path, capsys):
    results = str(tmp_path / "fifty.json")
    argv = ["--steps", "2", "--seeds", "1", "--inits", "scratch", "--episodes", "2", "--max-runs", "1",
            "--runs", str(tmp_path / "runs"), "--data", str(tmp_path / "data"), "--results", results,
            "--train-args", TINY_TRAIN]
    F.main(argv)
    (rec,) = json.load(open(results))
    assert rec["run"] == "pick_place/cac/scratch/s0" and rec["episodes"] == 2 and rec["seed0"] == 10 ** 6
    assert rec["demos"] == 2 and rec["steps"] == 2 and len(rec["outcomes"]) == 2 and rec["train_minutes"] > 0
    assert rec["resumed"] is False                                  # a run from step 0: its minutes are whole
    F.main(argv[:-2] + ["--train-args", TINY_TRAIN, "--analyse-only"])
    assert len(json.load(open(results))) == 1 and "| pick_place | scratch | cac | 2 | 1 | Full SR" in capsys.readouterr().out
