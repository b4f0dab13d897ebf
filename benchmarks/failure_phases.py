"""Where the failed episodes of a recorded comparison ended: the final task phase and the task
score, summed over the training seeds, per variant and condition; beside each other variant, cac's
failures on the same training seeds and episodes (the pairing of the statistics protocol).

    python benchmarks/failure_phases.py --commit 0e565cc --condition Clean
    python benchmarks/failure_phases.py --commit 0e565cc --condition Light --task stack

Reads results/ablation.json (benchmarks/ablation.py's records, one per run and condition, each
with every episode's outcome). cac's own row counts all its seeds. A failure with task score 0 never lifted the
named block (it ended in approach or grasp, or dropped it); 0.5 lifted it and did not finish.
"""
import argparse
import collections
import json
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHASES = ("approach", "grasp", "move", "drop")


def table(records, commit, condition, task=None):
    """Markdown rows per (task, setting, variant): seeds shared with cac, episodes, failures, cac's failures
    on those seeds, the failures by final phase and by task score."""
    recs = [r for r in records if r.get("commit") == commit and r["condition"] == condition
            and (task is None or r["task"] == task)]
    seeds = collections.defaultdict(set)
    for r in recs:
        seeds[(r["task"], r["kind"], r["variant"])].add(r["seed"])
    pick = lambda key, keep: [r for r in recs if (r["task"], r["kind"], r["variant"]) == key and r["seed"] in keep]
    fails = lambda key, keep: [o for r in pick(key, keep) for o in r["outcomes"] if not o["success"]]
    lines = ["| task | setting | variant | seeds | episodes | failures | cac's, same episodes | " + " | ".join(PHASES)
             + " | score 0 | score 0.5 |", "|---|---|---|---|---|---|---|" + "---|" * len(PHASES) + "---|---|"]
    for (t, k, v) in sorted(seeds, key=lambda key: (key[0], key[1], key[2] != "cac", key[2])):
        shared = seeds[(t, k, v)] & seeds.get((t, k, "cac"), set())
        failed = fails((t, k, v), shared)
        phase = collections.Counter(o.get("phase") for o in failed)      # older records carry no phase: "-"
        score = collections.Counter(float(o["task_score"]) for o in failed)
        lines.append(f"| {t} | {k} | {v} | {len(shared)} | {sum(r['episodes'] for r in pick((t, k, v), shared))} | "
                     f"{len(failed)} | " + ("-" if v == "cac" else str(len(fails((t, k, "cac"), shared)))) + " | "
                     + " | ".join(str(phase[p]) if None not in phase else "-" for p in PHASES)
                     + f" | {score[0.0]} | {score[0.5]} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--commit", required=True, help="the records' commit (e.g. 0e565cc)")
    ap.add_argument("--condition", default="Clean", help="a suite condition, capitalised as recorded (Clean, Light, ...)")
    ap.add_argument("--task", default=None, help="one task only (stack or pick_place)")
    ap.add_argument("--results", default=os.path.join(ROOT, "results", "ablation.json"), help="the records")
    args = ap.parse_args(argv)
    records = json.load(open(args.results))
    if not any(r.get("commit") == args.commit and r["condition"] == args.condition for r in records):
        raise SystemExit(f"no records of condition {args.condition!r} at commit {args.commit} in {args.results}")
    print(table(records, args.commit, args.condition, args.task))


if __name__ == "__main__":
    main()
