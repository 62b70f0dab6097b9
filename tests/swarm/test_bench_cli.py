"""`swarm bench NAME`: every benchmark parses its options, and Ray's-cost benchmark reads a run's rate right."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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


def test_the_transport_benchmark_flies_given_policies_and_counts_the_uavs_flying(tmp_path, capsys):
    from bench.transport import _given_policies, _in_process, _policies
    from swarm.cli import main

    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "uav0.pt").write_bytes(b"")
    assert main(["bench", "transport", "--policies", str(tmp_path / "half"), "--no-two-hop"]) == 2
    assert "lacks uav1.pt, uav2.pt" in capsys.readouterr().err  # before any measurement
    assert _given_policies(None, "s1") is None
    # The shipped policies fly all three UAVs of s1 until they arrive: the first 30 steps have every one.
    rate, _, flying = _in_process("s1", _given_policies(Path("agents/policies/s1"), "s1"), 30, 0)
    assert rate > 0 and flying == 3.0
    # Untrained networks crash their UAVs one after the other: over a 1,000-step episode far fewer fly.
    _, _, flying = _in_process("s1", _policies(tmp_path / "untrained", "s1", 0), 400, 0)
    assert flying < 2.9
