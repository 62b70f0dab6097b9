"""swarm results: a sweep's scores over seeds (IQM, stratified bootstrap interval), its profile and curves."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from swarm.cli import main
from training.results import aggregate_sweep
from training.stats import iqm, iqm_interval, performance_profile, stratified_iqm

# Successes of 50 evaluation episodes per seed: algo a better than b on both scenarios.
SUCCESSES = {("a", "s1"): [45, 48, 50, 40], ("b", "s1"): [10, 20, 15, 5], ("a", "s2"): [30, 35, 40, 25],
             ("b", "s2"): [0, 5, 10, 2]}


def _sweep(folder: Path) -> Path:
    trials = []
    for (algo, scenario), successes in SUCCESSES.items():
        for seed, k in enumerate(successes):
            name = f"algo-{algo}_scenario-{scenario}_seed-{seed}"
            run = folder / name / "run"
            run.mkdir(parents=True)
            with open(run / "metrics.csv", "w", newline="") as stream:
                writer = csv.writer(stream)
                writer.writerow(["step", "success_rate"])
                for step in (100, 200, 300):
                    writer.writerow([step, k / 50 * step / 300])
            trials.append({"trial": name, "state": "done", "command": "train",
                           "settings": {"algo": algo, "scenario": scenario, "seed": seed, "steps": 300},
                           "figures": {"eval_success": k / 50, "eval_successes": k, "eval_episodes": 50,
                                       "train_success": k / 50}})
    trials.append({"trial": "algo-a_scenario-s1_seed-9", "state": "failed", "command": "train",
                   "settings": {"algo": "a", "scenario": "s1", "seed": 9, "steps": 300}, "figures": {}})
    (folder / "results.json").write_text(json.dumps({"trials": trials, "seed_key": "seed"}))
    return folder


def test_stratified_iqm_is_the_two_level_bootstrap_for_one_task_and_pools_tasks() -> None:
    k, n = [45, 48, 50, 40], [50] * 4
    point, low, high = stratified_iqm([([x / 50 for x in k], n)], resamples=2000, seed=3)
    assert point == pytest.approx(iqm([x / 50 for x in k]))
    assert (low, high) == pytest.approx(iqm_interval(k, n, resamples=2000, seed=3))
    pooled = [0.9, 0.96, 1.0, 0.8, 0.6, 0.7, 0.8, 0.5]
    point, low, high = stratified_iqm([(pooled[:4], None), (pooled[4:], None)], resamples=2000)
    assert point == pytest.approx(iqm(pooled)) and low < point < high
    profile, band_low, band_high = performance_profile([(pooled[:4], None), (pooled[4:], None)], [0.0, 0.75, 0.99])
    assert profile == pytest.approx([1.0, (4 / 4 + 1 / 4) / 2, (1 / 4 + 0) / 2])
    assert np.all(band_low <= profile) and np.all(profile <= band_high)


def test_results_aggregate_over_seeds_and_scenarios(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    folder = _sweep(tmp_path / "sweep")
    report = aggregate_sweep(folder, resamples=2000, say=None)
    assert report["task_key"] == "scenario" and report["group_keys"] == ["algo"]
    rows = {(r["setting"], r["task"]): r for r in report["rows"]}
    assert set(rows) == {("algo=a", "all"), ("algo=a", "s1"), ("algo=a", "s2"), ("algo=b", "all"), ("algo=b", "s1"),
                         ("algo=b", "s2")}
    every_a = [k / 50 for key, ks in SUCCESSES.items() if key[0] == "a" for k in ks]
    assert rows[("algo=a", "all")]["iqm"] == pytest.approx(iqm(every_a)) and rows[("algo=a", "all")]["runs"] == 8
    assert rows[("algo=a", "s1")]["iqm"] == pytest.approx(iqm([k / 50 for k in SUCCESSES[("a", "s1")]]))
    a_low = rows[("algo=a", "all")]["iqm_ci95"][0]
    assert a_low > rows[("algo=b", "all")]["iqm_ci95"][1]  # the intervals separate them
    for name in ("aggregate.csv", "aggregate.json", "profile.png", "curves.png"):
        assert (folder / name).stat().st_size > 0
    assert main(["results", str(folder), "--resamples", "500"]) == 0
    out = capsys.readouterr().out
    assert "algo=a" in out and "interquartile mean" in out and "profile:" in out


def test_results_of_a_folder_that_is_not_a_sweep_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["results", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm results: error:") and "no results.json" in err and len(err.splitlines()) == 1
