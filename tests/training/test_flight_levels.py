"""Flight levels: each UAV climbs to a level of its own and flies it, so that paths crossing at one moment
do not meet; a distillation teaches each network at its level, and every flier of its policies keeps to it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import levels as onboard
from agents.agent import AgentConfig, Policy, load_greedy_policy
from deploy.export import read_policy_info
from swarm.cli import main
from swarm.fabric.actions import ACTION_NAMES
from training.distill import DistillConfig, Distiller
from training.evaluate import load_actors, with_flight_levels
from training.levels import UP, VERTICAL, climb_steps, level_action, run_flight_levels
from world import make_env

LEFT, RIGHT = ACTION_NAMES.index("left"), ACTION_NAMES.index("right")


def test_a_levelled_uav_climbs_then_never_moves_up_or_down():
    up_first = torch.tensor([[9.0, 8.0, 1.0, 0.0, 3.0, 2.0, 0.5]])  # up is its best move, down the next
    assert level_action(up_first, None, None) == UP  # no level: the best move, with or without a step
    assert [level_action(up_first, step, 2) for step in range(4)] == [UP, UP, 4, 4]
    assert level_action(up_first, 0, 0) == 4  # level at once: UAV 0 keeps its take-off altitude
    rng = np.random.default_rng(0)
    for _ in range(200):
        assert level_action(rng.normal(size=7), int(rng.integers(3, 50)), 3) not in VERTICAL
    with pytest.raises(ValueError, match="needs the episode's step"):
        level_action(up_first, None, 1)
    # The onboard flier's rule (torch only, the moves named by the file) chooses the same moves.
    up, down = onboard.vertical_moves(ACTION_NAMES)
    for _ in range(200):
        q, step, climb = rng.normal(size=7), int(rng.integers(0, 6)), [None, 0, 1, 2, 4][int(rng.integers(5))]
        assert onboard.level_action(q, step, climb, up, down) == level_action(q, step, climb)
    assert [climb_steps(2, uav) for uav in range(3)] == [0, 2, 4] and climb_steps(0, 2) is None
    with pytest.raises(ValueError, match="flight_levels = 9 is out of range"):
        climb_steps(9, 1)


def cross(levels: int) -> dict[str, str]:
    """Two UAVs 8 m apart in the take-off strip flying at each other (left and right), with ``levels``: how
    each flight ended after 4 steps (or 'flying')."""
    env = make_env("s1-cam150", starts=((8.0, 40.0, 10.0), (8.0, 48.0, 10.0)), start_jitter_m=0.0, max_steps=50)
    moves = {"uav_0": LEFT, "uav_1": RIGHT}
    endings = dict.fromkeys(moves, "flying")
    try:
        env.reset(seed=0)
        for step in range(4):
            actions = {}
            for agent in env.agents:
                uav = env.possible_agents.index(agent)
                q = torch.full((7,), -1.0)
                q[moves[agent]] = 1.0
                actions[agent] = level_action(q, step, climb_steps(levels, uav) if levels else None)
            if not actions:
                break
            _, _, terminated, _, infos = env.step(actions)
            for agent, done in terminated.items():
                if done:
                    endings[agent] = infos[agent].get("collided_with", infos[agent]["outcome"])
        altitudes = env.positions[:, 2].tolist()
    finally:
        env.close()
    endings["altitudes"] = altitudes
    return endings


def test_two_uavs_whose_paths_cross_meet_at_one_altitude_and_pass_on_their_levels():
    assert cross(0) == {"uav_0": "uav", "uav_1": "uav", "altitudes": pytest.approx([10.0, 10.0])}
    assert cross(1) == {"uav_0": "flying", "uav_1": "flying", "altitudes": pytest.approx([10.0, 11.6])}


@pytest.fixture(scope="module")
def levelled_run(tmp_path_factory) -> Path:
    """A tiny distillation with flight levels 1 (two episodes of 8 steps, a few updates)."""
    run = tmp_path_factory.mktemp("levels") / "run"
    config = DistillConfig(scenario="s1-wide-fresh-cam150", seed=3, iterations=1, episodes_per_iteration=2,
                           updates_per_iteration=4, max_steps=8, teacher="street", close_in_deg=45.0,
                           turn_margin_m=1.5, flight_levels=1, augment="none")
    distiller = Distiller(config, run, announce=lambda text: None)
    altitudes = []
    original = distiller.env.step

    def step(actions):  # every UAV's altitude after each step of the collection
        out = original(actions)
        altitudes.append((distiller.env.step_count, distiller.env.positions[:, 2].copy()))
        return out

    distiller.env.step = step
    distiller.run()
    assert sum(steps == 1 for steps, _ in altitudes) == 2  # two episodes
    climbed = np.array([heights for steps, heights in altitudes if steps >= 2])
    # Each UAV at its own level once climbed (UAV i climbs i steps of 1.6 m): never up or down after.
    start = climbed[0, 0]
    assert len(climbed) >= 8 and np.allclose(climbed, start + 1.6 * np.arange(3), atol=1e-6)
    # The climb's frames are not stored: UAV i stored i fewer frames an episode than UAV 0.
    assert distiller.serial[0] - distiller.serial[2] == 2 * 2 and distiller.serial[0] - distiller.serial[1] == 2
    return run


def test_a_levelled_run_exports_and_flies_its_levels(levelled_run, tmp_path, capsys):
    assert run_flight_levels(levelled_run) == 1
    frame = np.zeros((84, 84, 3), np.uint8)
    actors, _, kind = load_actors(levelled_run)  # swarm eval of the run folder
    assert kind == "run"
    assert [actor(frame, step=0) == UP for actor in actors] == [False, True, True]
    assert actors[2](frame, step=1) == UP and actors[2](frame, step=2) not in VERTICAL

    assert main(["export", str(levelled_run), "--all", str(tmp_path / "policies")]) == 0
    manifest = json.loads((tmp_path / "policies" / "manifest.json").read_text())
    assert manifest["flight_levels"] == 1
    assert [read_policy_info(tmp_path / "policies" / f"uav{i}.pt")["climb_steps"] for i in range(3)] == [0, 1, 2]
    folder_actors, _, _ = load_actors(tmp_path / "policies")  # swarm eval of the policy folder
    assert main(["eval", str(tmp_path / "policies"), "--episodes", "1", "--max-steps", "3"]) == 0
    assert "flight levels:       each UAV climbs 0, 1, 2 vertical steps at take-off" in capsys.readouterr().out
    for uav in range(3):
        act = load_greedy_policy(tmp_path / "policies" / f"uav{uav}.pt")  # as an agent process flies it
        flown = [act(frame, step=step) for step in range(6)]
        assert flown[:uav] == [UP] * uav and not set(flown[uav:]) & set(VERTICAL)
        assert flown == [folder_actors[uav](frame, step=step) for step in range(6)]
    with pytest.raises(ValueError, match="needs the episode's step"):
        load_greedy_policy(tmp_path / "policies" / "uav1.pt")(frame)

    # The agent process: the step comes with each observation's key (world stream, episode, step).
    policy = Policy(AgentConfig(mode="fly", uav=2, policy=tmp_path / "policies" / "uav2.pt"))
    chosen = [policy.act(0, frame, 0.0, False, False, step == 0, step, key=(1, 0, step)) for step in range(4)]
    assert chosen[:2] == [UP, UP] and not set(chosen[2:]) & set(VERTICAL)

    # One UAV's file, exported alone from the run, carries its climb too.
    assert main(["export", str(levelled_run), "--uav", "1", "--out", str(tmp_path / "one.pt")]) == 0
    assert read_policy_info(tmp_path / "one.pt")["climb_steps"] == 1


def test_eval_flies_the_same_networks_with_another_rule_or_none(levelled_run, tmp_path, capsys):
    frame = np.zeros((84, 84, 3), np.uint8)
    actors, _, _ = load_actors(levelled_run)
    bare = with_flight_levels(actors, 0)  # no rule: the network's own best move, climbing or not
    wider = with_flight_levels(actors, 2)  # UAV i climbs 2i steps
    for uav, actor in enumerate(actors):
        scores = actor.args[0].q_values(torch.from_numpy(frame).unsqueeze(0))
        assert bare[uav](frame, step=0) == int(scores.argmax()) == bare[uav](frame, step=50)
        assert [wider[uav](frame, step=s) == UP for s in range(2 * uav)] == [True] * (2 * uav)
        assert wider[uav](frame, step=2 * uav) not in VERTICAL
    assert main(["eval", str(levelled_run), "--flight-levels", "0", "--episodes", "1", "--max-steps", "3",
                 "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["flight_levels"] == 0 and "climb_steps" not in result
    assert main(["eval", str(levelled_run), "--flight-levels", "2", "--episodes", "1", "--max-steps", "3"]) == 0
    said = capsys.readouterr().out
    assert "each UAV climbs 0, 2, 4 vertical steps at take-off, then flies level (--flight-levels" in said
    assert main(["eval", str(levelled_run), "--flight-levels", "9", "--episodes", "1"]) == 2
    assert "flight_levels = 9 is out of range" in capsys.readouterr().err
    assert main(["eval", "--teacher", "look", "--scenario", "s1", "--flight-levels", "1", "--episodes", "1"]) == 2
    assert "--flight-levels sets a SOURCE's rule" in capsys.readouterr().err


def test_an_ensemble_keeps_its_members_levels_and_refuses_members_that_differ(levelled_run, tmp_path, capsys):
    assert main(["export", str(levelled_run), str(levelled_run), "--all", str(tmp_path / "ens")]) == 0
    assert json.loads((tmp_path / "ens" / "manifest.json").read_text())["flight_levels"] == 1
    assert read_policy_info(tmp_path / "ens" / "uav2.pt")["climb_steps"] == 2
    level = DistillConfig(scenario="s1-wide-fresh-cam150", seed=4, iterations=1, episodes_per_iteration=1,
                          updates_per_iteration=1, max_steps=3, teacher="street", augment="none")
    Distiller(level, tmp_path / "level", announce=lambda text: None).run()  # the same UAVs, all at one altitude
    assert main(["export", str(levelled_run), str(tmp_path / "level"), "--all", str(tmp_path / "mixed")]) == 2
    assert "has flight_levels 0" in capsys.readouterr().err and not (tmp_path / "mixed" / "uav0.pt").exists()


def test_flight_levels_are_checked_before_anything_runs():
    with pytest.raises(ValueError, match="layers the teacher itself"):
        DistillConfig(teacher="street", flight_levels=1, layer_steps=2)
    with pytest.raises(ValueError, match="needs teacher = 'street'"):
        DistillConfig(teacher="route", flight_levels=1)
    with pytest.raises(ValueError, match="flight_levels = -1 is out of range"):
        DistillConfig(teacher="street", flight_levels=-1)


def test_the_onboard_rule_reader_reads_every_file_as_the_training_copy_does():
    from training.levels import policy_climb

    cases = [{}, {"rule": "none"}, {"climb_steps": 2}, {"rule": "flight-level", "climb_steps": 0},
             {"rule": "flight-level"}, {"rule": "none", "climb_steps": 1}, {"rule": "formation"},
             {"rule": "flight-level", "climb_steps": "2"}, "not a dict"]
    for info in cases:
        outcomes = []
        for read in (policy_climb, onboard.policy_climb):
            try:
                outcomes.append(read(info, "policy.pt"))
            except ValueError as exc:
                outcomes.append(str(exc))
        assert outcomes[0] == outcomes[1], info
    assert policy_climb({"climb_steps": 2}, "p") == 2 and policy_climb({}, "p") is None
