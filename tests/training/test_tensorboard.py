"""TensorBoard event files of swarm train, swarm distill and swarm eval, read back with TensorBoard's own reader."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from swarm.cli import main
from training.tensorboard import Board, SessionBoard, read_scalars


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def test_train_resume_and_eval_write_the_scalars(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = tmp_path / "run"
    assert main(["train", "--algo", "dqn", "--scenario", "tiny", "--steps", "200", "--log-every", "100",
                 "--out", str(run), "--no-progress"]) == 0
    stray = Board(run)  # what a run that died after its checkpoint at 200 had logged beyond it
    stray.scalar("mission/success", 1.0, 250)
    stray.close()
    assert main(["train", "--resume", str(run), "--steps", "300", "--no-progress"]) == 0
    scalars = read_scalars(run)
    for tag in ("uav_0/episode_reward", "uav_0/arrived", "uav_0/collision", "mission/success",
                "mission/success_rate", "mission/mean_reward", "train/epsilon", "train/steps_per_s"):
        assert scalars.get(tag), f"no {tag} in {sorted(scalars)}"
    rows = _rows(run / "metrics.csv")
    assert [step for step, _ in scalars["mission/success_rate"]] == [int(r["step"]) for r in rows] == [100, 200, 300]
    for (_, value), row in zip(scalars["mission/mean_reward"], rows, strict=True):
        assert value == pytest.approx(float(row["mean_reward"]), rel=1e-5)
    for (_, value), row in zip(scalars["train/epsilon"], rows, strict=True):
        assert value == pytest.approx(float(row["epsilon"]), rel=1e-5)
    # One point per episode that ended, none twice across the resume; the windows' episodes are the same ones.
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    episodes = scalars["mission/success"]
    ended_by_300 = sum(int(r["episodes"]) for r in rows)
    assert len(episodes) == len(scalars["uav_0/episode_reward"]) >= ended_by_300
    assert len({step for step, _ in episodes}) == len(episodes) and max(s for s, _ in episodes) <= 300
    assert (250, 1.0) not in episodes  # purged by the resumed run
    assert summary["episode"] >= len(episodes)
    window = [v for s, v in scalars["uav_0/arrived"] if s <= 100]
    assert sum(window) / len(window) == pytest.approx(float(rows[0]["success_rate"]))  # one UAV: arrival = success

    assert main(["eval", str(run), "--episodes", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    evaluation = read_scalars(run / "eval")
    assert evaluation["eval/tiny/success_rate"] == [(300, pytest.approx(result["success_rate"]))]
    assert [s for s, _ in evaluation["eval/tiny/uav_0/arrived"]] == [300]


def test_distill_writes_its_iterations_and_episodes(tmp_path: Path) -> None:
    run = tmp_path / "distilled"
    assert main(["distill", "--scenario", "tiny", "--iterations", "2", "--episodes", "1", "--updates", "5",
                 "--out", str(run)]) == 0
    scalars = read_scalars(run)
    rows = _rows(run / "distill.csv")
    assert [s for s, _ in scalars["distill/loss"]] == [int(r["env_steps"]) for r in rows]
    assert [v for _, v in scalars["distill/teacher_agreement"]] == pytest.approx(
        [float(r["teacher_agreement"]) for r in rows])
    assert len(scalars["mission/success"]) == len(scalars["uav_0/episode_reward"]) == 2


def test_session_board_counts_steps_from_the_world_events(tmp_path: Path) -> None:
    board = SessionBoard(tmp_path, uavs=2)
    for episode, steps in enumerate((7, 5)):
        board.event({"event": "uav_done", "uav": 0, "step": steps - 2, "outcome": "arrived", "reward": 19.0})
        board.event({"event": "uav_done", "uav": 1, "step": steps, "outcome": "collision", "reward": -20.0})
        board.event({"event": "episode_end", "episode": episode, "steps": steps, "success": False, "reward": -1.0})
    board.status({"state": "running", "total_steps": 12, "steps_per_s": 40.0})
    board.status({"state": "running", "total_steps": 0, "steps_per_s": math.nan})
    board.close()
    scalars = read_scalars(tmp_path)
    assert scalars["uav_0/arrived"] == [(5, 1.0), (10, 1.0)]
    assert scalars["uav_1/collision"] == [(7, 1.0), (12, 1.0)]
    assert scalars["mission/success"] == [(7, 0.0), (12, 0.0)]
    assert scalars["train/steps_per_s"] == [(12, 40.0)]
