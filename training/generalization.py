"""Generalization curves, as in the Procgen benchmark: success on training cities and on held-out cities
against training steps, one pair of lines per run.

Each point is a greedy evaluation of one snapshot of a run (``swarm train --snapshot-every``) on two
conditions: the run's own city pool (its scenario as trained, starts drawn anew) and the held-out cities
(``world.pools.HELD_OUT_CITY_SEEDS``, never in a training pool). Results are kept in
``RUN/generalization.csv``, one row per (snapshot, condition), so a later call evaluates only new snapshots.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from training.evaluate import DEFAULT_EVAL_SEED, evaluate
from training.trainer import SNAPSHOT_DIR, read_run
from world.pools import HELD_OUT_CITY_SEEDS

CURVE_FILE = "generalization.csv"
COLUMNS = ("step", "condition", "city_seeds", "episodes", "successes", "success_rate", "ci_low", "ci_high",
           "arrival_rate", "max_steps", "seed")
CONDITIONS = ("training cities", "held-out cities")


def snapshot_steps(run_dir: Path) -> list[int]:
    """Steps of the run's snapshots, in order."""
    folder = Path(run_dir) / SNAPSHOT_DIR
    return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit()) if folder.is_dir() else []


def read_curve(run_dir: Path) -> list[dict[str, Any]]:
    path = Path(run_dir) / CURVE_FILE
    if not path.is_file():
        return []
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        for key in ("step", "episodes", "successes", "max_steps", "seed"):
            row[key] = int(row[key])
        for key in ("success_rate", "ci_low", "ci_high", "arrival_rate"):
            row[key] = float(row[key])
    return rows


def evaluate_run(
    run_dir: Path,
    *,
    episodes: int = 20,
    max_steps: int = 300,
    seed: int = DEFAULT_EVAL_SEED,
    held_out: str = HELD_OUT_CITY_SEEDS,
    steps: list[int] | None = None,
    announce: Any = print,
) -> list[dict[str, Any]]:
    """Evaluate every snapshot not yet in RUN/generalization.csv (with these settings); returns all rows."""
    run_dir = Path(run_dir)
    config, _ = read_run(run_dir)
    from world import load_scenario

    own_pool = load_scenario(config.scenario).city_seeds or str(load_scenario(config.scenario).city_seed)
    rows = read_curve(run_dir)
    done = {(r["step"], r["condition"]) for r in rows if r["episodes"] == episodes and r["max_steps"] == max_steps
            and r["seed"] == seed}
    wanted = snapshot_steps(run_dir) if steps is None else steps
    if not wanted:
        raise ValueError(f"{run_dir} has no snapshots: train it with --snapshot-every N")
    path = run_dir / CURVE_FILE
    new_file = not path.is_file()
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        if new_file:
            writer.writeheader()
        for step in wanted:
            todo = [(name, pool) for name, pool in zip(CONDITIONS, (own_pool, held_out), strict=True)
                    if (step, name) not in done]
            if not todo:
                continue
            result = evaluate(run_dir / SNAPSHOT_DIR / f"{step:010d}", episodes=episodes, scenario=config.scenario,
                              seed=seed, conditions=[{"city_seeds": pool} for _, pool in todo],
                              overrides={"max_steps": max_steps})
            for (name, pool), part in zip(todo, result["conditions"], strict=True):
                low, high = part["success_ci95"]
                flights = sum(part["outcomes"].values())
                row = {"step": step, "condition": name, "city_seeds": pool, "episodes": part["episodes"],
                       "successes": round(part["success_rate"] * part["episodes"]),
                       "success_rate": part["success_rate"], "ci_low": low, "ci_high": high,
                       "arrival_rate": part["outcomes"].get("arrived", 0) / flights if flights else 0.0,
                       "max_steps": max_steps, "seed": seed}
                writer.writerow(row)
                handle.flush()
                rows.append(row)
                announce(f"{run_dir.name} step {step}: {name} ({pool}) success {part['success_rate']:.3f} "
                         f"({low:.3f} .. {high:.3f}, {part['episodes']} episodes)")
    return rows


def plot_curves(run_dirs: list[Path], out: Path, labels: list[str] | None = None, title: str | None = None) -> Path:
    """Training-city and held-out-city success against steps, one colour per run, with 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"{len(labels)} labels for {len(run_dirs)} runs: give one --label per run")
    figure, (axis, arrivals) = plt.subplots(1, 2, figsize=(13, 5), constrained_layout=True)
    drawn = 0
    for k, run_dir in enumerate(map(Path, run_dirs)):
        rows = read_curve(run_dir)
        label = labels[k] if labels else run_dir.name
        colour = f"C{k}"
        for condition, style in zip(CONDITIONS, ("-", "--"), strict=True):
            points = sorted((r["step"], r["success_rate"], r["ci_low"], r["ci_high"]) for r in rows
                            if r["condition"] == condition)
            if not points:
                continue
            steps, rates, lows, highs = zip(*points, strict=True)
            axis.plot(steps, rates, style, marker="o", color=colour, label=f"{label}: {condition}")
            axis.fill_between(steps, lows, highs, color=colour, alpha=0.08)
            flown = sorted((r["step"], r["arrival_rate"]) for r in rows if r["condition"] == condition)
            arrivals.plot(*zip(*flown, strict=True), style, marker="o", color=colour, label=f"{label}: {condition}")
            drawn += 1
    if not drawn:
        raise ValueError("no run has a generalization.csv yet: run `swarm generalization RUN` first")
    axis.set(xlabel="environment steps", ylabel="mission success (all UAVs arrive), greedy", ylim=(-0.02, 1.02))
    arrivals.set(xlabel="environment steps", ylabel="UAV flights that arrive, greedy", ylim=(-0.02, 1.02))
    for panel in (axis, arrivals):
        panel.grid(alpha=0.3)
    axis.legend(fontsize="small")
    figure.suptitle(title or "Generalization: training cities (solid) and held-out cities (dashed)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=120)
    plt.close(figure)
    return out
