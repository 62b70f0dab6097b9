"""`swarm generalization`: each snapshot flown on the run's own cities and on held-out ones, kept and drawn."""

from __future__ import annotations

import cv2

from swarm.cli import main
from training.generalization import read_curve


def test_snapshots_are_evaluated_once_and_drawn(tmp_path, capsys):
    settings = tmp_path / "small.toml"
    settings.write_text("buffer_size = 200\nbatch_size = 8\nlearning_starts = 20\n")
    run = tmp_path / "walls"
    assert main(["train", "--scenario", "tiny-wall", "--steps", "60", "--log-every", "30", "--snapshot-every", "30",
                 "--config", str(settings), "--out", str(run), "--no-progress"]) == 0
    out = tmp_path / "curve.png"
    argv = ["generalization", str(run), "--episodes", "3", "--max-steps", "20", "--out", str(out)]
    assert main(argv) == 0
    rows = read_curve(run)
    assert sorted((r["step"], r["condition"]) for r in rows) == [
        (30, "held-out cities"), (30, "training cities"), (60, "held-out cities"), (60, "training cities")]
    assert {r["city_seeds"] for r in rows} == {"1000-1007", "0-999"}
    assert all(r["episodes"] == 3 and 0.0 <= r["ci_low"] <= r["success_rate"] <= r["ci_high"] <= 1.0 for r in rows)
    assert all(r["arrival_rate"] == r["success_rate"] for r in rows)  # one UAV: a success is its arrival
    picture = cv2.imread(str(out))
    assert picture is not None and picture.std() > 5
    capsys.readouterr()
    assert main(argv) == 0  # nothing new to evaluate: the CSV keeps one row per snapshot and condition
    assert len(read_curve(run)) == 4
    assert "step 30" not in capsys.readouterr().out
    thin = tmp_path / "thin"
    assert main(["train", "--scenario", "tiny-wall", "--steps", "90", "--log-every", "30", "--snapshot-every", "30",
                 "--config", str(settings), "--out", str(thin), "--no-progress"]) == 0
    assert main(["generalization", str(thin), "--episodes", "2", "--max-steps", "10", "--every", "2"]) == 0
    assert sorted({r["step"] for r in read_curve(thin)}) == [60, 90]  # every second snapshot, and the last
    assert main(["generalization", str(thin), "--every", "0"]) == 2
    assert "--every 0 must be at least 1" in capsys.readouterr().err


def test_a_run_without_snapshots_is_a_one_line_error(tmp_path, capsys):
    settings = tmp_path / "small.toml"
    settings.write_text("buffer_size = 200\nbatch_size = 8\nlearning_starts = 20\n")
    run = tmp_path / "plain"
    assert main(["train", "--scenario", "tiny", "--steps", "30", "--log-every", "30", "--config", str(settings),
                 "--out", str(run), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["generalization", str(run)]) == 2
    err = capsys.readouterr().err
    assert "has no snapshots" in err and err.count("\n") == 1
    assert main(["generalization", str(run), "--no-eval", "--out", str(tmp_path / "x.png")]) == 2
    assert "no run has a generalization.csv" in capsys.readouterr().err
