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
