"""The statistics protocol every comparison here follows: the training seed is the unit.

A training seed gives every variant of a comparison the same demos, tokenizer, episode seeds and
flow noise, so two variants pair seed by seed. The headline of a difference is the mean of the
per-seed differences with a Student-t interval over the seeds (`seed_t_interval`); beside it, a
bootstrap that resamples seeds and episodes jointly for both variants (`paired_difference`), which
is too narrow with two or three seeds. Records are results/*.json rows of one (run, condition):
their per-episode outcomes, ordered by episode seed, are what every function here reads.
"""
import numpy as np

from eval import DIMENSIONS


def table(records, condition):
    """{(task, variant, kind): {seed: outcomes as a 0/1 array ordered by episode seed}}."""
    out = {}
    for r in records:
        if r["condition"] == condition:
            ok = [o["success"] for o in sorted(r["outcomes"], key=lambda o: o["seed"])]
            out.setdefault((r["task"], r["variant"], r["kind"]), {})[r["seed"]] = np.array(ok, float)
    return out


def paired_difference(a, b, boots=4000, rng=None):
    """a, b: {training seed: 0/1 outcomes over the same episode seeds}. The mean of a - b over
    their shared seeds and episodes, and a 95% bootstrap interval that resamples training
    seeds and episodes, jointly for both (the pairing)."""
    rng = rng or np.random.default_rng(0)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    d = np.stack([a[s] - b[s] for s in seeds])                                # (seeds, episodes)
    reps = [d[rng.integers(len(seeds), size=len(seeds))][:, rng.integers(d.shape[1], size=d.shape[1])].mean()
            for _ in range(boots)]
    lo, hi = np.percentile(reps, [2.5, 97.5])
    return float(d.mean()), float(lo), float(hi), len(seeds)


# Two-sided 95% quantiles of Student's t by degrees of freedom (n - 1 for n training seeds).
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
        11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110, 18: 2.101, 19: 2.093, 20: 2.086}


def seed_t_interval(a, b):
    """The headline interval: the training seed is the unit. a, b: {training seed: outcomes over
    the same episodes}; per shared seed the mean of a - b, then their mean with a 95% Student-t
    interval (n - 1 degrees of freedom). With 2-3 seeds a bootstrap over seeds can draw only 3
    or 10 seed sets and comes out too narrow. Returns (mean, lo, hi, n), lo = hi = nan for one seed."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    d = np.array([(a[s] - b[s]).mean() for s in seeds])                       # (seeds,)
    if len(d) < 2:
        return float(d.mean()), float("nan"), float("nan"), 1
    half = T975.get(len(d) - 1, 1.96) * d.std(ddof=1) / np.sqrt(len(d))
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half), len(d)


def fmt_interval(res, digits=1):
    """'+1.2% [-0.3%, +2.7%]' from (mean, lo, hi, n); the interval left out where it is nan."""
    mean, lo, hi = res[:3]
    f = lambda v: f"{v:+.{digits}%}"
    return f(mean) + ("" if np.isnan(lo) else f" [{f(lo)}, {f(hi)}]")


def seed_outcomes(per, key, c):
    """{training seed: outcomes} of row `key` under condition c; "Avg.": the seven dimensions'
    episodes side by side, per seed that ran all seven."""
    if c != "Avg.":
        return per[c].get(key, {})
    return {s: np.concatenate([per[d][key][s] for d in DIMENSIONS]) for s in per["Camera"].get(key, {})
            if all(s in per[d].get(key, {}) for d in DIMENSIONS)}


def suite_averages(per, key):
    """The paper's Avg. (the mean over the seven dimensions, as many episodes each) per training seed of `key`."""
    return [v.mean() for v in seed_outcomes(per, key, "Avg.").values()]
