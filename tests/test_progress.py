"""The progress line: a log gets plain lines at most every `every` seconds and always the
last one; other DDP ranks print nothing; the machine line names threads and a matmul rate."""
import re

from progress import Progress, machine_line


def test_a_log_gets_the_last_line_and_not_every_step(capsys):
    bar = Progress("oat", 10, every=3600.0)
    for i in range(1, 11):
        bar.update(i, extra=f"loss {1 / i:.2f}")
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1 and lines[0].startswith("oat: 10/10 (100%)") and lines[0].endswith("loss 0.10")


def test_only_rank_zero_prints(capsys, monkeypatch):
    monkeypatch.setenv("RANK", "1")
    Progress("policy", 1).update(1)
    assert capsys.readouterr().out == ""


def test_machine_line_measures_the_matmul_rate():
    line = machine_line(0.05)
    rate = float(re.search(r"fp32 matmul (\d+) GFLOP/s", line).group(1))
    import torch
    assert f", {torch.get_num_threads()} threads, " in line and 1 < rate < 1e6
    with open("/proc/cpuinfo") as f:                         # the CPU model every timing names
        model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), None)
    assert model is None or line.startswith(model)
