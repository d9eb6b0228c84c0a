"""Curves and a table of a `deploy/regimes` run: score, world-model loss on eval trajectories
and OOD ratio against env steps, mean and ±1 std over seeds, per learner.

    python deploy/plot_regimes.py RUN_DIR   ->  RUN_DIR/regimes.png, RUN_DIR/regimes.json
"""
import json
import pathlib
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import metrics  # noqa: E402

FIXED = [("active", "Active"), ("tandem", "Tandem"), ("passive", "Passive")]
PANELS = [("return_mean", "episode score"), ("eval_wm", "world-model loss (eval)"), ("ood_ratio", "OOD ratio")]


def evals(path):
    return metrics.read(path, "eval")


def learners(seeds):
    """The fixed regimes, then each Passive-with-interaction learner (pauto, pauto2, …) labelled
    by its schedule (`<id>.interact.json`, written by deploy/regimes)."""
    found = list(FIXED)
    ids = sorted({p.name for s in seeds for p in s.glob("pauto*") if p.is_dir()})
    for i in ids:
        label = "Passive+auto (ood:1.35)" if i == "pauto" else i
        for s in seeds:
            f = s / f"{i}.interact.json"
            if f.exists():
                sched = json.loads(f.read_text())[i]
                label = f"Passive+auto ({sched})" if sched.startswith("ood") else f"Passive+fixed ({sched})"
        found.append((i, label))
    return found


def main(run_dir):
    seeds = sorted(p for p in run_dir.glob("seed*") if p.is_dir())
    fig, axes = plt.subplots(1, len(PANELS), figsize=(15, 4))
    table = {}
    for learner, label in learners(seeds):
        runs = [evals(s / learner / "metrics.jsonl") for s in seeds if (s / learner / "metrics.jsonl").exists()]
        if not runs:
            continue
        n = min(len(r) for r in runs)
        steps = np.array([[e["env_steps"] for e in r[:n]] for r in runs]).mean(0)
        for ax, (key, title) in zip(axes, PANELS):
            vals = np.array([[np.nan if e.get(key) is None else e[key] for e in r[:n]] for r in runs], dtype=float)
            mean, std = np.nanmean(vals, 0), np.nanstd(vals, 0)
            ax.plot(steps, mean, label=label)
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
            ax.set_title(title)
            ax.set_xlabel("env steps")
        summaries = [json.loads((s / f"{learner}.json").read_text().splitlines()[-1]) for s in seeds if (s / f"{learner}.json").exists()]
        finals = [r[-1] for r in runs]
        eval_share = [sum(e["eval_seconds"] for e in r) / max(s["seconds"], 1e-9) for r, s in zip(runs, summaries)]
        table[label] = {
            "seeds": len(runs),
            "final_score": [f["return_mean"] for f in finals],
            "final_eval_wm": [f.get("eval_wm") for f in finals],
            "final_ood_ratio": [f.get("ood_ratio") for f in finals],
            "updates": [s["updates"] for s in summaries],
            "final_env_steps": [f["env_steps"] for f in finals],
            "collections": [s["collections"] for s in summaries],
            "self_generated_pct": [f.get("self_generated_pct") for f in finals],
            "eval_time_share": eval_share,
            "seconds": [s["seconds"] for s in summaries],
        }
    axes[2].axhline(1.0, color="grey", lw=0.5)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(run_dir / "regimes.png", dpi=100)
    (run_dir / "regimes.json").write_text(json.dumps(table, indent=1))
    print(json.dumps(table))


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1]))
