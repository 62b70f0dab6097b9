"""A UAV never passes through anything: each kind of collision ends it with -20 and says with what."""

from __future__ import annotations

import numpy as np
import pytest

from world import ACTION_NAMES

UP, DOWN, FRONT, BACK, LEFT, RIGHT, HOVER = range(7)


def step_one(env, action):
    env.reset(seed=0)
    _, rewards, terms, truncs, infos = env.step({"uav_0": action})
    return rewards["uav_0"], terms["uav_0"], truncs["uav_0"], infos["uav_0"], env


def test_action_names_follow_the_paper():
    assert ACTION_NAMES == ("up", "down", "front", "back", "left", "right", "hover")


def test_flying_into_a_wall_ends_the_uav(make_field):
    env = make_field([((12.0, 0.0, 0.0), (20.0, 40.0, 30.0))])
    reward, term, trunc, info, env = step_one(env, FRONT)
    assert (reward, term, trunc) == (-20.0, True, False)
    assert info["outcome"] == "collision" and info["collided_with"] == "building"
    # It stopped at the wall's surface, its sphere touching it, not inside it.
    assert env.positions[0][0] == pytest.approx(12.0 - env.config.uav_radius_m)
    assert env.agents == []


def test_a_thin_wall_cannot_be_crossed_in_one_step(make_field):
    # Both ends of the 4 m move are clear of the 0.3 m wall; only the segment between them crosses it.
    env = make_field([((20.0, 0.0, 0.0), (20.3, 40.0, 30.0))], starts=((18.5, 20.0, 10.0),))
    end_x = 18.5 + 4.0
    assert end_x - env.config.uav_radius_m > 20.3
    reward, term, _, info, env = step_one(env, FRONT)
    assert reward == -20.0 and term
    assert info["collided_with"] == "building"
    assert env.positions[0][0] < 20.0


def test_flying_over_a_villa_is_allowed_but_not_through_it(make_field):
    villa = ((14.0, 10.0, 0.0), (18.0, 30.0, 5.0))
    env = make_field([villa], starts=((10.0, 20.0, 4.0),))
    reward, term, _, info, _ = step_one(env, FRONT)
    assert term and info["collided_with"] == "building"
    env = make_field([villa], starts=((10.0, 20.0, 7.0),))
    env.reset(seed=0)
    for _ in range(2):
        _, rewards, terms, _, _ = env.step({"uav_0": FRONT})
        assert not terms["uav_0"] and rewards["uav_0"] > 0


def test_flying_into_the_ground(make_field):
    env = make_field(starts=((10.0, 20.0, 2.0),))
    reward, term, _, info, env = step_one(env, DOWN)
    assert reward == -20.0 and term and info["collided_with"] == "ground"
    assert env.positions[0][2] == pytest.approx(env.config.uav_radius_m)


def test_flying_above_the_ceiling(make_field):
    env = make_field(starts=((10.0, 20.0, 19.0),))
    reward, term, _, info, env = step_one(env, UP)
    assert reward == -20.0 and term and info["collided_with"] == "ceiling"
    assert env.positions[0][2] == pytest.approx(20.0)


def test_climbing_to_exactly_the_ceiling_is_allowed(make_field):
    env = make_field(starts=((10.0, 20.0, 18.4),))
    reward, term, _, _, _ = step_one(env, UP)
    assert not term and reward != -20.0


def test_leaving_the_city(make_field):
    env = make_field(starts=((2.0, 20.0, 10.0),))
    reward, term, _, info, env = step_one(env, BACK)
    assert reward == -20.0 and term and info["outcome"] == "out_of_bounds"
    assert env.positions[0][0] == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("starts", "actions"),
    [
        # head on: they meet halfway
        (((10.0, 24.0, 10.0), (10.0, 16.0, 10.0)), (RIGHT, LEFT)),
        # swapping places: the end points never overlap, the segments do
        (((10.0, 22.0, 10.0), (10.0, 18.0, 10.0)), (RIGHT, LEFT)),
        # crossing paths at right angles
        (((10.0, 20.0, 10.0), (12.0, 18.0, 10.0)), (FRONT, LEFT)),
        # one hovers, the other flies into it
        (((10.0, 20.0, 10.0), (14.5, 20.0, 10.0)), (FRONT, HOVER)),
    ],
)
def test_flying_into_another_uav_ends_both(make_field, starts, actions):
    env = make_field(starts=starts)
    env.reset(seed=0)
    _, rewards, terms, _, infos = env.step(dict(zip(["uav_0", "uav_1"], actions, strict=True)))
    for me, other in (("uav_0", "uav_1"), ("uav_1", "uav_0")):
        assert rewards[me] == -20.0 and terms[me]
        assert infos[me]["collided_with"] == "uav" and infos[me]["collided_detail"] == other
    gap = np.linalg.norm(env.positions[0] - env.positions[1])
    assert gap == pytest.approx(2 * env.config.uav_radius_m, abs=1e-6)


def test_uavs_moving_in_parallel_do_not_collide(make_field):
    env = make_field(starts=((10.0, 22.0, 10.0), (10.0, 18.0, 10.0)))
    env.reset(seed=0)
    _, rewards, terms, _, _ = env.step({"uav_0": FRONT, "uav_1": FRONT})
    assert not any(terms.values())
    assert all(r > 0 for r in rewards.values())


def test_a_finished_uav_leaves_the_city_and_is_no_obstacle(make_field):
    # uav_1 crashes into the ceiling; next step uav_0 flies through where it was.
    env = make_field(starts=((10.0, 20.0, 10.0), (14.0, 20.0, 19.5)))
    env.reset(seed=0)
    _, _, terms, _, _ = env.step({"uav_0": HOVER, "uav_1": UP})
    assert terms == {"uav_0": False, "uav_1": True}
    assert env.agents == ["uav_0"]
    _, rewards, terms, _, _ = env.step({"uav_0": FRONT})
    assert not terms["uav_0"] and rewards["uav_0"] > 0
