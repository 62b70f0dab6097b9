"""The C51-Duel-IP policies shipped in the package fly their scenario: a few greedy episodes in-process succeed
far more often than the random policy does."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.agent import load_greedy_policy
from agents.policies import manifest, policy_files, shipped_scenarios
from training.evaluate import DEFAULT_EVAL_SEED, run_episodes
from world import ACTION_NAMES, make_env

pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")

EPISODES = 6


def test_both_scenarios_ship_c51_duel_ip_policies_for_every_uav():
    assert {"s1", "s2"} <= set(shipped_scenarios())
    for scenario in ("s1", "s2"):
        shipped = manifest(scenario)
        assert (shipped["algo"], shipped["policy"], shipped["scenario"]) == ("c51-duel", "ip", scenario)
        assert len(policy_files(scenario)) == make_env(scenario).config.n_uavs


@pytest.mark.parametrize("scenario", ["s1", "s2"])
def test_shipped_policies_fly_far_better_than_random(scenario):
    env = make_env(scenario)
    try:
        trained = {agent: load_greedy_policy(path) for agent, path in zip(env.possible_agents, policy_files(scenario),
                                                                          strict=True)}
        rng = np.random.default_rng(0)
        random = {agent: (lambda frame: int(rng.integers(len(ACTION_NAMES)))) for agent in env.possible_agents}
        # Seeds apart from both training's and `swarm eval`'s default.
        flown = run_episodes(env, trained, episodes=EPISODES, seed=DEFAULT_EVAL_SEED + 17)
        chance = run_episodes(env, random, episodes=EPISODES, seed=DEFAULT_EVAL_SEED + 17)
    finally:
        env.close()
    assert flown["success_rate"] >= 0.5, flown
    assert flown["success_rate"] - chance["success_rate"] >= 0.5, (flown, chance)


def test_the_generalist_policies_fly_cities_never_trained_on_far_better_than_random():
    shipped = manifest("generalist")
    assert (shipped["algo"], shipped["policy"], shipped["scenario"]) == ("c51-duel", "ip", "s1-wide-fresh-cam150")
    held_out = shipped["evaluation"]["conditions"][0]
    assert held_out["overrides"]["city_seeds"] == "0-999" and held_out["episodes"] >= 200  # as measured
    # Each UAV keeps to its flight level (the manifest's flight_levels), from the episode's step.
    flown, chance = fly_against_random("generalist", "s1-held-out-cam150", with_last=False)
    arrived = flown["outcomes"].get("arrived", 0)
    assert arrived - chance["outcomes"].get("arrived", 0) >= 3 * EPISODES // 2, (flown, chance)  # half the flights


def fly_against_random(folder: str, scenario: str, *, with_last: bool) -> tuple[dict, dict]:
    """A shipped folder's policies and random ones on the same 300-step episodes of ``scenario``: each UAV kept to
    its flight level from the episode's step, and given its last move ``with_last``."""
    env = make_env(scenario, max_steps=300)
    try:
        fliers = [load_greedy_policy(path) for path in policy_files(folder)]
        trained = {agent: lambda frame, last=None, act=act: act(frame, step=env.step_count, last=last)
                   for agent, act in zip(env.possible_agents, fliers, strict=True)}
        flown = run_episodes(env, trained, episodes=EPISODES, seed=DEFAULT_EVAL_SEED + 17, with_last=with_last)
        rng = np.random.default_rng(0)
        random = {agent: (lambda frame: int(rng.integers(len(ACTION_NAMES)))) for agent in env.possible_agents}
        chance = run_episodes(env, random, episodes=EPISODES, seed=DEFAULT_EVAL_SEED + 17)
    finally:
        env.close()
    return flown, chance


def test_the_last_move_generalist_flies_held_out_plans_far_better_than_random():
    shipped = manifest("generalist-lastmove")
    assert (shipped["algo"], shipped["policy"], shipped["scenario"]) == ("c51-duel", "ip", "mix-cam150")
    held_out = shipped["evaluation"]["held_out"]
    assert set(held_out) == {"family", "plans", "real"}  # as measured, 200 episodes a set
    assert all(result["episodes"] >= 200 for result in held_out.values())
    # Each UAV keeps to its flight level and is given its own last move (the files' "inputs").
    flown, chance = fly_against_random("generalist-lastmove", "plans-held-out-cam150", with_last=True)
    arrived = flown["outcomes"].get("arrived", 0)
    assert arrived - chance["outcomes"].get("arrived", 0) >= 3 * EPISODES // 2, (flown, chance)  # half the flights


def test_flying_policies_with_another_camera_than_they_were_trained_with_is_warned_of(tmp_path, capsys):
    from agents.policies import HERE
    from swarm.cli import main
    from swarm.launcher import LaunchConfig, Launcher
    from world import load_scenario
    from world.config import camera_mismatch

    warning = camera_mismatch("s1-wide-fresh-cam150", load_scenario("s1"))
    assert "fov_deg 90.0 here, 150.0 there" in warning and "'s1-wide-fresh-cam150'" in warning
    assert camera_mismatch("s1-wide-fresh-cam150", load_scenario("s1-held-out-cam150")) is None
    assert camera_mismatch("s1", load_scenario("s2")) is None  # another city, the same camera
    assert camera_mismatch("no-such-scenario", load_scenario("s1")) is None
    assert "image_size 42 here, 84 there" in camera_mismatch("s1", load_scenario("s1", image_size=42))

    generalist = str(HERE / "generalist")
    assert main(["eval", generalist, "--scenario", "s1", "--episodes", "1", "--max-steps", "3", "--json"]) == 0
    out, err = capsys.readouterr()
    assert err.startswith("swarm eval: warning: scenario 's1' has another camera") and err.count("\n") == 1
    assert json.loads(out)["warnings"] == [err.strip().removeprefix("swarm eval: warning: ")]
    assert main(["eval", generalist, "--scenario", "s1-held-out-cam150", "--episodes", "1", "--max-steps", "3",
                 "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["warnings"] == [] and "warning" not in err

    for scenario, warned in (("s1", True), ("s1-cam150", False)):  # swarm launch says it before starting
        launch = LaunchConfig(scenario=scenario, agents=3, mode="fly", out=tmp_path / scenario,
                              policy_dir=HERE / "generalist")
        found = Launcher(launch, say=lambda line: None)._camera_warning()
        assert (found is not None) == warned, found
    own = LaunchConfig(scenario="s1", agents=3, mode="fly", out=tmp_path / "own")  # s1's own shipped policies
    assert Launcher(own, say=lambda line: None)._camera_warning() is None
