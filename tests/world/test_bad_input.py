"""Bad input raises an error that names the value and what is allowed."""

from __future__ import annotations

import numpy as np
import pytest

from world import WorldConfig, load_scenario, make_env


@pytest.fixture(scope="module")
def env():
    env = make_env("s1")
    yield env
    env.close()


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (7, "action 7 for 'uav_0' is out of range: 0..6"),
        (-1, "action -1 for 'uav_0' is out of range: 0..6"),
        (2.5, "action 2.5 for 'uav_0' has type float"),
        ("3", "action '3' for 'uav_0' has type str"),
        (True, "action True for 'uav_0' has type bool"),
        (None, "action None for 'uav_0' has type NoneType"),
    ],
)
def test_bad_actions(env, action, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
        env.step({"uav_0": action, "uav_1": 6, "uav_2": 6})


def test_numpy_integers_are_fine(env):
    env.reset(seed=0)
    _, rewards, *_ = env.step({"uav_0": np.int64(2), "uav_1": np.array(6), "uav_2": 6})
    assert set(rewards) == {"uav_0", "uav_1", "uav_2"} and rewards["uav_0"] > 0  # front: toward the target


def test_action_for_an_unknown_uav(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agent 'uav_9'"):
        env.step({"uav_0": 6, "uav_1": 6, "uav_2": 6, "uav_9": 6})


def test_action_for_a_finished_uav_and_missing_actions(env):
    env.reset(seed=0)
    # A few 4 m moves back from x=8 leave the city: keep going until uav_0 is out.
    while "uav_0" in env.agents:
        env.step({a: (3 if a != "uav_2" else 6) for a in env.agents})
    assert "uav_2" in env.agents
    with pytest.raises(ValueError, match="action for 'uav_0', which has finished"):
        env.step({"uav_0": 6, "uav_2": 6})
    with pytest.raises(ValueError, match=r"no action for live agent\(s\) \['uav_2'\]"):
        env.step({})
    with pytest.raises(ValueError, match="must be a dict"):
        env.step([6])


def test_step_after_the_episode_is_over():
    env = make_env("tiny", max_steps=1)
    try:
        env.reset(seed=0)
        env.step({"uav_0": 6})
        with pytest.raises(ValueError, match="call reset"):
            env.step({"uav_0": 6})
    finally:
        env.close()


def test_unknown_scenario():
    from world import list_scenarios

    names = list_scenarios()
    assert {"s1", "s2", "tiny", "helsinki", "helsinki-held-out", "plans", "plans-held-out"} <= set(names)
    with pytest.raises(ValueError) as caught:
        load_scenario("s9")
    assert str(caught.value) == f"unknown scenario 's9': one of {', '.join(names)} or a .toml path is allowed"


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"arrival_radius_m": -1.0}, "arrival_radius_m=-1.0 is out of range"),
        ({"max_steps": 0}, "max_steps=0 is out of range: an integer >= 1"),
        ({"renderer": "vulkan"}, "renderer='vulkan' is unknown: one of tiny, egl"),
        ({"image_size": 8}, "image_size=8 is out of range"),
        ({"target_speed_mps": -0.8}, "target_speed_mps=-0.8 is out of range"),
        ({"starts": ((300.0, 10.0, 10.0),)}, r"starts\[0\]=\(300.0, 10.0, 10.0\) is out of range"),
        ({"starts": ((10.0, 10.0, 99.0),)}, r"starts\[0\]=.* is out of range"),
        ({"villa_height_m": (2.0, 40.0)}, "villas must be below ceiling_m=30.0"),
        ({"tall_height_m": (10.0, 40.0)}, "tall roofs must be above ceiling_m=30.0"),
        ({"target_zone": (150.0, 10.0, 120.0, 20.0)}, r"target_zone=.* is out of range"),
        ({"colour": "red"}, r"unknown world config field\(s\) \['colour'\]"),
    ],
)
def test_config_values_out_of_range(changes, message):
    with pytest.raises(ValueError, match=message):
        load_scenario("s1", **changes)


def test_starts_inside_a_building_or_too_close_are_refused():
    cfg = load_scenario("s1")
    with pytest.raises(ValueError, match="touches a building"):
        make_env("s1", starts=((30.0, 20.0, 10.0),))  # inside the first block
    with pytest.raises(ValueError, match="too close"):
        make_env("s1", starts=((8.0, 40.0, 10.0), (8.0, 41.0, 10.0)))
    assert isinstance(cfg, WorldConfig)


def test_egl_when_unavailable_says_so_or_works():
    try:
        env = make_env("tiny", renderer="egl")
    except ValueError as exc:
        assert "renderer='egl' is not available" in str(exc)
    else:
        try:
            frame = env.reset(seed=0)[0]["uav_0"]
            assert frame.shape == (84, 84, 3)
        finally:
            env.close()
