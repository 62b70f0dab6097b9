"""Figures over seeds: the interquartile mean and its two-level bootstrap interval (``swarm seeds``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from swarm.cli import main
from training.stats import iqm, iqm_interval


def test_the_iqm_cuts_a_quarter_of_whole_scores_from_each_end():
    assert iqm([0.2, 0.9, 0.5]) == pytest.approx(np.mean([0.2, 0.9, 0.5]))  # fewer than four: the mean
    assert iqm([0.0, 0.6, 0.7, 1.0]) == pytest.approx(0.65)
    assert iqm([5.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, -9.0]) == pytest.approx(np.mean([0.2, 0.3, 0.4, 0.5]))
    with pytest.raises(ValueError, match="at least one"):
        iqm([])


def test_the_interval_holds_the_spread_between_seeds_and_within_each():
    low, high = iqm_interval([180, 180, 180], [200, 200, 200])
    assert low < 0.9 < high and high - low < 0.06  # seeds agree: only each one's 200 episodes spread it
    low2, high2 = iqm_interval([100, 180, 190], [200, 200, 200])
    assert low2 < 0.6 and high2 > 0.85  # seeds disagree: the interval spans them
    assert iqm_interval([100, 180, 190], [200, 200, 200]) == (low2, high2)  # seeded: the same every time


def test_swarm_seeds_prints_each_seed_and_their_iqm(tmp_path, capsys):
    files = []
    for k, rate in enumerate((0.9, 0.8, 0.85)):
        path = tmp_path / f"s{k}.json"
        path.write_text(json.dumps({"scenario": "plans-held-out-cam150", "episodes": 200, "success_rate": rate}))
        files.append(str(path))
    assert main(["seeds", *files, "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    assert [s["successes"] for s in table["seeds"]] == [180, 160, 170]
    assert table["iqm"] == pytest.approx(0.85) and table["iqm_ci95"][0] < 0.85 < table["iqm_ci95"][1]
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"scenario": "plans", "episodes": 10, "success_rate": 0.5}))
    for argv, message in ((files[:2] + [str(other)], "fly different scenarios"),
                          ([str(tmp_path / "none.json")], "does not exist"),
                          ([files[0], "--label", "a", "--label", "b"], "2 --label for 1 results")):
        assert main(["seeds", *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
