"""The baseline table: a flier flown on a held-out set, its table row and where its failing UAVs ended."""

from __future__ import annotations

import json

import cv2

from training import baseline


def test_a_pair_is_flown_once_and_its_row_and_failures_are_drawn(tmp_path, monkeypatch):
    monkeypatch.setattr(baseline, "FLIERS", {"route-teacher": {"teacher": "route"},
                                             "street-teacher": {"teacher": "street"}})
    monkeypatch.setattr(baseline, "SETS", {"real": "helsinki-held-out"})
    assert baseline.main(["--out", str(tmp_path), "--episodes", "2"]) == 0
    result = json.loads((tmp_path / "route-teacher__real.json").read_text())
    assert result["episodes"] == 2 and result["scenario"] == "helsinki-held-out"
    assert sum(result["outcomes"].values()) == 6  # three UAVs, two episodes
    assert all({"city", "uav", "kind", "position"} <= set(f) for f in result["failures"])
    # The street teacher needs a street plan: its pair is reported, not flown.
    street = json.loads((tmp_path / "street-teacher__real.json").read_text())
    assert "street plan" in street["error"]
    rows = (tmp_path / "table.md").read_text().splitlines()
    assert rows[2].startswith("| route-teacher | real (`helsinki-held-out`) | ")
    assert "| n/a |" in rows[3]
    assert cv2.imread(str(tmp_path / "failures.png")) is not None
    # A second call flies nothing again.
    stamp = (tmp_path / "route-teacher__real.json").stat().st_mtime_ns
    assert baseline.main(["--out", str(tmp_path), "--episodes", "2"]) == 0
    assert (tmp_path / "route-teacher__real.json").stat().st_mtime_ns == stamp


def test_swarm_baseline_is_the_command_line_of_the_table(tmp_path, capsys):
    from swarm.cli import main

    assert main(["baseline", "--out", str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes 0 is out of range" in capsys.readouterr().err


def test_failure_modes_say_what_ended_each_uav_and_where():
    failures = [
        {"city": 0, "kind": "building", "position": [20.0, 100.0, 10.0]},
        {"city": 0, "kind": "building", "position": [30.0, 50.0, 10.0]},
        {"city": 0, "kind": "out_of_bounds", "position": [120.0, 200.0, 10.0]},
        {"city": 0, "kind": "time_limit", "position": [180.0, 100.0, 10.0]},
    ]
    modes = baseline.failure_modes("helsinki-held-out", failures)
    assert modes == [("building in the west third", 2), ("left by the north edge", 1),
                     ("time limit in the east third", 1)]
