"""Learning curves like the paper's Figures 5 to 8: success rate and mean reward against steps, per run."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from training.metrics import read_metrics
from training.trainer import METRICS_FILE, read_run


def plot_runs(
    run_dirs: list[Path],
    out: Path,
    labels: list[str] | None = None,
    title: str | None = None,
    say: Callable[[str], None] | None = None,
) -> Path:
    """Draw every run's success rate and mean reward against environment steps into ``out`` (PNG).

    ``labels``: the legend text of each run (default: its folder's name with its algorithm and scenario).
    ``say``: told one line for each run whose metrics.csv has no row yet (its curves are empty).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not run_dirs:
        raise ValueError("no run folder given to plot")
    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"{len(labels)} labels for {len(run_dirs)} runs: give one --label per run")
    curves = []
    for k, run_dir in enumerate(map(Path, run_dirs)):
        config, record = read_run(run_dir)
        rows = read_metrics(run_dir / METRICS_FILE)
        if not rows and say is not None:
            say(
                f"{run_dir}: no metrics rows, its curves are empty: metrics.csv gets a row every "
                f"{config.log_every} steps (log_every) and the run stopped at step {record.get('step', 0)}"
            )
        label = labels[k] if labels else f"{run_dir.name} ({config.algo}-{config.policy}, {config.scenario})"
        curves.append((label, rows))
    figure, (success_axis, reward_axis) = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    for label, rows in curves:
        steps = [r["step"] for r in rows]
        success_axis.plot(steps, [r["success_rate"] for r in rows], marker=".", label=label)
        reward_axis.plot(steps, [r["mean_reward"] for r in rows], marker=".", label=label)
    success_axis.set(xlabel="environment steps", ylabel="success rate (every UAV arrived)", ylim=(-0.02, 1.02))
    reward_axis.set(xlabel="environment steps", ylabel="mean reward (sum over UAVs, per episode)")
    for axis in (success_axis, reward_axis):
        axis.grid(alpha=0.3)
    success_axis.legend(fontsize="small")
    if title:
        figure.suptitle(title)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=120)
    plt.close(figure)
    return out
