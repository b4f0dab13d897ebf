"""Time the whole default pipeline, phase by phase, for one or more commits side by side.

    python benchmarks/pipeline.py --revs 4b46a2a HEAD --tasks stack pick_place

For each (commit, task): a clean checkout of the commit (git worktree), then, from nothing
(empty data and output folders), `python train.py --task T --eval-episodes 0` and
`python eval.py --episodes 200` on the held-out test seeds, one after the other (never
two at once: two 2-thread torch processes on 2 cores slow each other down). Phase times
are what train.py prints (demos, tokenizer, policy); the run's wall time is measured here.
Each finished (commit, task) is stored in --results and skipped when the script is run
again, so a long comparison can be resumed. Prints the table with the machine line.

Every record says where it ran: `host`, a hash of the machine's id (never a name or a path),
and `side_by_side`, the same for every run of one call on one host. Only runs that share it
were timed under the same conditions: machines of one kind differ, and one machine drifts
from hour to hour, so a speed ratio pairs only those.
"""
import argparse
import datetime
import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from progress import machine_line  # noqa: E402

PHASES = {"demos": r"^demos: .* in (\d+)s", "oat": r"^oat: \d+ steps in (\d+)s",
          "policy": r"^trained \d+ steps in ([\d.]+) min"}


def host_id():
    """A stable hash of this machine's id (systemd's machine-id, else the host name): it tells two
    hosts apart and names neither."""
    for path in ("/etc/machine-id", "/var/lib/dbus/machine-id"):
        if os.path.exists(path):
            return hashlib.sha256(open(path).read().strip().encode()).hexdigest()[:12]
    import platform
    return hashlib.sha256(platform.node().encode()).hexdigest()[:12]


def run(cmd, cwd, log_path):
    """Run cmd in cwd, teeing its output to log_path; returns (wall seconds, output)."""
    t0 = time.time()
    with open(log_path, "w") as log:
        proc = subprocess.run(cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, text=True)
    out = open(log_path).read()
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed in {cwd} (exit {proc.returncode}); see {log_path}")
    return time.time() - t0, out


def one(rev, task, work, episodes, extra, side_by_side):
    """Train from nothing at commit rev and evaluate; returns the record."""
    sha = subprocess.check_output(["git", "rev-parse", "--short", rev], cwd=ROOT, text=True).strip()
    tree = os.path.join(work, f"tree_{sha}")
    if not os.path.exists(tree):
        subprocess.run(["git", "worktree", "add", "--detach", tree, sha], cwd=ROOT, check=True, capture_output=True)
    out = os.path.join(work, f"out_{sha}_{task}")
    data = os.path.join(work, f"data_{sha}_{task}")
    wall, log = run([sys.executable, "train.py", "--task", task, "--eval-episodes", "0", "--data", data, "--out", out]
                    + extra, tree, out + "_train.log")
    phases = {}
    for name, pattern in PHASES.items():
        m = re.search(pattern, log, flags=re.M)
        phases[name] = None if m is None else float(m.group(1)) * (1 if name == "policy" else 1 / 60)
    eval_wall, _ = run([sys.executable, "eval.py", "--out", out, "--episodes", str(episodes)], tree, out + "_eval.log")
    row = json.load(open(os.path.join(out, "eval_clean.json")))[0]
    return {"rev": rev, "commit": sha, "task": task, "train_min": wall / 60, "phases_min": phases,
            "eval_min": eval_wall / 60, "episodes": row["episodes"], "success": row["success"], "ci95": row["ci95"],
            "ms_per_chunk": row["ms_per_chunk"], "extra_args": extra, "machine": machine_line(),
            "host": host_id(), "side_by_side": side_by_side}


def table(records):
    lines = ["| commit | task | demos | tokenizer | policy | train.py total | eval.py | held-out success | "
             "matmul probe after the run |", "|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda v: "-" if v is None else f"{v:.1f}"
    for r in records:
        p = r["phases_min"]
        probe = re.search(r"([\d.]+ GFLOP/s)", r["machine"])     # the machine's speed that day (they drift)
        lines.append(f"| {r['commit']} | {r['task']} | {fmt(p['demos'])} | {fmt(p['oat'])} | {fmt(p['policy'])} | "
                     f"**{r['train_min']:.1f}** | {r['eval_min']:.1f} | {r['success']:.1%} [{r['ci95'][0]:.1%}, "
                     f"{r['ci95'][1]:.1%}] of {r['episodes']} | {probe.group(1) if probe else '-'} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--revs", nargs="+", default=["HEAD"], help="commits to compare, run in this order")
    ap.add_argument("--tasks", nargs="+", default=["stack"], help="sim tasks")
    ap.add_argument("--episodes", type=int, default=200, help="held-out episodes per run")
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "nanovla_pipeline"),
                    help="folder for the checkouts, data and outputs")
    ap.add_argument("--results", default=os.path.join("results", "pipeline.json"), help="records, kept between runs")
    ap.add_argument("--again", action="store_true",
                    help="measure a recorded (commit, task) again and replace its record, e.g. beside a new run on "
                         "another day's machine")
    ap.add_argument("--train-args", nargs=argparse.REMAINDER, default=[], help="extra train.py flags (all runs)")
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    records = json.load(open(args.results)) if os.path.exists(args.results) else []
    print(f"machine: {machine_line()}", flush=True)
    side_by_side = f"{host_id()}-{datetime.datetime.now(datetime.timezone.utc):%Y%m%dT%H%M%SZ}"    # this call's runs
    for rev in args.revs:
        for task in args.tasks:
            sha = subprocess.check_output(["git", "rev-parse", "--short", rev], cwd=ROOT, text=True).strip()
            same = lambda r: r["commit"] == sha and r["task"] == task and r["extra_args"] == args.train_args
            if args.again:
                records = [r for r in records if not same(r)]
            elif any(same(r) for r in records):
                print(f"{sha} {task}: done before, skipped", flush=True)
                continue
            print(f"{sha} {task}: training from nothing ...", flush=True)
            records.append(one(rev, task, args.work, args.episodes, args.train_args, side_by_side))
            os.makedirs(os.path.dirname(args.results) or ".", exist_ok=True)
            with open(args.results + ".tmp", "w") as f:
                json.dump(records, f, indent=1)
            os.replace(args.results + ".tmp", args.results)
            print(table(records[-1:]).splitlines()[-1], flush=True)
    print(table(records))


if __name__ == "__main__":
    main()
