"""Giving way: the teacher waits for a UAV its own camera shows close ahead, and students are taught it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from swarm.cli import main
from training.distill import GIVE_WAY_FLAG, DistillConfig, Distiller
from training.evaluate import DEFAULT_EVAL_SEED, load_policies, teacher_actors
from training.teacher import FRONT, HOVER, GiveWay, StreetTeacher, make_teacher
from world import make_env

MEETINGS = (55, 85, 93, 123)
"""Episodes (offsets from the evaluation seed) of ``s1-wide-fresh-cam150`` in which two UAVs flown by the bare
street teacher meet: in each, one flies east into a UAV moving sideways across its path, which it sees."""


def test_a_uav_gives_way_only_to_a_uav_its_camera_shows_close_ahead():
    env = make_env("s1-cam150")
    try:
        env.reset(seed=0)
        here = np.array([8.0, 40.0, 10.0])
        target = np.array([180.0, 110.0])
        street = StreetTeacher(env.config, env.city, here)
        teacher = GiveWay(street, env.config, env.city, 8.0)
        assert street.actions(here, target) == (FRONT,)
        assert teacher.actions(here, target) == (FRONT,)  # alone
        assert teacher.actions(here, target, [np.array([13.0, 40.0, 10.0])]) == (HOVER,)  # 5 m ahead
        assert teacher.actions(here, target, [np.array([13.0, 36.0, 11.6])]) == (HOVER,)  # ahead, aside, a step up
        for unseen in ([3.0, 40.0, 10.0],  # behind
                       [8.0, 44.0, 10.0],  # beside: 90 degrees off the nose, out of a 150-degree view
                       [9.5, 46.0, 10.0],  # ahead but 83 degrees off the nose
                       [20.0, 40.0, 10.0]):  # ahead, beyond 8 m
            assert teacher.actions(here, target, [np.array(unseen)]) == (FRONT,), unseen
        # The same UAV 5 m ahead, with a building between: not in the frame, so no reason to wait.
        walled = GiveWay(street, env.config, SimpleNamespace(box_min=np.array([[10.0, 35.0, 0.0]]),
                                                             box_max=np.array([[11.0, 45.0, 20.0]])), 8.0)
        assert walled.actions(here, target, [np.array([13.0, 40.0, 10.0])]) == (FRONT,)
        assert isinstance(make_teacher("street", env.config, env.city, here, give_way_m=8.0), GiveWay)
        assert isinstance(make_teacher("street", env.config, env.city, here), StreetTeacher)
        with pytest.raises(ValueError, match="give_way_m = 31 is out of range"):
            make_teacher("street", env.config, env.city, here, give_way_m=31)
    finally:
        env.close()


def fly(episodes: tuple[int, ...], give_way_m: float) -> dict[str, int]:
    """Endings of the flights of the street teacher (close-in 45 degrees, turn margin 1.5 m) in those episodes."""
    env = make_env("s1-wide-fresh-cam150", max_steps=300)
    endings: dict[str, int] = {}
    try:
        actors = teacher_actors(env, "street", 45.0, 1.5, give_way_m=give_way_m)
        for k in episodes:
            env.reset(seed=DEFAULT_EVAL_SEED + k)
            while env.agents:  # no frames are rendered: the teacher needs none
                _, _, terms, truncs, infos = env.advance({a: actors[a](None) for a in env.agents})
                for agent, info in infos.items():
                    if terms[agent] or truncs[agent]:
                        ending = info.get("collided_with", info["outcome"])
                        endings[ending] = endings.get(ending, 0) + 1
    finally:
        env.close()
    return endings


def test_giving_way_removes_the_meetings_the_bare_teacher_has():
    assert fly(MEETINGS, 0.0).get("uav", 0) >= 2 * len(MEETINGS)  # both UAVs of every meeting end there
    assert fly(MEETINGS, 8.0) == {"arrived": 3 * len(MEETINGS)}


def test_a_run_can_start_from_another_runs_networks_and_frames(tmp_path, capsys):
    settings = ["--scenario", "tiny-wall", "--episodes", "2", "--updates", "5", "--max-steps", "30",
                "--augment", "none"]
    source, tuned = tmp_path / "source", tmp_path / "tuned"
    assert main(["distill", "--out", str(source), "--iterations", "2", *settings]) == 0
    capsys.readouterr()
    config = DistillConfig(scenario="tiny-wall", episodes_per_iteration=2, updates_per_iteration=5, max_steps=30,
                           augment="none", seed=9, iterations=1, init_from=str(source))
    start = Distiller(config, tuned, announce=lambda line: None)
    try:
        before, _ = load_policies(source)
        for x, y in zip(before[0].state_dict().values(), start.learners[0].online.state_dict().values(), strict=True):
            assert torch.equal(x, y)
        state = json.loads((source / "checkpoint.json").read_text())["distilled"]["state"]
        assert start.serial == state["serial"] and start.count[0] == state["serial"][0]
        for _, _, frames, labels in state["segments"][0]:  # linked into the new run: it resumes on its own
            assert (tuned / frames).samefile(source / frames) and (tuned / labels).is_file()
        start.run()
    finally:
        start.env.close()
    # A smaller ring keeps the source's latest frames only, and links only the files that hold them.
    small = Distiller(dataclasses.replace(config, max_frames=10), tmp_path / "small", announce=lambda line: None)
    try:
        end = state["serial"][0]
        kept = [seg for seg in state["segments"][0] if seg[1] > end - 10]
        assert small.count[0] == 10 and len(kept) < len(state["segments"][0])
        assert sorted(p.name for p in (tmp_path / "small" / "distill-frames").iterdir()) == sorted(
            Path(name).name for seg in kept for name in seg[2:])
    finally:
        small.env.close()
    assert main(["distill", "--resume", str(tuned), "--iterations", "2"]) == 0
    capsys.readouterr()
    resumed = json.loads((tuned / "checkpoint.json").read_text())["distilled"]
    assert resumed["config"]["init_from"] == str(source) and resumed["state"]["iteration"] == 2
    assert resumed["state"]["serial"][0] > state["serial"][0]
    # A source that does not exist, or has another number of UAVs, is a one-line error.
    assert main(["distill", "--out", str(tmp_path / "a"), "--init-from", str(tmp_path / "nowhere"), *settings]) == 2
    assert "does not exist: give a run folder, a snapshot folder or a policy folder" in capsys.readouterr().err
    assert main(["distill", "--out", str(tmp_path / "b"), "--init-from", str(source), "--scenario", "s1-held-out",
                 "--iterations", "1"]) == 2
    err = capsys.readouterr().err
    assert "has 1 UAVs' networks, scenario 's1-held-out' has 3 UAVs" in err and err.count("\n") == 1


def test_frames_where_the_teacher_gave_way_make_a_fixed_share_of_every_batch(tmp_path):
    config = DistillConfig(scenario="tiny-wall", updates_per_iteration=30, batch_size=64, give_way_m=8.0,
                           augment="none")
    distiller = Distiller(config, Path(tmp_path / "run"), announce=lambda line: None)
    try:
        plain = np.zeros((84, 84, 3), dtype=np.uint8)
        marked = np.full((84, 84, 3), 255, dtype=np.uint8)
        for _ in range(500):
            distiller._store(0, plain, 1 << FRONT)
        for _ in range(2):
            distiller._store(0, marked, (1 << HOVER) | GIVE_WAY_FLAG)
        learner = distiller.learners[0]
        seen: list[int] = []
        augmented = learner.augmented

        def spy(packed):
            seen.append(int((packed[:, :100] == 255).all(axis=1).sum()))
            return augmented(packed)

        learner.augmented = spy
        distiller._learn()
        # 1/16 of 64 drawn from the 2 marked frames among 502, and the rest uniformly (which hits them too, rarely)
        assert len(seen) == 30 and min(seen) >= 4 and sum(seen) < 4 * 30 + 30
        # Without marked frames, batches are uniform draws as before.
        distiller.labels[0][:] &= ~np.uint8(GIVE_WAY_FLAG)
        seen.clear()
        distiller._learn()
        assert len(seen) == 30 and sum(seen) < 30  # about 8 expected (2 frames in 502), against 120
    finally:
        distiller.env.close()


def test_bad_give_way_settings_are_one_line_errors(tmp_path, capsys):
    for argv, message in (
        (["distill", "--out", str(tmp_path / "x"), "--give-way", "-1"], "give_way_m = -1.0 is out of range"),
        (["eval", "--teacher", "street", "--scenario", "s1", "--give-way", "40"], "give_way_m = 40.0 is out of range"),
        (["eval", "agents/policies/s1", "--give-way", "8"], "--give-way goes with --teacher"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err


def test_encounter_frames_show_another_uav_ahead_and_leave_the_world_as_it_was(tmp_path):
    config = DistillConfig(scenario="s1-held-out-cam150", teacher="street", close_in_deg=45.0, give_way_m=8.0,
                           encounters=1.0, max_steps=20, augment="none")
    distiller = Distiller(config, Path(tmp_path / "run"), announce=lambda line: None)
    env = distiller.env
    try:
        env.reset(seed=3)
        before = env.observe("uav_0")
        positions = env.positions.copy()
        ahead = env.positions[0] + np.array([5.0, 0.0, 0.0])
        shown = env.observe_as_if("uav_0", {1: ahead})
        assert not np.array_equal(shown, before)  # uav_1 in the picture, 5 m ahead
        assert np.array_equal(env.observe("uav_0"), before) and np.array_equal(env.positions, positions)
        teacher = distiller._teacher(env.positions[0], 0)
        for _ in range(300):
            distiller._store_encounter("uav_0", teacher)
        labels = distiller.labels[0][: distiller.count[0]]
        assert distiller.count[0] > 100 and np.all(labels & GIVE_WAY_FLAG)  # some places are inside buildings
        waits = int(np.sum(labels == (1 << HOVER) | GIVE_WAY_FLAG))
        assert 0.2 * len(labels) < waits < 0.8 * len(labels)  # within range and beyond it, about as often
        assert np.array_equal(env.observe("uav_0"), before) and np.array_equal(env.positions, positions)
        with pytest.raises(ValueError, match="encounters = 0.5 needs give_way_m above 0"):
            DistillConfig(encounters=0.5)
        with pytest.raises(ValueError, match="encounters = 2 is out of range"):
            DistillConfig(encounters=2, give_way_m=8.0)
    finally:
        env.close()
