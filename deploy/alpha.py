#!/usr/bin/env python3
"""The paper's initialisation experiment (App. "Different model initialization") on a study folder
of Tandems started from w = (1 - alpha) * w_Active + alpha * w_own (issue 28, item 5).

    .deps/venv/bin/python deploy/alpha.py runs/studies/toy-maze-alpha [--out docs/data/toy-maze-alpha/alpha.md]

Reads <study>/<task>/seed<S>/{active,tandem-mix_<alpha>}/ (metrics.jsonl, summary.json; and
checkpoint/weights.safetensors where the run folder still has it) and prints, as Markdown:
- per alpha: the final score (the last evaluation's mean return) per seed and as mean +- std,
  and the Active - Tandem difference with a 95% bootstrap CI over seeds (paired by seed);
- the control, per seed: whether the alpha = 0 Tandem equals the Active: its final weights
  byte for byte (sha256 of weights.safetensors), every train line's losses and every evaluation.
"""
import argparse
import hashlib
import json
import pathlib

import numpy as np

import metrics

RESAMPLES = 10_000
SEED = {True: "the Active's", False: "its own"}


def lines(path):
    return metrics.read(path)


def alpha_of(name):
    """`tandem-mix_0_01` -> 0.01, `tandem-mix_0-active` (the Active's seed) -> 0.0; `active` -> None."""
    if not name.startswith("tandem-mix_"):
        return None
    return float(name.removeprefix("tandem-mix_").removesuffix("-active").replace("_", ".", 1).replace("_", ""))


def control(name):
    """Whether the learner ran with the Active's seed (`seed=active`)."""
    return name.endswith("-active")


def weights_sha(folder):
    w = folder / "checkpoint" / "weights.safetensors"
    return hashlib.sha256(w.read_bytes()).hexdigest()[:16] if w.exists() else None


def train_losses(metrics):
    return [(m["updates"], {k: v for k, v in m.items() if k.startswith("loss/")}) for m in metrics if m.get("kind") == "train"]


def evals(metrics):
    return [(m["env_steps"], m.get("return_mean")) for m in metrics if m.get("kind") == "eval"]


def versus_active(active, other):
    """Table cells: final weights, train lines and evaluations of `other` against the Active's."""
    a_m, o_m = lines(active / "metrics.jsonl"), lines(other / "metrics.jsonl")
    wa, wo = weights_sha(active), weights_sha(other)
    weights = "not in this folder" if wa is None or wo is None else f"{wa} / {wo} ({'equal' if wa == wo else 'differ'})"
    ta, to = dict(train_losses(a_m)), dict(train_losses(o_m))
    common = sorted(set(ta) & set(to))
    first = next((u for u in common if ta[u] != to[u]), None)
    train = f"{len(common)} of {len(to)} lines, all equal" if first is None else f"differ from update {first}"
    ea, eo = [r for _, r in evals(a_m)], [r for _, r in evals(o_m)]
    ev = "equal" if ea == eo else f"differ: {ea} vs {eo}"
    return f"{weights} | {train} | {ev} |"


def ci(diffs, rng):
    d = np.asarray(diffs, dtype=float)
    means = d[rng.integers(0, len(d), size=(RESAMPLES, len(d)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("study", type=pathlib.Path)
    ap.add_argument("--out", type=pathlib.Path)
    args = ap.parse_args()
    runs = {}  # seed -> {learner: folder}
    for summary in sorted(args.study.glob("*/seed*/*/summary.json")):
        if not json.loads(summary.read_text()).get("finished"):
            continue
        seed = int(summary.parent.parent.name.removeprefix("seed"))
        runs.setdefault(seed, {})[summary.parent.name] = summary.parent
    seeds = sorted(s for s, r in runs.items() if "active" in r)
    if not seeds:
        raise SystemExit(f"{args.study}: no finished Active under <task>/seed<S>/active/summary.json")
    final = {s: {n: json.loads((f / "summary.json").read_text())["final_eval"] for n, f in runs[s].items()} for s in seeds}
    names = sorted({n for s in seeds for n in runs[s] if alpha_of(n) is not None}, key=lambda n: (alpha_of(n), not control(n)))
    rng = np.random.default_rng(0)
    out = [f"Study `{args.study}`, seeds {seeds}.", "", "| learner | α | seed | final score per seed | mean ± std | Active − it, 95% CI |", "|---|---|---|---|---|---|"]
    act = [final[s]["active"] for s in seeds]
    out.append(f"| active | — | the experiment's | {', '.join(f'{v:.3f}' for v in act)} | {np.mean(act):.3f} ± {np.std(act):.3f} | — |")
    for name in names:
        a = alpha_of(name)
        got = [s for s in seeds if name in final[s]]
        v = [final[s][name] for s in got]
        d = [final[s]["active"] - final[s][name] for s in got]
        lo, hi = ci(d, rng)
        out.append(f"| {name} | {a:g} | {SEED[control(name)]} | {', '.join(f'{x:.3f}' for x in v)} | {np.mean(v):.3f} ± {np.std(v):.3f} | {np.mean(d):+.3f} [{lo:+.3f}, {hi:+.3f}] |")
    out += ["", "α = 0 against the Active, per seed (the control: the Active's seed and thread count):", "", "| seed | learner | final weights (sha256) Active / it | train lines equal | evaluations equal |", "|---|---|---|---|---|"]
    for s in seeds:
        zeros = sorted((n for n in runs[s] if alpha_of(n) == 0.0), key=lambda n: not control(n))
        out += [f"| {s} | {n} | {versus_active(runs[s]['active'], runs[s][n])}" for n in zeros]
    text = "\n".join(out) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
