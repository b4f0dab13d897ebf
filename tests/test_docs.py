"""README.md is teaching material: it shows the test command CI runs, and its tables are rendered from results/."""
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_readme_shows_the_test_command_ci_runs():
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    command = re.findall(r"^python -m pytest[^\n]*", ci, flags=re.M)
    assert command and command[0] in open(os.path.join(ROOT, "README.md")).read()


def test_readme_tables_are_the_rendering_of_results():
    """Every table README shows between report markers is what benchmarks/report.py renders
    from results/*.json today: a typed or stale figure fails here."""
    import sys
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import report
    text = open(os.path.join(ROOT, "README.md")).read()
    assert set(re.findall(r"<!-- report:(\w+) -->", text)) == report.DOCS[report.README]
    assert report.render(text) == text, "README differs from results/: run python benchmarks/report.py"
    history = open(report.EXPERIMENTS).read()        # the first matrix's table, which README only sums up
    assert set(re.findall(r"<!-- report:(\w+) -->", history)) == report.DOCS[report.EXPERIMENTS]
    assert report.render(history) == history, "docs/EXPERIMENTS.md differs from results/: run benchmarks/report.py"
    assert set().union(*report.DOCS.values()) == set(report.BLOCKS)   # every block is shown somewhere
    broken = text.replace("| pick_place | cac | faaafff | 19.2 min", "| pick_place | cac | faaafff | 9.2 min")
    assert broken != text and report.render(broken) == text          # the check can fail, and repairs


def test_decisive_rows_wait_for_their_planned_seeds(monkeypatch):
    """The comparison's tables say "k of n" and mark no verdict until every seed fixed in advance
    is in; with all eight, a clear difference is marked."""
    import sys
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import report
    from eval import SUITE

    def records(seeds):
        out = []
        for s in range(seeds):
            for variant, rate in (("cac", 0.5 + 0.02 * s), ("baseline", 0.9)):
                for cond in SUITE:
                    hits = round(rate * 50)
                    out.append({"run": f"stack/{variant}/plus/s{s}", "task": "stack", "variant": variant, "kind": "plus",
                                "seed": s, "condition": cond, "commit": report.DECISIVE_COMMIT,
                                "outcomes": [{"seed": e, "success": e < hits} for e in range(50)]})
        return out

    monkeypatch.setattr(report, "load", lambda name: records(4))
    part = report.decisive_comparison_table()
    assert "| stack | `baseline` | plus | 4 of 8 |" in part and "**" not in part and "seeds still to come" in part
    assert "| stack | cac | 4 of 8 |" in report.decisive_table()
    assert "stack (provisional: 4 of the 8 seeds fixed in advance), cac over 4 seed(s)" in report.targets_lines()
    monkeypatch.setattr(report, "load", lambda name: records(8))
    full = report.decisive_comparison_table()
    assert "| stack | `baseline` | plus | 8 | **-" in full and "16 of the 42 runs recorded" in full
    assert "The table holds 9 intervals (1 comparison x" in full          # the protocol's count of comparisons
    targets = report.targets_lines()
    assert "stack, cac over 8 seed(s): average 57.0% (>= 90%: missed)" in targets
    assert "cac - baseline's lower end -3" in targets and "(> -1 point: missed)" in targets
    assert "provisional" not in targets and "clears zero" not in targets


def test_stage_one_block_pairs_within_each_question_and_waits_for_its_seeds(monkeypatch):
    """cac from pretrained/ is set against the baseline from pretrained/ and against cac from
    scratch, each paired by seed; "k of n" and "provisional" until the seeds fixed in advance are in."""
    import sys
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import report
    from eval import SUITE
    rate = {("cac", "pretrained"): 0.8, ("baseline", "pretrained"): 0.7, ("cac", "plus"): 0.9}

    def records(seeds):
        return [{"run": f"stack/{v}/{k}/s{s}", "task": "stack", "variant": v, "kind": k, "seed": s, "condition": c,
                 "commit": report.STAGE_ONE_COMMIT,
                 "outcomes": [{"seed": e, "success": e < round(100 * rate[v, k]) + s} for e in range(100)]}
                for s in range(seeds) for (v, k) in rate if k == "pretrained" or s < 5 for c in SUITE]
    monkeypatch.setattr(report, "load", lambda name: records(3))
    part = report.stage_one_table()
    assert "| stack | cac, pretrained/ | 3 of 8 | 81% |" in part and "| stack | cac, scratch | 3 of 5 |" in part
    assert "cac - baseline +10.0% [+10.0%, +10.0%] (3 paired seeds, provisional;" in part
    assert "pretrained - scratch -10.0%" in part and "from pretrained/ (provisional)" in part
    monkeypatch.setattr(report, "load", lambda name: records(8))
    full = report.stage_one_table()
    assert "| stack | cac, pretrained/ | 8 of 8 |" in full and "provisional" not in full
    assert "(8 paired seeds; lower end > -1 point: met)" in full and "(5 paired seeds; lower end > 0: missed)" in full
    assert "21 of the 42 runs recorded" in full      # stack only: 8 + 8 + 5 of the 42


def test_target_bars_are_met_by_a_mean_exactly_on_them(monkeypatch):
    """Clean 93, 97 and 95 of 100 over three seeds is 95.0%: the 95% bar is met, not missed by a
    float's last digit; 94.7% is shown as such and misses it."""
    import sys
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import report
    from eval import SUITE

    def records(clean):
        return [{"run": f"stack/{v}/plus/s{s}", "task": "stack", "variant": v, "kind": "plus", "seed": s,
                 "condition": c, "commit": report.DECISIVE_COMMIT,
                 "outcomes": [{"seed": e, "success": e < (hits if c in ("Clean", "Grounding") else 90)}
                              for e in range(100)]}
                for s, hits in enumerate(clean) for v in ("cac", "baseline") for c in SUITE]
    monkeypatch.setattr(report, "load", lambda name: records((93, 97, 95)))
    assert "clean 95.0% and grounding 95.0% (>= 95%: met)" in report.targets_lines()
    monkeypatch.setattr(report, "load", lambda name: records((93, 97, 94)))
    assert "clean 94.7% and grounding 94.7% (>= 95%: missed)" in report.targets_lines()


def test_chains_table_pairs_variants_within_a_commit(monkeypatch):
    """The chain table: one row per (commit, variant), the paper's rows beside, and cac minus
    baseline only over seeds of one commit."""
    import sys
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import report
    tasks = {t: {"success": 0.5} for t in ("pick_place", "stack")}
    rec = lambda v, s, commit, done: {"variant": v, "seed": s, "commit": commit, "completed": done, "tasks": tasks,
                                      "flags": ["--variant", v, "--seed", str(s), "--steps", "6000"],
                                      "rates": [sum(d >= k for d in done) / len(done) for k in range(1, 6)]}
    recs = [rec("cac", s, "new", [3, 4, 5, 2 + s]) for s in range(3)] + \
        [rec("baseline", s, "new", [1, 2, 3, 2]) for s in range(3)] + [rec("cac", 0, "old", [5, 5, 5, 5])]
    for s, r in enumerate(recs[3:6]):                            # baseline's subtask rates (successes / tries)
        r["by_kind"] = {"pick_place": [0.5, 4], "stack": [0.1 * s, 3], "unstack": [1.0, 1]}
    monkeypatch.setattr(report, "load", lambda name: recs)
    text = report.chains_table(commits=None)
    assert "| cac, `--task all` | new, 6000 steps | 3 of 5 |" in text and "| cac, `--task all` | old, 6000 steps | 1 of 5 |" in text
    assert "paper: CAC-VLA (CALVIN D->D) | - | - | 91.5%" in text and "3.944" in text
    assert "| **2.000** | 50% / 10% / 100% | 50% / 50% |" in text and "| **5.000** | - / - / - |" in text
    assert ("At new, 6000 steps, cac minus baseline over 3 paired training seeds (provisional: 3 of the 5 seeds fixed "
            "in advance): average length +1.750 [") in text
    assert "all five done +25.0% [+25.0%, +25.0%]" in text          # 1 of 4 chains at every seed, baseline none
    assert "At old" not in text
    recs += [rec("cac", s, "new", [3, 4, 5, 5]) for s in (3, 4)] + [rec("baseline", s, "new", [1, 2, 3, 2]) for s in (3, 4)]
    text = report.chains_table(commits=None)
    assert "| cac, `--task all` | new, 6000 steps | 5 |" in text and "provisional" not in text
    assert "over 5 paired training seeds: average length" in text
    assert "(by seed +1.50, +1.75, +2.00, +2.25, +2.25)" in text
    assert "Seed to seed the average length spans 3.50-4.25 for cac and 2.00-2.00 for baseline." in text
    assert ("on the average length the interval lies above zero: cac leads, and a lead the size of the paper's "
            "(+0.305) is outside it; on the rate of finishing all five the interval lies above zero") in text
    recs[:] = [rec(v, s, "new", [2, 3, 4, 2 + (v == "cac") * (s % 2) * 2 - (v == "cac") * (1 - s % 2)])
               for s in range(5) for v in ("cac", "baseline")]
    text = report.chains_table(commits=None)
    assert "across zero: no difference is resolved (cac between " in text
    assert "and a lead the size of the paper's (+0.305) is within it" in text


def test_paired_figure_draws_one_dot_per_seed_and_the_seed_level_interval(monkeypatch, tmp_path):
    """benchmarks/paired_figure.py: per training seed, cac minus the variant over the same episodes;
    the interval is the seed-level t-interval, and the picture is written."""
    import sys
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import paired_figure
    import report
    from eval import SUITE

    def records():
        out = []
        for s, gain in enumerate((0.1, 0.2, 0.3)):
            for variant, rate in (("cac", 0.5 + gain), ("baseline", 0.5)):
                for cond in SUITE:
                    out.append({"run": f"stack/{variant}/plus/s{s}", "task": "stack", "variant": variant, "kind": "plus",
                                "seed": s, "condition": cond, "commit": "abc1234",
                                "outcomes": [{"seed": e, "success": e < rate * 20} for e in range(20)]})
        return out

    monkeypatch.setattr(report, "load", lambda name: records())
    rows = {(r[1], r[2]): r for r in paired_figure.pairs("abc1234")}
    _, _, _, per_seed, (mean, lo, hi, n) = rows["baseline", "Avg."]
    assert per_seed == {0: 0.1, 1: 0.2, 2: 0.3} and n == 3
    assert abs(mean - 0.2) < 1e-9 and abs((hi - mean) - 4.303 * 0.1 / 3 ** 0.5) < 1e-3
    paired_figure.draw("abc1234", str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_no_tracked_file_names_a_machines_absolute_path():
    """Records and docs name files relative to the repository: an absolute path names one
    machine (and sometimes a person), and means nothing on a reader's."""
    import subprocess
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    pattern = re.compile(r"(^|[^A-Za-z0-9_.~-])/(work|tmp|root|home|Users|mnt)/")
    assert pattern.search('"/' + 'work/runs/x/ckpt.pt"') and not pattern.search("runs/x/ckpt.pt")   # the check can fail
    found = []
    for f in files:
        if f.endswith((".png", ".gif", ".jpg", ".npz", ".pt", ".safetensors")):
            continue
        with open(os.path.join(ROOT, f), errors="replace") as fh:
            found += [f"{f}:{i}" for i, line in enumerate(fh, 1) if pattern.search(line)]
    assert not found, found


def test_readme_stays_a_textbook_and_train_lists_at_most_30_flags():
    """README at most 300 lines, its rendered blocks current (`report.py --check`, as a reader
    would run it), and train.py's --help no longer than a learner can take in."""
    import subprocess
    import sys
    assert len(open(os.path.join(ROOT, "README.md")).read().splitlines()) <= 300
    check = subprocess.run([sys.executable, os.path.join("benchmarks", "report.py"), "--check"], cwd=ROOT,
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stdout
    out = subprocess.run([sys.executable, "train.py", "--help"], cwd=ROOT, capture_output=True, text=True).stdout
    flags = set(re.findall(r"^\s+(--[a-z][a-z0-9-]*)", out, flags=re.M)) - {"--help"}
    assert 10 < len(flags) <= 30, sorted(flags)


def test_the_one_step_notebook_runs_and_is_stored_without_outputs():
    """docs/one_step.ipynb: every cell runs (an error in one fails here, as in CI), and git holds it
    with its outputs stripped."""
    import nbformat
    from nbclient import NotebookClient
    path = os.path.join(ROOT, "docs", "one_step.ipynb")
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code)
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": ROOT}}).execute()
    printed = "".join(o.get("text", "") for c in code for o in c.outputs)
    assert "by hand" in printed and "CACPolicy.forward" in printed and "chunk (1, 10, 5)" in printed
    assert sum(o.get("output_type") == "display_data" for c in code for o in c.outputs) >= 2   # the figures
