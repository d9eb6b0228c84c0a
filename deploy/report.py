"""Figures and the Markdown summary of a study, from the tables `tandem report` writes.

    python deploy/report.py STUDY_DIR/report

Reads evals.csv (one row per evaluation) and runs.csv (one row per learner run) and writes, per
task, curves-<task>.png/.svg (episode score, world-model loss on the eval trajectories, OOD ratio
with the paper's 1.35 threshold, value error; mean and +-1 std over seeds against env steps),
self_generated.png/.svg (the share of self-generated data of each collecting learner, per task)
summary.md (final score per learner and task, mean +- std over seeds, and the mean across
tasks normalised by the Active's score on each task) and, for each dmc/point_mass_maze or toy/maze
experiment, maze-<task>-seed<S>.png/.svg: each final agent's path from the same start over the
replay buffer's visitation counts and coloured by the world model's loss (the paper's toy
figures; on toy/maze the grid's cells), and
calibration.png/.svg/.md: the imagination OOD ratio against the OOD ratio at every evaluation,
their correlation, and the offline threshold that fires as often as the online 1.35.
"""
import csv
import json
import math
import pathlib
import sys
from collections import defaultdict

import matplotlib
import matplotlib.colors
import matplotlib.patches

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import metrics  # noqa: E402

# Text in the SVGs stays text (searchable, editable), not outlines.
plt.rcParams["svg.fonttype"] = "none"

PANELS = [
    ("return_mean", "episode score"),
    ("eval_wm", "world-model loss on eval trajectories"),
    ("ood_ratio", "OOD ratio"),
    ("value_error", "value error (value − MC return)"),
]
OOD_THRESHOLD = 1.35
# Beside the score for tasks whose evaluations carry it (Metaworld: the paper's metric).
SUCCESS_PANEL = ("success_rate", "success rate (episodes with a success)")


def label(learner):
    """A reader's name for a learner id: passive-ood_1_35 -> Passive+auto (ood:1.35)."""
    base, _, rest = learner.partition("-")
    names = {"active": "Active", "tandem": "Tandem", "tandem_same_wm": "Tandem_sameWM", "passive": "Passive", "passive_same_wm": "Passive_sameWM"}
    name = names.get(base, base)
    parts = rest.split("-") if rest else []
    for p in parts:
        if p.startswith("ood_"):
            name += "+auto (ood:" + p[4:].replace("_", ".") + ")"
        elif p.startswith("offline_"):
            name += "+offline (imag:" + p[8:].replace("_", ".") + ")"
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


def check_evals(path, rows):
    """evals.csv holds a column per key of the learners' eval lines (metrics.py's schema): the
    required ones must all be there, or the table came from another version of `tandem report`."""
    if not rows:
        return
    missing = sorted(set(metrics.KINDS["eval"]) - set(rows[0]))
    if missing:
        sys.exit(f"report.py: {path} lacks the eval columns {missing}: run `tandem report` again to rewrite it")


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
    panels = list(PANELS)
    if any(not math.isnan(number(r.get(SUCCESS_PANEL[0]))) for r in rows):
        panels.insert(1, SUCCESS_PANEL)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
    for learner in order(by_learner):
        seeds = [sorted(v, key=lambda r: number(r["env_steps"])) for v in by_learner[learner].values()]
        n = min(len(s) for s in seeds)
        if n == 0:
            continue
        steps = np.array([[number(r["env_steps"]) for r in s[:n]] for s in seeds]).mean(0)
        for ax, (key, title) in zip(axes, panels):
            vals = np.array([[number(r.get(key)) for r in s[:n]] for s in seeds], dtype=float)
            if np.all(np.isnan(vals)):
                continue
            mean, std = np.nanmean(vals, 0), np.nanstd(vals, 0)
            line, = ax.plot(steps, mean, label=f"{label(learner)} (n={len(seeds)})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2, color=line.get_color())
    for ax, (key, title) in zip(axes, panels):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        if key == "ood_ratio":
            ax.axhline(OOD_THRESHOLD, color="k", ls="--", lw=1, label=f"threshold {OOD_THRESHOLD}")
        if key == SUCCESS_PANEL[0]:
            ax.set_ylim(-0.05, 1.05)
    handles, labels = axes[-1].get_legend_handles_labels()
    h2, l2 = axes[[k for k, _ in panels].index("ood_ratio")].get_legend_handles_labels()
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


# dmc/point_mass_maze's arena (actor/assets/point_mass_maze.xml): ±0.3, the cross of walls
# maze_x and maze_y through the centre (half-length .18, half-width .01) and the target.
MAZE_EXTENT = 0.3
MAZE_WALLS = [(-0.18, -0.01, 0.36, 0.02), (-0.01, -0.18, 0.02, 0.36)]
MAZE_TARGET = (0.15, -0.15)
MAZE_CELLS = 30


def maze_replay_positions(folder):
    """The (x, y) of every step in the Active's replay buffer (the .npz episodes `tandem report` exported)."""
    parts = [np.load(f)["vector"][:, :2] for f in sorted((folder / "replay").glob("*.npz"))]
    return np.concatenate(parts) if parts else np.zeros((0, 2))


def maze_cell(xy):
    edges = np.linspace(-MAZE_EXTENT, MAZE_EXTENT, MAZE_CELLS + 1)
    return np.clip(np.searchsorted(edges, xy, side="right") - 1, 0, MAZE_CELLS - 1)


def maze(out, folder):
    """Each final agent's path from the same start, over (top) the replay buffer's visitation counts
    per cell and (bottom) coloured by the world model's loss on each visited state: the paper's toy
    figure (Fig. 3), one column per learner."""
    steps = defaultdict(list)
    for line in (folder / "trajectories.jsonl").read_text().splitlines():
        r = json.loads(line)
        steps[r["learner"]].append(r)
    learners = order(steps)
    if not learners:
        return
    if "cell" in steps[learners[0]][0]:
        return grid_maze(out, folder, steps)
    replay = maze_replay_positions(folder)
    edges = np.linspace(-MAZE_EXTENT, MAZE_EXTENT, MAZE_CELLS + 1)
    counts, _, _ = np.histogram2d(replay[:, 0], replay[:, 1], bins=[edges, edges])
    wm_all = [r["wm"] for l in learners for r in steps[l]]
    wm_norm = matplotlib.colors.Normalize(vmin=min(wm_all), vmax=max(wm_all))
    visit_norm = matplotlib.colors.LogNorm(vmin=1, vmax=max(counts.max(), 1))
    fig, axes = plt.subplots(2, len(learners), figsize=(2.9 * len(learners) + 1.6, 6.0), squeeze=False, layout="constrained")
    for col, learner in enumerate(learners):
        path = np.array([r["position"] for r in sorted(steps[learner], key=lambda r: r["t"])])
        wm = np.array([r["wm"] for r in sorted(steps[learner], key=lambda r: r["t"])])
        cells = maze_cell(path)
        visits = counts[cells[:, 0], cells[:, 1]]
        ret = sum(r["reward"] for r in steps[learner])
        for row, ax in enumerate(axes[:, col]):
            ax.imshow(np.ma.masked_equal(counts.T, 0), origin="lower", extent=(-MAZE_EXTENT, MAZE_EXTENT) * 2, cmap="Greys", norm=visit_norm, alpha=0.35)
            for x, y, w, h in MAZE_WALLS:
                ax.add_patch(matplotlib.patches.Rectangle((x, y), w, h, color="saddlebrown"))
            ax.plot(path[:, 0], path[:, 1], color="k", lw=0.6, alpha=0.6)
            if row == 0:
                sc_visits = ax.scatter(path[:, 0], path[:, 1], c=np.maximum(visits, 1), cmap="viridis", norm=visit_norm, s=9, zorder=3)
            else:
                sc_wm = ax.scatter(path[:, 0], path[:, 1], c=wm, cmap="magma", norm=wm_norm, s=9, zorder=3)
            ax.scatter(*path[0], marker="o", s=60, facecolor="gold", edgecolor="k", zorder=4, label="start")
            ax.scatter(*MAZE_TARGET, marker="*", s=120, color="red", zorder=4, label="goal")
            ax.set_xlim(-MAZE_EXTENT, MAZE_EXTENT)
            ax.set_ylim(-MAZE_EXTENT, MAZE_EXTENT)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
        axes[0, col].set_title(f"{label(learner)}\nreturn {ret:.1f} · median visits {np.median(visits):.1f}", fontsize=9)
        axes[1, col].set_title(f"mean WM loss {wm.mean():.2f}", fontsize=9)
    axes[0, 0].set_ylabel("coloured by replay visits of the cell", fontsize=8)
    axes[1, 0].set_ylabel("coloured by world-model loss", fontsize=8)
    fig.colorbar(sc_visits, ax=list(axes[0]), label="visits of the cell in the replay buffer", shrink=0.85)
    fig.colorbar(sc_wm, ax=list(axes[1]), label="world-model loss on the state", shrink=0.85)
    axes[0, 0].legend(loc="lower left", fontsize=7, frameon=False)
    fig.suptitle(f"{folder.name}: each final agent's path from the same start (grey: all replay visits)", fontsize=10)
    save(fig, out, f"maze-{folder.name}")


# toy/maze's grid, row by row from the top (y = 0, y growing downwards): `#` wall, `.` free, `S`
# start, `G` goal. A copy of LAYOUT in actor/src/env/maze.rs: neither the learner nor deploy
# depends on the actor crate, so a JSON written by the Rust side would be a copy too, with more
# machinery; `grid_replay_cells` raises if the replay buffer visits a wall cell or the
# observation is not WIDTH * HEIGHT + 1 values, which a stale copy would show.
GRID_LAYOUT = [
    "S...#",
    ".##..",
    "..###",
    "#...#",
    "..#..",
    "#...G",
]
GRID_W, GRID_H = len(GRID_LAYOUT[0]), len(GRID_LAYOUT)


def grid_find(c):
    return next((x, y) for y, row in enumerate(GRID_LAYOUT) for x, ch in enumerate(row) if ch == c)


def grid_replay_counts(folder):
    """Visits per cell, (GRID_H, GRID_W), of every step in the Active's replay buffer (the .npz
    episodes `tandem report` exported), from the argmax of each observation's one-hot."""
    counts = np.zeros((GRID_H, GRID_W))
    walls = np.array([[ch == "#" for ch in row] for row in GRID_LAYOUT])
    for f in sorted((folder / "replay").glob("*.npz")):
        obs = np.load(f)["vector"]
        if obs.shape[1] != GRID_W * GRID_H + 1:
            raise ValueError(f"{f}: {obs.shape[1]} values per observation, toy/maze's GRID_LAYOUT has {GRID_W * GRID_H} cells + time left: update it from actor/src/env/maze.rs")
        i = obs[:, : GRID_W * GRID_H].argmax(1)
        np.add.at(counts, (i // GRID_W, i % GRID_W), 1)
    if (counts * walls).any():
        raise ValueError(f"{folder}: the replay buffer visits wall cells of GRID_LAYOUT: update it from actor/src/env/maze.rs")
    return counts


def grid_maze(out, folder, steps):
    """toy/maze (the paper's Fig. 2): each final agent's path from S through the cell centres over
    the Active's replay visits per cell (top, with each cell's count) and coloured by the world
    model's loss on each step (bottom), one column per learner; each title gives the learner, its
    return in that episode and the median replay visit count of the cells along its path."""
    learners = order(steps)
    counts = grid_replay_counts(folder)
    walls = np.array([[ch == "#" for ch in row] for row in GRID_LAYOUT])
    wm_all = [r["wm"] for l in learners for r in steps[l]]
    wm_norm = matplotlib.colors.Normalize(vmin=min(wm_all), vmax=max(wm_all))
    visit_norm = matplotlib.colors.LogNorm(vmin=1, vmax=max(counts.max(), 1))
    extent = (-0.5, GRID_W - 0.5, GRID_H - 0.5, -0.5)  # cell (x, y) centred on (x, y); row 0 on top
    fig, axes = plt.subplots(2, len(learners), figsize=(2.6 * len(learners) + 1.8, 6.6), squeeze=False, layout="constrained")
    for col, learner in enumerate(learners):
        rows = sorted(steps[learner], key=lambda r: r["t"])
        path = np.array([r["cell"] for r in rows], dtype=float)
        wm = np.array([r["wm"] for r in rows])
        cells = path.astype(int)
        visits = counts[cells[:, 1], cells[:, 0]]
        ret = sum(r["reward"] for r in rows)
        for row, ax in enumerate(axes[:, col]):
            if row == 0:
                heat = ax.imshow(np.ma.masked_equal(counts, 0), extent=extent, cmap="YlGnBu", norm=visit_norm)
                for (y, x), n in np.ndenumerate(counts):
                    if not walls[y, x]:
                        dark = n >= 1 and visit_norm(n) > 0.6
                        ax.text(x + 0.45, y + 0.45, f"{n:.0f}", ha="right", va="bottom", fontsize=6, color="white" if dark else "dimgrey")
                # The line hides an agent's returns to a cell: how many of its steps each took.
                stays = defaultdict(int)
                for x, y in cells:
                    stays[(x, y)] += 1
                for (x, y), k in stays.items():
                    if k > 1:
                        ax.text(x - 0.45, y - 0.45, f"×{k}", ha="left", va="top", fontsize=7, color="crimson", fontweight="bold", zorder=7)
            else:
                ax.imshow(np.ma.masked_equal(counts, 0), extent=extent, cmap="Greys", norm=visit_norm, alpha=0.3)
            ax.imshow(np.ma.masked_equal(walls, 0), extent=extent, cmap=matplotlib.colors.ListedColormap(["#3b2f2f"]), vmin=0, vmax=1)
            for k in range(GRID_W + 1):
                ax.axvline(k - 0.5, color="lightgrey", lw=0.5)
            for k in range(GRID_H + 1):
                ax.axhline(k - 0.5, color="lightgrey", lw=0.5)
            ax.plot(path[:, 0], path[:, 1], color="crimson" if row == 0 else "k", lw=2.0 if row == 0 else 0.8, alpha=0.85, zorder=3)
            if row == 1:
                sc_wm = ax.scatter(path[:, 0], path[:, 1], c=wm, cmap="magma", norm=wm_norm, s=28, edgecolor="k", linewidth=0.3, zorder=4)
            ax.text(*grid_find("G"), "G", ha="center", va="center", fontsize=9, fontweight="bold", color="darkgreen", zorder=5)
            ax.scatter(*path[0], marker="o", s=90, facecolor="gold", edgecolor="k", zorder=6, label="start")
            ax.scatter(*path[-1], marker="X", s=90, facecolor="white", edgecolor="k", zorder=6, label="end")
            ax.set_xlim(-0.5, GRID_W - 0.5)
            ax.set_ylim(GRID_H - 0.5, -0.5)
            ax.set_aspect("equal")
            ax.set_xticks(range(GRID_W))
            ax.set_yticks(range(GRID_H))
            ax.tick_params(labelsize=6, length=0)
        axes[0, col].set_title(f"{label(learner)}\nreturn {ret:.1f} · {len(rows) - 1} steps · median visits {np.median(visits):.0f}", fontsize=9)
        axes[1, col].set_title(f"mean WM loss {wm.mean():.2f}", fontsize=9)
    axes[0, 0].set_ylabel("y (path over the replay visits per cell)", fontsize=8)
    axes[1, 0].set_ylabel("y (path coloured by world-model loss)", fontsize=8)
    fig.colorbar(heat, ax=list(axes[0]), label="visits of the cell in the Active's replay buffer", shrink=0.85)
    fig.colorbar(sc_wm, ax=list(axes[1]), label="world-model loss on the step", shrink=0.85)
    axes[0, 0].legend(loc="lower left", fontsize=7, framealpha=0.8)
    fig.suptitle(f"{folder.name}: each final agent's path from S ({counts.sum():.0f} replay steps; walls dark)", fontsize=10)
    save(fig, out, f"maze-{folder.name}")


def calibration(out, evals):
    """The offline trigger's signal against the online one: at every evaluation that has both, the
    OOD ratio (4 evaluation episodes) and the imagination ratio (no env interaction). Writes
    calibration.png/.svg (one against the other, per learner, with the thresholds) and
    calibration.md: their correlation, how often the online trigger's 1.35 fires, and the
    imagination-ratio threshold that fires as often."""
    pairs = [(r, number(r.get("ood_ratio")), number(r.get("imag_ratio"))) for r in evals]
    pairs = [(r, o, i) for r, o, i in pairs if not (math.isnan(o) or math.isnan(i))]
    if len(pairs) < 3:
        return None
    ood = np.array([o for _, o, _ in pairs])
    imag = np.array([i for _, _, i in pairs])
    pearson = float(np.corrcoef(ood, imag)[0, 1])
    rank = lambda v: np.argsort(np.argsort(v)).astype(float)  # noqa: E731
    spearman = float(np.corrcoef(rank(ood), rank(imag))[0, 1])
    fires = float(np.mean(ood > OOD_THRESHOLD))
    # The threshold above which the same share of evaluations lies (none fire: above the largest).
    matched = float(np.quantile(imag, 1.0 - fires)) if fires > 0 else float(imag.max())
    fig, ax = plt.subplots(figsize=(5.6, 4.4))
    for learner in order({r["learner"] for r, _, _ in pairs}):
        mine = [(o, i) for r, o, i in pairs if r["learner"] == learner]
        ax.scatter([i for _, i in mine], [o for o, _ in mine], s=16, alpha=0.75, label=label(learner))
    ax.axhline(OOD_THRESHOLD, color="k", ls="--", lw=1, label=f"online threshold {OOD_THRESHOLD}")
    ax.axvline(matched, color="tab:red", ls=":", lw=1.2, label=f"matched offline threshold {matched:.3f}")
    ax.set_xlabel("imagination OOD ratio (no env interaction)")
    ax.set_ylabel("OOD ratio (evaluation episodes)")
    ax.set_title(f"at every evaluation: Pearson {pearson:.2f}, Spearman {spearman:.2f} (n={len(pairs)})", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    save(fig, out, "calibration")
    text = (
        "# Calibration of the offline trigger\n\n"
        f"Evaluations with both ratios: {len(pairs)} (every learner of the study).\n\n"
        "| measure | value |\n|---|---|\n"
        f"| Pearson correlation, OOD ratio vs imagination ratio | {pearson:.3f} |\n"
        f"| Spearman rank correlation | {spearman:.3f} |\n"
        f"| evaluations where the OOD ratio exceeds {OOD_THRESHOLD} | {100 * fires:.1f}% |\n"
        f"| imagination-ratio threshold that fires as often | {matched:.4f} |\n"
        f"| imagination ratio: min / median / max | {imag.min():.4f} / {np.median(imag):.4f} / {imag.max():.4f} |\n"
        + ("\nThe online trigger never fired: any offline threshold above the largest imagination ratio fires as often (never).\n" if fires == 0 else "")
    )
    (out / "calibration.md").write_text(text)
    return text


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
    check_evals(out / "evals.csv", evals)
    for task in sorted({r["task"] for r in evals}):
        curves(out, task, [r for r in evals if r["task"] == task])
    self_generated(out, runs)
    for folder in sorted((out / "maze").glob("*/")):
        maze(out, folder)
    calibration(out, evals)
    _, text = summary(out, runs, evals)
    # The table for the terminal; `tandem report` lists the files after it.
    print(text)


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1]))
