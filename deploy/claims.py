#!/usr/bin/env python3
"""The paper's qualitative claims, checked on a study's run folder (issue 28's measurement).

    .deps/venv/bin/python deploy/claims.py runs/studies/toy-maze [--out docs/data/toy-maze-claims.md]

Reads the metrics.jsonl of every learner that finished (its summary.json says `finished: true`;
<study>/<task>/seed<S>/<learner>/) and prints,
as Markdown:
- per regime: the final score (the last evaluation's mean return) as mean ± std over seeds, its
  eval world-model loss, largest OOD ratio, value error and self-generated share;
- per offline regime: Active − offline final score, with a 95% bootstrap CI over seeds (paired:
  the same seed's Active; 10,000 resamples of the seeds, fixed generator seed);
- the claims table: each claim *seen*, *not seen* or *contradicted*, with its numbers. A
  difference counts as seen when its CI lies above 0, contradicted when it lies below, and not
  seen otherwise.
"""
import argparse
import json
import pathlib

import numpy as np

import metrics

ACTIVE = "active"
RESAMPLES = 10_000


def evals(path):
    return metrics.read(path, "eval")


def load(study):
    """{learner: {seed: [eval lines]}} over every task folder of the study."""
    runs = {}
    for metrics in sorted(study.glob("*/seed*/*/metrics.jsonl")):
        learner, seed = metrics.parent.name, int(metrics.parent.parent.name.removeprefix("seed"))
        summary = metrics.parent / "summary.json"
        if not summary.exists() or not json.loads(summary.read_text()).get("finished"):
            continue  # still running, or stopped short of its end: its last evaluation is no final score
        e = evals(metrics)
        if e:
            runs.setdefault(learner, {})[seed] = e
    return runs


def final(e, key="return_mean"):
    return e[-1].get(key)


def bootstrap(diffs, rng):
    d = np.asarray(diffs, dtype=float)
    if len(d) < 2:
        return float(d.mean()), float("nan"), float("nan")
    means = d[rng.integers(0, len(d), size=(RESAMPLES, len(d)))].mean(axis=1)
    return float(d.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def verdict(mean, lo, hi):
    if np.isnan(lo):
        return "not seen"
    return "seen" if lo > 0 else "contradicted" if hi < 0 else "not seen"


def paired(runs, a, b, value):
    """value(a's evals) − value(b's evals) for every seed both have."""
    seeds = sorted(set(runs.get(a, {})) & set(runs.get(b, {})))
    return [value(runs[a][s]) - value(runs[b][s]) for s in seeds], seeds


def fmt(mean, lo, hi):
    return f"{mean:+.3f} [{lo:+.3f}, {hi:+.3f}]"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("study", type=pathlib.Path)
    ap.add_argument("--out", type=pathlib.Path)
    args = ap.parse_args()
    runs = load(args.study)
    assert ACTIVE in runs, f"no Active learner under {args.study}"
    rng = np.random.default_rng(0)
    out = []
    out.append("| regime | seeds | final score | eval WM loss (last) | max OOD ratio | value error (last) | self-generated % |")
    out.append("|---|---|---|---|---|---|---|")
    for learner in sorted(runs, key=lambda l: (l != ACTIVE, l)):
        per = runs[learner]
        scores = [final(e) for e in per.values()]
        wm = [final(e, "eval_wm") for e in per.values() if final(e, "eval_wm") is not None]
        ood = [max((m.get("ood_ratio") or 0) for m in e) for e in per.values()]
        verr = [final(e, "value_error") for e in per.values() if final(e, "value_error") is not None]
        pct = [final(e, "self_generated_pct") or 0 for e in per.values()]
        out.append(
            f"| {learner} | {len(per)} | {np.mean(scores):.3f} ± {np.std(scores):.3f} | {np.mean(wm):.3f} | {np.mean(ood):.2f} "
            f"(max {np.max(ood):.2f}) | {np.mean(verr):+.3f} | {np.mean(pct):.1f} |"
        )
    out.append("")
    out.append("Active − offline final score, 95% bootstrap CI over seeds (paired by seed):")
    out.append("")
    out.append("| offline regime | Active − it | seeds |")
    out.append("|---|---|---|")
    diffs = {}
    for learner in sorted(l for l in runs if l != ACTIVE):
        d, seeds = paired(runs, ACTIVE, learner, final)
        diffs[learner] = bootstrap(d, rng)
        out.append(f"| {learner} | {fmt(*diffs[learner])} | {seeds} |")
    out.append("")

    claims = []

    def claim(text, stats, extra=""):
        claims.append(f"| {text} | {verdict(*stats)} | {fmt(*stats)}{extra} |")

    for name in ["passive", "tandem"]:
        if name in diffs:
            claim(f"{name.capitalize()} ends below the Active (Active − {name})", diffs[name])
    if "passive" in runs and "tandem" in runs:
        d, _ = paired(runs, "passive", "tandem", final)
        claim("Tandem is worst: below Passive (Passive − Tandem)", bootstrap(d, rng))
    for name in ["passive", "tandem"]:
        if name in runs:
            d, _ = paired(runs, name, ACTIVE, lambda e: np.mean([m["eval_wm"] for m in e if m.get("eval_wm") is not None]))
            claim(f"{name.capitalize()}'s world-model loss on its eval episodes is above the Active's (mean over evaluations, {name} − Active)", bootstrap(d, rng))
    if "passive" in runs:
        early = lambda e: np.mean([m["return_mean"] for m in e[: max(1, len(e) // 2)]])
        d, _ = paired(runs, "passive", ACTIVE, early)
        claim("Passive learns faster early (mean score over the first half of the evaluations, Passive − Active)", bootstrap(d, rng))
    auto = next((l for l in runs if "ood" in l), None)
    if auto and "passive" in runs:
        d, _ = paired(runs, auto, "passive", final)
        pct = np.mean([final(e, "self_generated_pct") or 0 for e in runs[auto].values()])
        claim(f"Passive+auto ({auto}) recovers: above Passive ({auto} − passive)", bootstrap(d, rng), f"; self-generated {pct:.1f} % of the dataset")
    degraded = [l for l in diffs if l != ACTIVE and diffs[l][1] > 0]
    offline_ood = {l: max(max((m.get("ood_ratio") or 0) for m in e) for e in runs[l].values()) for l in runs if l != ACTIVE}
    if degraded:
        above = [l for l in degraded if offline_ood[l] > 1.35]
        claims.append(f"| The OOD ratio passes 1.35 where agents degrade | {'seen' if len(above) == len(degraded) else 'not seen'} | degraded: {degraded}; their largest OOD ratios: {[round(offline_ood[l], 2) for l in degraded]} |")
    else:
        largest = max(offline_ood.values()) if offline_ood else float("nan")
        claims.append(f"| The OOD ratio passes 1.35 where agents degrade | not seen (no regime degraded) | largest offline OOD ratio {largest:.2f} |")
    out.append("| claim (paper Sec. 4, 5.2) | verdict | numbers (mean [95% CI]) |")
    out.append("|---|---|---|")
    out.extend(claims)
    text = "\n".join(out) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
