"""README.md is teaching material: its file table must tell the truth about the files."""
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_readme_line_counts_match_the_files():
    readme = open(os.path.join(ROOT, "README.md")).read()
    rows = re.findall(r"^\| `([\w./]+\.py)` \| (\d+) \|", readme, flags=re.M)
    assert {name for name, _ in rows} >= {"oat.py", "vlm.py", "cac_gate.py", "expert.py", "sim_ur7e.py", "demos.py",
                                          "train.py", "eval.py"}
    for name, count in rows:
        with open(os.path.join(ROOT, name)) as f:
            assert sum(1 for _ in f) == int(count), f"README says {name} has {count} lines"


def test_readme_shows_the_test_command_ci_runs():
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    command = re.findall(r"^python -m pytest[^\n]*", ci, flags=re.M)
    assert command and command[0] in open(os.path.join(ROOT, "README.md")).read()
