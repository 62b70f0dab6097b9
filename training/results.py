"""`swarm results SWEEP`: a sweep's figures over seeds, as rliable gives them (Agarwal et al. 2021).

The trials that are done are grouped by their settings but the seed and the task (a setting the scores are also
aggregated over, by default the scenario where it varies): a group is one recipe, e.g. ``algo=c51-duel
policy=ip``. Each trial's score is its final greedy success (the sweep's ``[eval]``: successes of its evaluation
episodes), or with ``score="train"`` (or where no trial was evaluated) its last training window's success rate.

- The table: per group, the interquartile mean of its runs' scores over every task, with its 95% stratified
  bootstrap interval (``training.stats.stratified_iqm``: runs drawn within each task, then each drawn run's
  evaluation episodes), the mean, and each seed's score; per group and task too where there are several tasks.
- ``profile.png``: the performance profile, the share of runs above each success threshold, with its band.
- ``curves.png``: learning curves, each trial's success rate against steps (its metrics.csv, or a distillation's
  distill.csv), the IQM over a group's seeds with a 95% bootstrap band, one panel per task.

Written into the sweep's folder: ``aggregate.csv``, ``aggregate.json`` and the two figures.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from training.stats import BOOTSTRAP_RESAMPLES, iqm, performance_profile, stratified_iqm

THRESHOLDS = np.linspace(0.0, 1.0, 101)


def load_sweep(folder: Path) -> dict[str, Any]:
    folder = Path(folder)
    path = folder / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{folder} is not a sweep folder: it has no results.json (swarm sweep writes it)")
    try:
        data = json.loads(path.read_text())
        if not isinstance(data.get("trials"), list):
            raise ValueError("no trials")
    except (json.JSONDecodeError, ValueError, AttributeError) as exc:
        raise ValueError(f"{path} is not a swarm sweep results file: {exc}") from None
    return data


def _label(settings: dict[str, Any], keys: list[str]) -> str:
    return " ".join(f"{k}={settings.get(k)}" for k in keys) or "all trials"


def aggregate_sweep(folder: Path, *, seed_key: str | None = None, task_key: str | None = None, score: str = "eval",
                    resamples: int = BOOTSTRAP_RESAMPLES, say: Callable[[str], None] | None = print,
                    figures: bool = True) -> dict[str, Any]:
    """Aggregate a sweep's done trials over seeds (see the module); returns the report written to
    aggregate.json."""
    folder = Path(folder)
    data = load_sweep(folder)
    if resamples < 100:
        raise ValueError(f"resamples = {resamples} is too few: at least 100")
    trials = [t for t in data["trials"] if t.get("state") == "done"]
    if not trials:
        raise ValueError(f"{folder}: no trial is done yet: nothing to aggregate")
    seed_key = seed_key or data.get("seed_key") or "seed"
    keys = list(dict.fromkeys(k for t in trials for k in t["settings"]))
    varying = [k for k in keys if len({json.dumps(t["settings"].get(k), sort_keys=True) for t in trials}) > 1]
    if task_key is None:
        task_key = "scenario" if "scenario" in varying else None
    elif task_key not in keys:
        raise ValueError(f"--task {task_key!r} is not a setting of this sweep's trials ({', '.join(keys)})")
    group_keys = [k for k in varying if k not in (seed_key, task_key)]
    evaluated = all("eval_success" in t["figures"] for t in trials)
    use = "eval" if score == "eval" and evaluated else "train"
    if score == "eval" and not evaluated and say is not None:
        say("not every done trial was evaluated (the spec's [eval]): the scores are the last training window's "
            "success rate")
    groups: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for trial in trials:
        label = _label(trial["settings"], group_keys)
        task = str(trial["settings"].get(task_key or "scenario", ""))  # one scenario throughout: named, not a task
        trial_score = _score(trial, use)
        if trial_score is None:
            continue
        groups.setdefault(label, {}).setdefault(task, []).append({**trial, "score": trial_score})
    rows = []
    for label, by_task in groups.items():
        tasks = [_task(runs) for runs in by_task.values()]
        point, low, high = stratified_iqm(tasks, resamples=resamples)
        every = [run for runs in by_task.values() for run in runs]
        rows.append(_row(label, "all" if len(by_task) > 1 else next(iter(by_task)) or "-", every, point, low, high))
        if len(by_task) > 1:
            for task, runs in by_task.items():
                point, low, high = stratified_iqm([_task(runs)], resamples=resamples)
                rows.append(_row(label, task, runs, point, low, high))
    report = {"sweep": str(folder), "score": "final greedy success" if use == "eval" else
              "last training window's success rate", "seed_key": seed_key, "task_key": task_key,
              "group_keys": group_keys, "resamples": resamples, "confidence": 0.95, "rows": rows}
    _write_csv(folder / "aggregate.csv", rows)
    (folder / "aggregate.json").write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
    if figures:
        report["profile"] = str(_draw_profile(folder / "profile.png", groups, report["score"], resamples))
        report["curves"] = str(_draw_curves(folder / "curves.png", folder, groups, group_keys, resamples))
    if say is not None:
        for line in table_lines(report):
            say(line)
    return report


def _score(trial: dict[str, Any], use: str) -> dict[str, Any] | None:
    f = trial["figures"]
    if use == "eval":
        episodes = int(f.get("eval_episodes") or 0)
        if episodes < 1:
            return None
        return {"rate": int(f["eval_successes"]) / episodes, "episodes": episodes}
    rate = f.get("train_success")
    if rate is None or not math.isfinite(float(rate)):
        return None
    return {"rate": float(rate), "episodes": None}


def _task(runs: list[dict[str, Any]]) -> tuple[list[float], list[int] | None]:
    rates = [run["score"]["rate"] for run in runs]
    episodes = [run["score"]["episodes"] for run in runs]
    return rates, None if any(e is None for e in episodes) else episodes


def _row(label: str, task: str, runs: list[dict[str, Any]], point: float, low: float, high: float) -> dict[str, Any]:
    rates = [run["score"]["rate"] for run in runs]
    return {"setting": label, "task": task, "runs": len(runs), "iqm": point, "iqm_ci95": [low, high],
            "mean": float(np.mean(rates)), "median": float(np.median(rates)),
            "scores": {run["trial"]: run["score"]["rate"] for run in runs},
            "episodes": sum(run["score"]["episodes"] or 0 for run in runs)}


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["setting", "task", "runs", "iqm", "iqm_ci95_low", "iqm_ci95_high", "mean", "median",
                         "episodes", "scores"])
        for row in rows:
            writer.writerow([row["setting"], row["task"], row["runs"], f"{row['iqm']:.6g}",
                             f"{row['iqm_ci95'][0]:.6g}", f"{row['iqm_ci95'][1]:.6g}", f"{row['mean']:.6g}",
                             f"{row['median']:.6g}", row["episodes"],
                             " ".join(f"{v:.4g}" for v in row["scores"].values())])


def table_lines(report: dict[str, Any]) -> list[str]:
    header = ["setting", "task", "runs", "IQM", "95% interval", "mean", "per seed"]
    body = [[row["setting"], row["task"], str(row["runs"]), f"{row['iqm']:.3f}",
             f"{row['iqm_ci95'][0]:.3f} .. {row['iqm_ci95'][1]:.3f}", f"{row['mean']:.3f}",
             " ".join(f"{v:.2f}" for v in row["scores"].values())] for row in report["rows"]]
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]
    lines = [f"{report['score']} over seeds (interquartile mean, 95% stratified bootstrap interval, "
             f"{report['resamples']} resamples)"]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [header, *body]]
    for key in ("profile", "curves"):
        if key in report:
            lines.append(f"{key}: {report[key]}")
    return lines


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_profile(path: Path, groups: dict[str, dict[str, list[dict[str, Any]]]], score: str,
                  resamples: int) -> Path:
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(6.5, 4.5), constrained_layout=True)
    for label, by_task in groups.items():
        tasks = [_task(runs) for runs in by_task.values()]
        point, low, high = performance_profile(tasks, THRESHOLDS, resamples=min(resamples, 2_000))
        line, = axis.plot(THRESHOLDS, point, drawstyle="steps-post",
                          label=f"{label} ({sum(len(r) for r in by_task.values())} runs)")
        axis.fill_between(THRESHOLDS, low, high, step="post", color=line.get_color(), alpha=0.2, linewidth=0)
    axis.set(xlabel=f"threshold tau ({score})", ylabel="share of runs with score > tau", xlim=(0, 1),
             ylim=(-0.02, 1.02), title="performance profile (95% stratified bootstrap band)")
    axis.grid(alpha=0.3)
    axis.legend(fontsize="small")
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def _curve(folder: Path, trial: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """A trial's success rate against steps: its run's metrics.csv (train) or distill.csv (distill)."""
    run = folder / trial["trial"] / "run"
    name, x_column = ("distill.csv", "env_steps") if trial.get("command") == "distill" else ("metrics.csv", "step")
    try:
        with open(run / name, newline="") as stream:
            rows = [r for r in csv.DictReader(stream) if r]
    except OSError:
        return None
    if not rows:
        return None
    return (np.array([float(r[x_column]) for r in rows]),
            np.array([float(r["success_rate"]) if r["success_rate"] not in ("", "nan") else np.nan for r in rows]))


def _draw_curves(path: Path, folder: Path, groups: dict[str, dict[str, list[dict[str, Any]]]], group_keys: list[str],
                 resamples: int) -> Path:
    plt = _pyplot()
    tasks = list(dict.fromkeys(task for by_task in groups.values() for task in by_task))
    figure, axes = plt.subplots(1, len(tasks), figsize=(6.5 * len(tasks), 4.5), squeeze=False,
                                constrained_layout=True)
    rng = np.random.default_rng(0)
    for axis, task in zip(axes[0], tasks, strict=True):
        for label, by_task in groups.items():
            curves = [c for c in (_curve(folder, run) for run in by_task.get(task, [])) if c is not None]
            if not curves:
                continue
            steps = np.unique(np.concatenate([x for x, _ in curves]))
            values = np.full((len(curves), len(steps)), np.nan)
            for i, (x, y) in enumerate(curves):
                values[i, np.searchsorted(steps, x)] = y
            centre, low, high = _bands(values, rng, min(resamples, 1_000))
            line, = axis.plot(steps, centre, label=f"{label} ({len(curves)} seeds)")
            axis.fill_between(steps, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
        axis.set(xlabel="environment steps", ylabel="success rate (training episodes)", ylim=(-0.02, 1.02),
                 title=f"{task or 'learning curves'}: IQM over seeds, 95% bootstrap band")
        axis.grid(alpha=0.3)
        axis.legend(fontsize="small")
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def _bands(values: np.ndarray, rng: np.random.Generator, resamples: int) -> tuple[np.ndarray, ...]:
    """Per step (column): the IQM of the seeds that have a value there, and the 95% percentile bootstrap band of it
    (seeds drawn with replacement)."""
    centre, low, high = (np.full(values.shape[1], np.nan) for _ in range(3))
    for j in range(values.shape[1]):
        column = values[:, j][np.isfinite(values[:, j])]
        if len(column) == 0:
            continue
        centre[j] = iqm(column)
        drawn = column[rng.integers(len(column), size=(resamples, len(column)))]
        ordered = np.sort(drawn, axis=1)
        cut = len(column) // 4
        stats = ordered[:, cut:len(column) - cut].mean(axis=1)
        low[j], high[j] = np.quantile(stats, 0.025), np.quantile(stats, 0.975)
    return centre, low, high
