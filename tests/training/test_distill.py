"""Distillation: a privileged route teacher and the pixel policies taught from it (DAgger)."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest

from swarm.cli import main
from training.distill import DistillConfig
from training.evaluate import greedy_action, load_policies, run_episodes
from training.metrics import EpisodeTally
from training.teacher import RouteTeacher
from world import episode_seed, make_env
from world.motion import first_static_contact

EPISODES = 40


def fly_teacher(scenario: str, episodes: int, **overrides) -> tuple[float, list]:
    env = make_env(scenario, **overrides)
    moves = []
    successes = 0
    try:
        for k in range(episodes):
            env.reset(seed=episode_seed(11, k))
            teachers = {a: RouteTeacher(env.config, env.city, env.positions[i])
                        for i, a in enumerate(env.possible_agents)}
            tally, step = EpisodeTally(), 0
            while env.agents:
                actions = {a: teachers[a].action(env.positions[int(a[4:])], env.target_xy) for a in env.agents}
                moves.extend((env.positions[int(a[4:])].copy(), act, env.city) for a, act in actions.items())
                _, rewards, terms, truncs, infos = env.step(actions)
                step += 1
                tally.add_step(rewards, terms, truncs, infos, step)
            successes += tally.success
    finally:
        env.close()
    return successes / episodes, moves


def test_the_teacher_finds_the_opening_of_every_wall():
    success, _ = fly_teacher("tiny-wall", EPISODES, city_seeds="0-999")
    assert success >= 0.95


def test_the_teacher_never_plans_a_move_into_a_building():
    _, moves = fly_teacher("s1-wide", 3, city_seeds="0-999", max_steps=120)
    env = make_env("s1")
    deltas = {2: (4.0, 0, 0), 3: (-4.0, 0, 0), 4: (0, 4.0, 0), 5: (0, -4.0, 0), 0: (0, 0, 1.6), 6: (0, 0, 0)}
    assert len(moves) > 100
    for position, action, city in moves:
        contact = first_static_contact(position, np.array(deltas[action]), city, env.config.uav_radius_m)
        assert contact is None or contact.what != "building", (position, action)
    env.close()


def test_distilled_policies_learn_to_pass_the_walls_they_were_taught_on(tmp_path, capsys):
    run = tmp_path / "taught"
    argv = ["distill", "--scenario", "tiny-wall", "--out", str(run), "--iterations", "8", "--episodes", "20",
            "--updates", "300"]
    assert main(argv) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["iteration"] == 7 and last["frames_per_uav"] > 1000
    assert last["teacher_agreement"] > 0.85  # flying on its own, it moves as the teacher would
    assert len(list((run / "snapshots").iterdir())) == 8
    networks, scenario = load_policies(run)  # a run folder like a trained one: eval, export, fly take it
    assert scenario == "tiny-wall" and len(networks) == 1
    env = make_env("tiny-wall")  # its eight training walls, with starts and target phases never flown
    rng = np.random.default_rng(0)
    try:
        taught = run_episodes(env, {"uav_0": functools.partial(greedy_action, networks[0])}, episodes=EPISODES,
                              seed=77)["success_rate"]
        straight = run_episodes(env, {"uav_0": lambda frame: 2}, episodes=EPISODES, seed=77)["success_rate"]
        random = run_episodes(env, {"uav_0": lambda frame: int(rng.integers(7))}, episodes=EPISODES,
                              seed=77)["success_rate"]
    finally:
        env.close()
    assert taught >= straight + 0.2 and taught >= random + 0.4, (taught, straight, random)


def test_bad_distill_settings_are_one_line_errors(tmp_path, capsys):
    for argv, message in (
        (["--iterations", "0"], "iterations = 0 is out of range"),
        (["--beta", "1.5"], "beta = 1.5 is out of range"),
        (["--scenario", "nowhere"], "unknown scenario 'nowhere'"),
    ):
        assert main(["distill", "--out", str(tmp_path / "x"), *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
    with pytest.raises(ValueError, match="max_frames = 0"):
        DistillConfig(max_frames=0)
