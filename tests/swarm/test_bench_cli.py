"""`swarm bench NAME`: every benchmark parses its options, and Ray's-cost benchmark reads a run's rate right."""

from __future__ import annotations

import subprocess
import sys

import pytest

from bench.sweep_overhead import rate
from swarm.commands.bench_cmd import BENCHES


def test_every_benchmark_explains_itself():
    listing = subprocess.run([sys.executable, "-m", "swarm.cli", "bench", "--help"], capture_output=True, text=True,
                             check=True).stdout
    for name in BENCHES:
        assert name in listing
    sweep = subprocess.run([sys.executable, "-m", "swarm.cli", "bench", "sweep", "--help"], capture_output=True,
                           text=True, check=True).stdout
    assert "--repeats" in sweep and "side by side" in " ".join(sweep.split())


def test_the_sweep_benchmark_takes_a_runs_rate_over_its_rows_after_the_first(tmp_path):
    metrics = tmp_path / "metrics.csv"
    metrics.write_text("step,steps_per_s\n500,400.0\n1000,50.0\n1500,100.0\n")
    # The first row holds the start-up; then 500 steps at 50/s and 500 at 100/s: 1000 steps in 15 s.
    assert rate(metrics) == pytest.approx(1000 / 15)
    metrics.write_text("step,steps_per_s\n500,400.0\n")
    with pytest.raises(RuntimeError, match="1 rows"):
        rate(metrics)
