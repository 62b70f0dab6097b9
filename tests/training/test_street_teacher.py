"""The street teacher: moves a wide camera can tell, and the camera that shows them."""

from __future__ import annotations

import numpy as np
import pytest

from training.teacher import BACK, DOWN, FRONT, LEFT, RIGHT, UP, StreetTeacher
from world import episode_seed, make_env
from world.scene import BEACON_RGBA

BEACON = np.array(BEACON_RGBA[:3]) * 255


def fly_street_teacher(scenario: str, episodes: int, close_in_deg: float = 0.0, layer_steps: int = 0,
                       **overrides) -> tuple[int, dict[str, int]]:
    env = make_env(scenario, **overrides)
    successes, endings = 0, {}
    try:
        for k in range(episodes):
            env.reset(seed=episode_seed(21, k))
            teachers = {a: StreetTeacher(env.config, env.city, env.positions[i], close_in_deg=close_in_deg,
                                         layer_steps=layer_steps, index=i)
                        for i, a in enumerate(env.possible_agents)}
            arrived = 0
            while env.agents:
                actions = {a: teachers[a].action(env.positions[int(a[4:])], env.target_xy) for a in env.agents}
                _, _, terms, truncs, infos = env.advance(actions)  # no frames: the teacher needs none
                for agent, info in infos.items():
                    if terms.get(agent) or truncs.get(agent):
                        ending = info.get("collided_with", info.get("outcome", "time limit"))
                        endings[ending] = endings.get(ending, 0) + 1
                        arrived += info.get("outcome") == "arrived"
            successes += arrived == env.config.n_uavs
    finally:
        env.close()
    return successes, endings


def test_the_street_teacher_flies_held_out_cities_without_touching_a_building_and_closing_in_late_meets_less():
    flown = {deg: fly_street_teacher("s1-held-out", 24, close_in_deg=deg, max_steps=200) for deg in (0.0, 45.0)}
    for successes, endings in flown.values():
        assert "building" not in endings and "time limit" not in endings, flown
        assert endings.get("arrived", 0) >= 60, flown  # of 72 flights; the rest meet another UAV
        assert successes >= 18, flown
    # Sideways at once puts every UAV on the beacon's line, where they meet; at 45 degrees off the nose, fewer do.
    assert flown[45.0][1].get("uav", 0) < flown[0.0][1].get("uav", 0), flown
    assert flown[45.0][0] > flown[0.0][0], flown
    # Each UAV on its own layer, two vertical steps apart: on the same episodes, none meets another.
    successes, endings = fly_street_teacher("s1-held-out", 24, close_in_deg=45.0, layer_steps=2, max_steps=200)
    assert endings == {"arrived": 72} and successes == 24, (successes, endings, flown)


def test_with_layers_each_uav_climbs_to_its_own_and_keeps_within_it():
    env = make_env("s1-cam150")
    try:
        env.reset(seed=0)
        start = np.array([8.0, 40.0, 10.0])
        target = np.array([180.0, 110.0])
        first = StreetTeacher(env.config, env.city, start, layer_steps=2, index=0)
        third = StreetTeacher(env.config, env.city, start, layer_steps=2, index=2)
        assert first.altitude == 10.0 and third.altitude == pytest.approx(16.4)  # 2 x 2 steps of 1.6 m
        assert first.actions(start, target) == (FRONT,)  # on a street already, at its layer
        position, climbs = start.copy(), 0
        while third.actions(position, target) == (UP,):  # up first, on the spot
            position[2] += env.config.step_vertical_m
            climbs += 1
        assert climbs == 4 and third.actions(position, target) == (FRONT,)
        assert third.layer_top == pytest.approx(18.0)  # one step of slack: 16.4 and 18.0 are its layer
        assert third.actions(np.array([8.0, 40.0, 18.0]), target) == (FRONT,)  # a step high: flies on
        assert third.actions(np.array([8.0, 40.0, 19.6]), target) == (DOWN,)  # above its layer: back down
        assert first.actions(np.array([8.0, 40.0, 11.6]), target) == (FRONT,)
        assert first.actions(np.array([8.0, 40.0, 13.2]), target) == (DOWN,)  # UAV 1's layer
        assert third.actions(np.array([160.0, 40.0, 16.4]), target) == (LEFT,)  # the same rule, one layer up
        flat = StreetTeacher(env.config, env.city, start)
        assert flat.actions(np.array([8.0, 40.0, 18.5]), target) == (FRONT,)  # without layers: never down
        with pytest.raises(ValueError, match="at or above the ceiling"):
            StreetTeacher(env.config, env.city, start, layer_steps=7, index=2)
        with pytest.raises(ValueError, match="layer_steps = 9 is out of range"):
            StreetTeacher(env.config, env.city, start, layer_steps=9)
    finally:
        env.close()


def test_its_moves_follow_from_where_the_uav_is_along_the_streets():
    env = make_env("s1-cam150")
    try:
        env.reset(seed=0)
        teacher = StreetTeacher(env.config, env.city, np.array([8.0, 40.0, 10.0]))
        target = np.array([180.0, 110.0])
        assert teacher.bands[0] == pytest.approx((0.85, 9.15)) and teacher.bands[1] == pytest.approx((35.85, 44.15))
        assert teacher.actions(np.array([8.0, 40.0, 10.0]), target) == (FRONT,)  # on a street: along it
        assert teacher.actions(np.array([100.0, 40.0, 10.0]), target) == (FRONT,)
        assert teacher.actions(np.array([8.0, 30.0, 10.0]), target) == (LEFT,)  # north to the next street
        assert teacher.actions(np.array([8.0, 14.0, 10.0]), target) == (LEFT,)  # north, even where south is nearer
        assert teacher.actions(np.array([8.0, 40.0, 6.0]), target) == (UP,)  # below its band: climb first
        # past the blocks: level with the target first, then into it
        assert teacher.actions(np.array([160.0, 40.0, 10.0]), target) == (LEFT,)
        assert teacher.actions(np.array([160.0, 150.0, 10.0]), target) == (RIGHT,)
        assert teacher.actions(np.array([160.0, 111.0, 10.0]), target) == (FRONT,)
        assert teacher.actions(np.array([190.0, 111.0, 10.0]), target) == (BACK,)
        late = StreetTeacher(env.config, env.city, np.array([8.0, 40.0, 10.0]), close_in_deg=45.0)
        assert late.actions(np.array([8.0, 30.0, 10.0]), target) == (LEFT,)  # the same west of the blocks
        assert late.actions(np.array([160.0, 40.0, 10.0]), target) == (LEFT,)  # beacon 74 degrees off: sideways
        assert late.actions(np.array([160.0, 100.0, 10.0]), target) == (FRONT,)  # 27 degrees: on east
        assert teacher.actions(np.array([160.0, 100.0, 10.0]), target) == (LEFT,)
        assert late.actions(np.array([176.0, 100.0, 10.0]), target) == (LEFT,)  # 68 degrees: now sideways
        assert late.actions(np.array([176.0, 108.0, 10.0]), target) == (FRONT,)  # level: into it
        # with a turn margin: into a street only well inside its band, sideways only well past the blocks
        wary = StreetTeacher(env.config, env.city, np.array([8.0, 40.0, 10.0]), turn_margin_m=1.5)
        assert wary.turn_bands[1] == pytest.approx((37.35, 42.65))
        assert teacher.actions(np.array([8.0, 36.5, 10.0]), target) == (FRONT,)  # inside the band, near its edge
        assert wary.actions(np.array([8.0, 36.5, 10.0]), target) == (LEFT,)  # on north, to its middle
        assert wary.actions(np.array([8.0, 40.0, 10.0]), target) == (FRONT,)
        assert wary.actions(np.array([100.0, 36.5, 10.0]), target) == (FRONT,)  # along a street: unchanged
        assert teacher.actions(np.array([156.5, 40.0, 10.0]), target) == (LEFT,)  # just past the blocks
        assert wary.actions(np.array([156.5, 40.0, 10.0]), target) == (FRONT,)  # on east, clear of the corner
        assert wary.actions(np.array([157.5, 40.0, 10.0]), target) == (LEFT,)
        with pytest.raises(ValueError, match="turn_margin_m"):
            StreetTeacher(env.config, env.city, np.array([8.0, 40.0, 10.0]), turn_margin_m=2.5)
        with pytest.raises(ValueError, match="close_in_deg"):
            StreetTeacher(env.config, env.city, np.array([8.0, 40.0, 10.0]), close_in_deg=90.0)
    finally:
        env.close()
    with pytest.raises(ValueError, match="layout 'blocks'"):
        wall = make_env("tiny-wall")
        try:
            StreetTeacher(wall.config, wall.city, wall.positions[0] if len(wall.positions) else np.zeros(3))
        finally:
            wall.close()


def beacon_pixels(frame: np.ndarray) -> int:
    return int((np.abs(frame.astype(int) - BEACON).sum(axis=2) < 60).sum())


def test_the_150_degree_camera_sees_the_beacon_from_the_end_of_an_outer_street_where_s1s_does_not():
    seen = {}
    for scenario in ("s1", "s1-cam150"):
        env = make_env(scenario)
        try:
            env.reset(seed=0)
            env._scene.place_target(np.array([180.0, 110.0]))
            seen[scenario] = beacon_pixels(env._scene.render_first_person(np.array([158.0, 40.0, 10.0])))
            ahead = beacon_pixels(env._scene.render_first_person(np.array([158.0, 110.0, 10.0])))
        finally:
            env.close()
        assert ahead > 5, scenario  # straight ahead, either camera shows it
    assert seen["s1"] == 0 and seen["s1-cam150"] > 20, seen
