"""PettingZoo's own checkers, seeding to the byte, and several worlds in one process."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from world import make_env


@pytest.mark.parametrize("scenario", ["tiny", "s1", "s2"])
def test_pettingzoo_parallel_api(scenario):
    env = make_env(scenario)
    try:
        parallel_api_test(env, num_cycles=300)
    finally:
        env.close()


@pytest.mark.parametrize("scenario", ["tiny", "s1"])
def test_pettingzoo_seed_test(scenario):
    made = []

    def factory():
        made.append(make_env(scenario))
        return made[-1]

    try:
        parallel_seed_test(factory, num_cycles=100)
    finally:
        for env in made:
            env.close()


def rollout(env, seed, steps=40, action_seed=3):
    rng = np.random.default_rng(action_seed)
    observations, _ = env.reset(seed=seed)
    frames = [observations[a].tobytes() for a in sorted(observations)]
    for _ in range(steps):
        if not env.agents:
            observations, _ = env.reset()
        else:
            observations, *_ = env.step({a: int(rng.integers(7)) for a in env.agents})
        frames.extend(observations[a].tobytes() for a in sorted(observations))
    return frames


def test_same_seed_gives_byte_identical_frames_and_another_seed_does_not():
    a, b = make_env("s1"), make_env("s1")
    try:
        first = rollout(a, seed=11)
        assert first == rollout(b, seed=11)
        assert first != rollout(b, seed=12)
        # Re-seeding the same env replays it exactly, whatever came before.
        assert rollout(a, seed=11) == first
    finally:
        a.close()
        b.close()


def test_reset_without_seed_carries_on_the_same_generator():
    a, b = make_env("tiny"), make_env("tiny")
    try:
        a.reset(seed=5)
        b.reset(seed=5)
        second_a, _ = a.reset()
        second_b, _ = b.reset()
        assert second_a["uav_0"].tobytes() == second_b["uav_0"].tobytes()
        third, _ = a.reset(seed=5)
        assert third["uav_0"].tobytes() != second_a["uav_0"].tobytes()
    finally:
        a.close()
        b.close()


def test_two_worlds_in_one_process_do_not_disturb_each_other():
    alone = make_env("s1")
    reference = rollout(alone, seed=4, steps=10)
    alone.close()
    s1, tiny = make_env("s1"), make_env("tiny")
    try:
        tiny.reset(seed=1)
        rng = np.random.default_rng(0)
        observations, _ = s1.reset(seed=4)
        frames = [observations[a].tobytes() for a in sorted(observations)]
        act_rng = np.random.default_rng(3)
        for _ in range(10):
            if tiny.agents:
                tiny.step({"uav_0": int(rng.integers(7))})
            else:
                tiny.reset()
            if not s1.agents:
                observations, _ = s1.reset()
            else:
                observations, *_ = s1.step({a: int(act_rng.integers(7)) for a in s1.agents})
            frames.extend(observations[a].tobytes() for a in sorted(observations))
        assert frames == reference
    finally:
        s1.close()
        tiny.close()


def test_observations_match_their_space():
    env = make_env("s2")
    try:
        observations, infos = env.reset(seed=0)
        assert sorted(observations) == env.possible_agents == ["uav_0", "uav_1", "uav_2"]
        for agent, frame in observations.items():
            assert env.observation_space(agent).contains(frame)
            assert frame.dtype == np.uint8 and frame.shape == (84, 84, 3)
            assert frame.std() > 10  # a real picture, not a blank frame
    finally:
        env.close()


def test_time_limit_truncates_and_says_so():
    env = make_env("tiny", max_steps=3)
    try:
        env.reset(seed=0)
        for step in range(3):  # noqa: B007 - the count is checked after the loop
            _, _, terms, truncs, infos = env.step({"uav_0": 6})
        assert step == 2 and truncs == {"uav_0": True} and terms == {"uav_0": False}
        assert infos["uav_0"]["outcome"] == "time_limit"
        assert env.agents == []
    finally:
        env.close()
