"""`swarm eval SOURCE --label-with TEACHER`: a teacher's labels on a policy's own flights."""

from __future__ import annotations

import json

import pytest

from swarm.cli import main

GENERALIST = "agents/policies/generalist"
EPISODES = ["--scenario", "s1-held-out-cam150", "--episodes", "2", "--max-steps", "80"]


def _eval(capsys, argv: list[str]) -> dict:
    assert main(["eval", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_the_labels_cover_every_move_and_leave_the_flights_as_they_were(capsys, tmp_path):
    plain = _eval(capsys, [GENERALIST, *EPISODES])
    labelled = _eval(capsys, [GENERALIST, *EPISODES, "--label-with", "street"])
    assert labelled["outcomes"] == plain["outcomes"] and labelled["failures"] == plain["failures"]
    assert labelled["mean_reward"] == plain["mean_reward"]
    labels = labelled["teacher_labels"]
    assert labels["teacher"] == "street" and labels["layer_steps"] == 1  # the generalist's levels, one step apart
    arrived = labelled["outcomes"].get("arrived", 0)
    flown = arrived * labelled["mean_steps_to_arrival"] if arrived else 0.0
    flown += sum(failure["step"] for failure in labelled["failures"])
    assert labels["moves"] == pytest.approx(flown) and labels["moves"] > 0
    assert sum(part["moves"] for part in labels["by_reason"].values()) == labels["moves"]
    assert labels["failed_flights"] == len(labelled["failures"])
    assert sum(sum(r.values()) for r in labels["last_move_reasons"].values()) == labels["failed_flights"]
    # the generalist was distilled from this teacher; untrained networks of the same camera agree far less
    settings = tmp_path / "small.toml"
    settings.write_text("buffer_size = 200\nbatch_size = 8\n")
    untrained = tmp_path / "untrained"
    assert main(["train", "--scenario", "s1-cam150", "--steps", "1", "--config", str(settings), "--out",
                 str(untrained), "--no-progress"]) == 0
    capsys.readouterr()
    random_labels = _eval(capsys, [str(untrained), *EPISODES, "--label-with", "street"])["teacher_labels"]
    assert labels["agreement"] > 0.7 > random_labels["agreement"] + 0.2, (labels, random_labels)
    assert random_labels["layer_steps"] == 0  # a training run flies no rule
    assert random_labels["failed_flights"] == 6 and random_labels["last_move_against_label"] >= 1


def test_the_look_teacher_labels_give_its_reasons(capsys):
    labels = _eval(capsys, [GENERALIST, *EPISODES, "--label-with", "look"])["teacher_labels"]
    from training.teacher import LookTeacher

    assert set(labels["by_reason"]) <= set(LookTeacher.REASONS) and "climb" in labels["by_reason"]
    assert labels["by_reason"]["climb"]["moves"] >= 2  # UAVs 1 and 2 climb to their levels first


def test_labels_with_a_flying_teacher_are_refused_in_one_line(capsys):
    assert main(["eval", "--teacher", "look", "--scenario", "s1", "--label-with", "look"]) == 2
    err = capsys.readouterr().err
    assert "--label-with labels a SOURCE's flights" in err and err.count("\n") == 1
