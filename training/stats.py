"""Figures over seeds: the interquartile mean of per-seed scores and its bootstrap interval.

A recipe run with a few seeds gives one score per seed (here, the mission success of ``swarm eval``'s greedy
episodes). The interquartile mean (IQM) is the mean of the middle half of the scores: robust to one seed that
failed or shone, and less noisy than the median with few seeds (Agarwal et al. 2021, "Deep RL at the edge of the
statistical precipice", the ``rliable`` library). With fewer than four seeds nothing is cut and it is the mean.

Its interval is a two-level percentile bootstrap: each resample draws the seeds with replacement, and then each
drawn seed's episodes with replacement, so the interval holds both the spread between seeds and each seed's own
finite evaluation.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

BOOTSTRAP_RESAMPLES = 10_000


def iqm(scores: Sequence[float]) -> float:
    """The interquartile mean: the mean of the scores left after cutting ``n // 4`` whole scores from each end
    (``scipy.stats.trim_mean(scores, 0.25)``, as ``rliable`` computes it): the mean itself for 1 to 3 scores."""
    values = np.sort(np.asarray(scores, dtype=np.float64))
    if len(values) == 0:
        raise ValueError("no scores: the interquartile mean needs at least one")
    cut = len(values) // 4
    return float(values[cut:len(values) - cut].mean())


def iqm_interval(successes: Sequence[int], episodes: Sequence[int], *, resamples: int = BOOTSTRAP_RESAMPLES,
                 confidence: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """The two-level bootstrap interval of the IQM of per-seed success rates, seed ``i`` having completed
    ``successes[i]`` of ``episodes[i]`` missions."""
    k = np.asarray(successes, dtype=np.int64)
    n = np.asarray(episodes, dtype=np.int64)
    if len(k) == 0 or len(k) != len(n) or np.any(n < 1) or np.any((k < 0) | (k > n)):
        raise ValueError("each seed needs its successes (0 .. episodes) and episodes (>= 1)")
    rng = np.random.default_rng(seed)
    drawn = rng.integers(len(k), size=(resamples, len(k)))
    rates = rng.binomial(n[drawn], k[drawn] / n[drawn]) / n[drawn]  # each drawn seed's episodes resampled
    stats = np.array([iqm(row) for row in rates])
    tail = (1.0 - confidence) / 2.0
    return float(np.quantile(stats, tail)), float(np.quantile(stats, 1.0 - tail))


def seed_table(results: Sequence[dict[str, Any]], labels: Sequence[str]) -> dict[str, Any]:
    """Each seed's mission success with its Wilson interval, and their IQM with its bootstrap interval, from
    ``swarm eval --json`` results (one per seed, all on the same scenario and episodes)."""
    from training.metrics import wilson_interval

    if len(results) != len(labels) or not results:
        raise ValueError("one label per result, at least one result")
    scenarios = {r.get("scenario") for r in results}
    if len(scenarios) > 1:
        raise ValueError(f"the results fly different scenarios ({', '.join(sorted(map(str, scenarios)))}): a figure "
                         "over seeds needs the same episodes for every seed")
    seeds = []
    for label, result in zip(labels, results, strict=True):
        episodes = int(result["episodes"])
        successes = int(round(float(result["success_rate"]) * episodes))
        seeds.append({"label": label, "episodes": episodes, "successes": successes,
                      "success_rate": successes / episodes, "success_ci95": list(wilson_interval(successes, episodes))})
    rates = [s["success_rate"] for s in seeds]
    low, high = iqm_interval([s["successes"] for s in seeds], [s["episodes"] for s in seeds])
    return {"scenario": scenarios.pop(), "seeds": seeds, "iqm": iqm(rates), "iqm_ci95": [low, high],
            "mean": float(np.mean(rates)), "resamples": BOOTSTRAP_RESAMPLES}


def read_results(paths: Sequence[Path]) -> list[dict[str, Any]]:
    """``swarm eval --json`` results from files, with a one-line error for a file that is not one."""
    results = []
    for path in paths:
        try:
            result = json.loads(Path(path).read_text())
            if not isinstance(result, dict) or not {"episodes", "success_rate"} <= set(result):
                raise ValueError("it holds no episodes and success_rate")
            if not math.isfinite(float(result["success_rate"])):
                raise ValueError("its success_rate is not a number")
        except FileNotFoundError:
            raise FileNotFoundError(f"{path} does not exist: give files that swarm eval --json wrote") from None
        except (json.JSONDecodeError, ValueError, TypeError) as exc:
            raise ValueError(f"{path} is not a swarm eval --json result: {exc}") from None
        results.append(result)
    return results


# --- over tasks: rliable's aggregates of a sweep ----------------------------------------------------------------
# A "task" is what the scores are aggregated over besides the seeds (a scenario); with one task these are the
# figures above. Each task is given as (per-run success rates, per-run evaluation episodes or None).

Task = tuple[Sequence[float], Sequence[int] | None]


def _draws(tasks: Sequence[Task], resamples: int, seed: int) -> np.ndarray:
    """Stratified bootstrap resamples of every run's score: within each task its runs drawn with replacement (the
    task keeps its number of runs), and where a task gives its runs' episodes, each drawn run's episodes too.
    Returns (resamples, all runs) in task order."""
    rng = np.random.default_rng(seed)
    columns = []
    for rates, episodes in tasks:
        r = np.asarray(rates, dtype=np.float64)
        if len(r) == 0 or np.any(~np.isfinite(r)) or np.any((r < 0) | (r > 1)):
            raise ValueError("each task needs at least one run, each run a success rate in 0 .. 1")
        drawn = rng.integers(len(r), size=(resamples, len(r)))
        if episodes is None:
            columns.append(r[drawn])
            continue
        n = np.asarray(episodes, dtype=np.int64)
        if len(n) != len(r) or np.any(n < 1):
            raise ValueError("each run's episodes (>= 1), one per run")
        columns.append(rng.binomial(n[drawn], r[drawn]) / n[drawn])
    return np.concatenate(columns, axis=1)


def _iqm_rows(values: np.ndarray) -> np.ndarray:
    """The interquartile mean of each row (``iqm`` of every row at once)."""
    ordered = np.sort(values, axis=1)
    cut = ordered.shape[1] // 4
    return ordered[:, cut:ordered.shape[1] - cut].mean(axis=1)


def stratified_iqm(tasks: Sequence[Task], *, resamples: int = BOOTSTRAP_RESAMPLES, confidence: float = 0.95,
                   seed: int = 0) -> tuple[float, float, float]:
    """The IQM over every run of every task (rliable's aggregate of a runs x tasks score matrix) and its stratified
    bootstrap interval (``_draws``); with one task and episodes, the interval ``iqm_interval`` gives, drawn
    alike."""
    point = iqm([score for rates, _ in tasks for score in rates])
    stats = _iqm_rows(_draws(tasks, resamples, seed))
    tail = (1.0 - confidence) / 2.0
    return point, float(np.quantile(stats, tail)), float(np.quantile(stats, 1.0 - tail))


def performance_profile(tasks: Sequence[Task], thresholds: Sequence[float], *, resamples: int = 2_000,
                        confidence: float = 0.95, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rliable's performance profile: at each threshold tau, the share of runs whose score is above tau (each task
    weighing the same), and its stratified bootstrap band. Returns (profile, low, high), one value per threshold."""
    taus = np.asarray(thresholds, dtype=np.float64)

    def shares(scores_by_task: list[np.ndarray]) -> np.ndarray:
        # scores_by_task[t]: (..., runs of task t) -> (..., thresholds), the mean over tasks of each task's share
        return np.mean([(s[..., None] > taus).mean(axis=-2) for s in scores_by_task], axis=0)

    point = shares([np.asarray(rates, dtype=np.float64) for rates, _ in tasks])
    draws = _draws(tasks, resamples, seed)
    split = np.cumsum([len(rates) for rates, _ in tasks])[:-1]
    band = shares(np.split(draws, split, axis=1))
    tail = (1.0 - confidence) / 2.0
    return point, np.quantile(band, tail, axis=0), np.quantile(band, 1.0 - tail, axis=0)
