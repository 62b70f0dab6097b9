"""`swarm eval` on any policy source (policy folder, run, snapshot) with world overrides and conditions."""

from __future__ import annotations

import json

import pytest

from swarm.cli import main
from training.evaluate import evaluate
from training.teacher import LAYERED

SHIPPED_S1 = "agents/policies/s1"
SHORT = ["--max-steps", "25"]  # episodes end quickly: these tests check the plumbing, not the policies


def run_json(capsys, argv) -> dict:
    assert main(argv) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_eval_flies_a_policy_folder_on_its_own_scenario(capsys):
    result = run_json(capsys, ["eval", SHIPPED_S1, "--episodes", "2", "--json", *SHORT])
    assert result["source_kind"] == "policies" and result["scenario"] == "s1"
    assert result["episodes"] == 2 and result["overrides"] == {"max_steps": 25}
    assert sum(result["outcomes"].values()) == 6  # three UAVs, two episodes
    assert list(result["cities"]) == ["7"]


def test_each_city_condition_is_reported_on_its_own_and_overall(capsys):
    result = run_json(capsys, ["eval", SHIPPED_S1, "--episodes", "2", "--city-seeds", "0-2",
                               "--city-seeds", "1000,1001", "--json", *SHORT])
    first, second = result["conditions"]
    assert first["condition"] == "city_seeds=0-2" and second["condition"] == "city_seeds=1000,1001"
    assert result["episodes"] == first["episodes"] + second["episodes"] == 4
    flown = {int(c) for c in result["cities"]}
    assert flown and flown <= {0, 1, 2, 1000, 1001} and flown & {1000, 1001} and flown & {0, 1, 2}
    for condition in (first, second, result):
        low, high = condition["success_ci95"]
        assert 0.0 <= low <= condition["success_rate"] <= high <= 1.0
    text_argv = ["eval", SHIPPED_S1, "--episodes", "1", "--city-seeds", "3", "--city-seeds", "4", *SHORT]
    assert main(text_argv) == 0
    out = capsys.readouterr().out
    assert "city_seeds=3" in out and "city_seeds=4" in out and "success rate:" in out


def test_start_jitter_and_scenario_overrides_reach_the_world():
    base = evaluate(SHIPPED_S1, episodes=2, overrides={"max_steps": 3})
    jittered = evaluate(SHIPPED_S1, episodes=2, overrides={"max_steps": 3, "start_jitter_m": 4.0})
    assert jittered["overrides"]["start_jitter_m"] == 4.0
    # the same episode seeds with larger jitter start elsewhere: each step's distance gain (the reward) differs
    assert base["mean_reward"] != pytest.approx(jittered["mean_reward"], abs=1e-6)
    wide = evaluate(SHIPPED_S1, episodes=2, scenario="s1-wide", overrides={"max_steps": 3})
    assert wide["scenario"] == "s1-wide" and {int(c) for c in wide["cities"]} <= set(range(1000, 1016))


def test_a_snapshot_folder_flies_like_the_run(tmp_path, capsys):
    settings = tmp_path / "small.toml"
    settings.write_text("buffer_size = 200\nbatch_size = 8\nlearning_starts = 20\n")
    run = tmp_path / "run"
    assert main(["train", "--scenario", "tiny", "--steps", "80", "--log-every", "40", "--snapshot-every", "40",
                 "--config", str(settings), "--out", str(run), "--no-progress"]) == 0
    capsys.readouterr()
    snapshots = sorted(p.name for p in (run / "snapshots").iterdir())
    assert snapshots == ["0000000040", "0000000080"]
    # resumed without the option, the run goes on keeping its snapshots
    assert main(["train", "--resume", str(run), "--steps", "120", "--no-progress"]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in (run / "snapshots").iterdir()) == [*snapshots, "0000000120"]
    from_snapshot = run_json(capsys, ["eval", str(run / "snapshots" / "0000000080"), "--episodes", "3", "--json"])
    from_run = run_json(capsys, ["eval", str(run), "--episodes", "3", "--json"])
    assert from_snapshot["source_kind"] == "snapshot" and from_run["source_kind"] == "run"
    assert from_snapshot["outcomes"] == from_run["outcomes"]
    assert from_snapshot["mean_path_length_m"] == from_run["mean_path_length_m"]
    with pytest.raises(ValueError, match="multiple of log_every"):
        from training.config import make_config
        from training.trainer import Trainer

        Trainer(make_config(scenario="tiny", log_every=40), tmp_path / "bad", snapshot_every=50)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--city-seeds", "x-y"], "city_seeds='x-y'"),
        (["--city-seeds", "5-3"], "out of range"),
        (["--start-jitter", "-1"], "start_jitter_m=-1.0 is out of range"),
        (["--max-steps", "0"], "max_steps=0 is out of range"),
        (["--episodes", "0"], "--episodes 0 is out of range"),
        (["--scenario", "nowhere"], "unknown scenario 'nowhere'"),
    ],
)
def test_bad_eval_input_is_a_one_line_error(capsys, argv, message):
    assert main(["eval", SHIPPED_S1, *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm eval: error:") and message in err and "\n" not in err


def test_the_privileged_teacher_flies_in_place_of_a_policy_source(capsys):
    result = run_json(capsys, ["eval", "--teacher", "street", "--close-in-deg", "45", "--scenario", "s1-held-out",
                               "--episodes", "3", "--max-steps", "200", "--json"])
    assert result["source_kind"] == "teacher" and result["source"] == "teacher:street close-in 45 deg"
    assert result["episodes"] == 3 and result["scenario"] == "s1-held-out"
    assert result["outcomes"].get("arrived", 0) >= 7, result["outcomes"]  # of 9 flights: it sees the map
    assert result["collisions_by_kind"].get("building", 0) == 0 and len(result["cities"]) == 3


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        ([SHIPPED_S1, "--teacher", "street", "--scenario", "s1"], "give a SOURCE"),
        (["--scenario", "s1"], "give a SOURCE"),
        (["--teacher", "street"], "--teacher needs --scenario"),
        ([SHIPPED_S1, "--close-in-deg", "45"], "--close-in-deg and --turn-margin-m go with --teacher street"),
        ([SHIPPED_S1, "--layer-steps", "2"], f"goes with --teacher {', '.join(LAYERED[:-1])} or {LAYERED[-1]}"),
        (["--teacher", "street", "--scenario", "s1", "--layer-steps", "9"], "layer_steps = 9 is out of range"),
        (["--teacher", "street", "--scenario", "s1", "--layer-steps", "7"], "at or above the ceiling"),
        (["--teacher", "route", "--scenario", "s1", "--turn-margin-m", "1"], "go with --teacher street"),
        (["--teacher", "corridor", "--scenario", "s1", "--layer-steps", "7"], "at or above the ceiling"),
        (["--teacher", "street", "--scenario", "s1", "--turn-margin-m", "3"], "turn_margin_m = 3.0 is out of range"),
        (["--teacher", "street", "--scenario", "s1", "--close-in-deg", "-5"], "close_in_deg = -5.0 is out of range"),
        (["--teacher", "street", "--scenario", "tiny-wall"], "needs layout 'blocks'"),
    ],
)
def test_bad_teacher_eval_input_is_a_one_line_error(capsys, argv, message):
    assert main(["eval", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm eval: error:") and message in err and "\n" not in err


def test_a_folder_that_is_no_source_is_a_one_line_error(capsys, tmp_path):
    assert main(["eval", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["eval", str(tmp_path / "empty")]) == 2
    assert "is not a run folder" in capsys.readouterr().err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "manifest.json").write_text('{"scenario": "s1", "policies": ["uav0.pt"]}')
    assert main(["eval", str(broken)]) == 2
    assert "lacks the policy file(s)" in capsys.readouterr().err
