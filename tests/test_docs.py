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
    assert set(re.findall(r"<!-- report:(\w+) -->", text)) == set(report.BLOCKS)
    assert report.render(text) == text, "README differs from results/: run python benchmarks/report.py"
    broken = text.replace("| pick_place | cac | faaafff | 19.2 min", "| pick_place | cac | faaafff | 9.2 min")
    assert broken != text and report.render(broken) == text          # the check can fail, and repairs
