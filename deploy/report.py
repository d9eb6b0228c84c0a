"""Figures and the Markdown summary of a study, from the tables `tandem report` writes.

    python deploy/report.py STUDY_DIR/report

Reads evals.csv (one row per evaluation) and runs.csv (one row per learner run) and writes, per
task, curves-<task>.png/.svg (episode score, world-model loss on the eval trajectories, OOD ratio
with the paper's 1.35 threshold, value error; mean and +-1 std over seeds against env steps),
self_generated.png/.svg (the share of self-generated data of each collecting learner, per task)
and summary.md (final score per learner and task, mean +- std over seeds, and the mean across
tasks normalised by the Active's score on each task).
"""
import csv
import math
import pathlib
import sys
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

PANELS = [
    ("return_mean", "episode score"),
    ("eval_wm", "world-model loss on eval trajectories"),
    ("ood_ratio", "OOD ratio"),
    ("value_error", "value error (value − MC return)"),
]
OOD_THRESHOLD = 1.35


def label(learner):
    """A reader's name for a learner id: passive-ood_1_35 -> Passive+auto (ood:1.35)."""
    base, _, rest = learner.partition("-")
    names = {"active": "Active", "tandem": "Tandem", "tandem_same_wm": "Tandem_sameWM", "passive": "Passive", "passive_same_wm": "Passive_sameWM"}
    name = names.get(base, base)
    parts = rest.split("-") if rest else []
    for p in parts:
        if p.startswith("ood_"):
            name += "+auto (ood:" + p[4:].replace("_", ".") + ")"
        elif p.startswith("fixed_"):
            name += "+fixed (" + p[6:] + ")"
        elif p == "same":
            name += " (same init)"
        else:
            name += " (" + p + ")"
    return name


def number(s):
    try:
        return float(s)
    except (TypeError, ValueError):
        return math.nan


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def order(learners):
    rank = {"active": 0, "tandem": 1, "tandem_same_wm": 2, "passive": 3, "passive_same_wm": 4}
    return sorted(learners, key=lambda l: (rank.get(l.partition("-")[0], 9), l))


def save(fig, out, stem):
    """Writes `fig` as out/<stem>.png and .svg and closes it."""
    for ext in ("png", "svg"):
        fig.savefig(out / f"{stem}.{ext}", dpi=120)
    plt.close(fig)


def curves(out, task, rows):
    by_learner = defaultdict(lambda: defaultdict(list))
    for r in rows:
        by_learner[r["learner"]][r["seed"]].append(r)
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.6))
    for learner in order(by_learner):
        seeds = [sorted(v, key=lambda r: number(r["env_steps"])) for v in by_learner[learner].values()]
        n = min(len(s) for s in seeds)
        if n == 0:
            continue
        steps = np.array([[number(r["env_steps"]) for r in s[:n]] for s in seeds]).mean(0)
        for ax, (key, title) in zip(axes, PANELS):
            vals = np.array([[number(r.get(key)) for r in s[:n]] for s in seeds], dtype=float)
            if np.all(np.isnan(vals)):
                continue
            mean, std = np.nanmean(vals, 0), np.nanstd(vals, 0)
            line, = ax.plot(steps, mean, label=f"{label(learner)} (n={len(seeds)})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2, color=line.get_color())
    for ax, (key, title) in zip(axes, PANELS):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        if key == "ood_ratio":
            ax.axhline(OOD_THRESHOLD, color="k", ls="--", lw=1, label=f"threshold {OOD_THRESHOLD}")
    handles, labels = axes[-1].get_legend_handles_labels()
    h2, l2 = axes[2].get_legend_handles_labels()
    for h, l in zip(h2, l2):
        if l not in labels:
            handles.append(h)
            labels.append(l)
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), fontsize=9, frameon=False)
    fig.suptitle(f"{task}: mean ± 1 std over seeds", fontsize=11)
    fig.tight_layout(rect=(0, 0.12, 1, 0.95))
    save(fig, out, f"curves-{task.replace('/', '-')}")


def self_generated(out, runs):
    shares = defaultdict(lambda: defaultdict(list))
    for r in runs:
        if number(r.get("collections")) > 0:
            shares[r["task"]][r["learner"]].append(number(r["self_generated_pct"]))
    if not shares:
        return
    tasks = sorted(shares)
    learners = order({l for t in tasks for l in shares[t]})
    fig, ax = plt.subplots(figsize=(max(4, 1.6 * len(tasks) * len(learners)), 3.6))
    width = 0.8 / len(learners)
    for i, l in enumerate(learners):
        means = [np.nanmean(shares[t][l]) if shares[t][l] else 0 for t in tasks]
        stds = [np.nanstd(shares[t][l]) if shares[t][l] else 0 for t in tasks]
        ax.bar(np.arange(len(tasks)) + i * width, means, width, yerr=stds, label=label(l), capsize=3)
    ax.set_xticks(np.arange(len(tasks)) + width * (len(learners) - 1) / 2, tasks)
    ax.set_ylabel("self-generated data (% of its dataset)")
    ax.set_title("share of self-generated data at the end (mean ± 1 std over seeds)", fontsize=10)
    ax.legend(fontsize=9, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    save(fig, out, "self_generated")


def final_score(run, evals):
    f = number(run.get("final_eval"))
    if not math.isnan(f):
        return f
    mine = [e for e in evals if e["learner"] == run["learner"] and e["seed"] == run["seed"] and e["task"] == run["task"]]
    return number(max(mine, key=lambda e: number(e["env_steps"]))["return_mean"]) if mine else math.nan


def summary(out, runs, evals):
    scores = defaultdict(lambda: defaultdict(list))
    for r in runs:
        scores[r["learner"]][r["task"]].append(final_score(r, evals))
    tasks = sorted({r["task"] for r in runs})
    active = {t: np.nanmean(scores["active"][t]) if scores["active"][t] else math.nan for t in tasks}
    lines = [
        "| learner | " + " | ".join(tasks) + " | normalised mean |",
        "|---|" + "---|" * len(tasks) + "---|",
    ]
    for l in order(scores):
        cells, normed = [], []
        for t in tasks:
            v = [x for x in scores[l][t] if not math.isnan(x)]
            cells.append(f"{np.mean(v):.3f} ± {np.std(v):.3f} (n={len(v)})" if v else "–")
            if v and active[t] and not math.isnan(active[t]):
                normed.append(np.mean(v) / active[t])
        cells.append(f"{np.mean(normed):.2f}" if normed else "–")
        lines.append(f"| {label(l)} | " + " | ".join(cells) + " |")
    text = (
        "# Final episode scores\n\n"
        "Mean ± 1 std over seeds of each learner's last evaluation; the normalised mean divides each\n"
        "task's score by the Active's mean score on that task (tasks where the Active scored 0 are left out).\n\n"
        + "\n".join(lines)
        + "\n"
    )
    p = out / "summary.md"
    p.write_text(text)
    return p, text


def main(out):
    evals, runs = read(out / "evals.csv"), read(out / "runs.csv")
    for task in sorted({r["task"] for r in evals}):
        curves(out, task, [r for r in evals if r["task"] == task])
    self_generated(out, runs)
    _, text = summary(out, runs, evals)
    # The table for the terminal; `tandem report` lists the files after it.
    print(text)


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1]))
