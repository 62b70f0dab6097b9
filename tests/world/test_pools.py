"""World distributions: city pools drawn from the episode seed, start regions, held-out seeds."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from world import list_scenarios, load_scenario, make_env
from world.motion import first_static_contact
from world.pools import HELD_OUT, NoStartError, is_training_pool, parse_city_seeds, sample_starts


def test_a_pool_spec_parses_ranges_lists_and_fresh():
    pool = parse_city_seeds("1000-1003, 2000,1002-1005")
    assert pool.ranges == ((1000, 1005), (2000, 2000))
    assert pool.size == 7 and 2000 in pool and 1999 not in pool
    assert pool.seeds() == [1000, 1001, 1002, 1003, 1004, 1005, 2000]
    fresh = parse_city_seeds("fresh")
    assert fresh.size > 10**9 and 999 not in fresh
    rng = np.random.default_rng(0)
    drawn = {pool.draw(rng) for _ in range(500)}
    assert drawn == set(pool.seeds())  # uniform over the pool: every seed comes up


@pytest.mark.parametrize("spec", ["", "a-b", "5-3", "-1", "1,,2", "12x", "99999999999"])
def test_a_bad_pool_spec_is_a_one_line_error(spec):
    with pytest.raises(ValueError) as info:
        parse_city_seeds(spec)
    assert "\n" not in str(info.value) and "city_seeds" in str(info.value)


def test_bad_world_distribution_fields_are_refused_in_one_line():
    for overrides in (
        {"city_seeds": "x"},
        {"start_region": (0.0, 5.0, 20.0, 195.0)},
        {"start_region": (3.0, 5.0, 20.0)},
        {"start_region": (3.0, 5.0, 20.0, 195.0), "start_separation_m": 0.5},
    ):
        with pytest.raises(ValueError) as info:
            load_scenario("s1", **overrides)
        assert "\n" not in str(info.value)


def test_shipped_training_pools_keep_off_the_held_out_seeds():
    pools = {}
    for name in list_scenarios():
        config = load_scenario(name)
        pools[name] = parse_city_seeds(config.city_seeds) if config.city_seeds else parse_city_seeds(
            str(config.city_seed))
    assert pools["s1-held-out"].ranges == HELD_OUT.ranges == pools["s1-held-out-cam150"].ranges
    assert 7 in HELD_OUT  # s1's own city is never trained on by a generalist
    for name in ("s1-wide", "s1-wide-1", "s1-wide-fresh", "s1-wide-cam150", "s1-wide-1-cam150",
                 "s1-wide-fresh-cam150"):
        assert is_training_pool(pools[name]), name
        assert not pools[name].overlaps(HELD_OUT), name
    assert not is_training_pool(pools["s1"]) and not is_training_pool(pools["s1-cam150"])


def city_seed_of(env, seed: int) -> int:
    """The city seed a fresh world draws for episode ``seed``; the world is closed (40 open ones hold 1.2 GB)."""
    try:
        return env.reset(seed=seed)[1]["uav_0"]["city_seed"]
    finally:
        env.close()


def test_the_same_episode_seed_gives_the_same_city_and_starts():
    b = make_env("s1-wide")
    for seed in (3, 11, 3, 250, 11):
        b.reset(seed=seed)
    for seed in (11, 3, 250):  # after other episodes, in another order: each depends on its own seed only
        obs_b, info = b.reset(seed=seed)
        twin = make_env("s1-wide")
        obs_t, _ = twin.reset(seed=seed)
        assert b.city_seed == twin.city_seed and info["uav_0"]["city_seed"] == b.city_seed
        assert np.array_equal(b.positions, twin.positions)
        assert all(np.array_equal(obs_b[k], obs_t[k]) for k in obs_b)
        assert np.array_equal(b.city.box_min, twin.city.box_min)
        twin.close()
    cities = {city_seed_of(make_env("s1-wide"), s) for s in range(40)}
    assert len(cities) > 8 and all(1000 <= c <= 1015 for c in cities)  # seeds spread over the pool
    b.close()


def test_a_pool_of_cities_really_changes_the_buildings_and_the_frames():
    env = make_env("s1-wide")
    by_city = {}
    for seed in range(30):
        env.reset(seed=seed)
        by_city.setdefault(env.city_seed, env.city.box_min.copy())
    boxes = list(by_city.values())
    assert any(len(x) != len(y) or not np.array_equal(x, y) for x, y in itertools.combinations(boxes, 2))
    env.close()


def test_drawn_starts_are_clear_of_buildings_and_apart_over_many_seeds():
    env = make_env("s1-wide-fresh")
    config = env.config
    x0, y0, x1, y1 = config.start_region
    for seed in range(120):
        env.reset(seed=seed)
        for p in env.positions:
            assert x0 <= p[0] <= x1 and y0 <= p[1] <= y1
            # not inside, not touching: the sphere grown by a margin meets no building
            assert first_static_contact(p, np.zeros(3), env.city, config.uav_radius_m + 0.4) is None
        for i, j in itertools.combinations(range(config.n_uavs), 2):
            assert np.linalg.norm(env.positions[i] - env.positions[j]) >= config.start_separation_m
    env.close()


def test_a_region_inside_buildings_is_refused_rather_than_looped_forever():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="no start for UAV 0"):
        sample_starts((10.0, 10.0, 20.0, 20.0), [10.0], 2.0, lambda p: False, rng)
    with pytest.raises(ValueError, match="no start for UAV 1"):
        sample_starts((10.0, 10.0, 11.0, 11.0), [10.0, 10.0], 5.0, lambda p: True, rng)


def test_an_episode_whose_city_has_no_start_draws_another_city_of_its_pool():
    # Such a city is rare: mix-cam150's episode 1254 of run seed 0 first draws district 680120378, whose open
    # cells reach the target while from no point of its take-off strip do the world's moves (its lattice). Here
    # a city of s1-wide's pool is made to refuse every start the same way (the real check costs a minute).
    env = make_env("s1-wide")
    accept = env._clear_of_buildings
    first = env._pool.draw(np.random.default_rng(3))
    env._clear_of_buildings = lambda point: env.city_seed != first and accept(point)
    env.reset(seed=3)
    assert env.city_seed != first and env.city_seed in env._pool
    assert all(accept(p) for p in env.positions)
    env.close()
    # A pool of one city has no other to draw: the error stays.
    one = make_env("s1-wide", city_seeds=str(first))
    one._clear_of_buildings = lambda point: False
    with pytest.raises(NoStartError, match="no start for UAV 0"):
        one.reset(seed=0)
    one.close()


def test_a_fixed_city_config_draws_nothing_more_than_before():
    # No pool and no region: the episode's Generator is used as before (jitter, then the target), so the
    # shipped scenarios' episodes, and every result measured on them, are unchanged.
    env = make_env("s1")
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    jitter = rng.uniform(-1.0, 1.0, size=(3, 2)) * env.config.start_jitter_m
    assert np.allclose(env.positions[:, :2], np.array(env.config.starts)[:, :2] + jitter)
    assert env.city_seed == 7
    env.close()


def test_many_changes_of_city_keep_rendering_the_same_frames():
    env = make_env("s1-wide-fresh")
    for seed in range(105):  # past one renewal of the PyBullet client
        env.reset(seed=seed)
    obs, _ = env.reset(seed=1234)
    fresh = make_env("s1-wide-fresh")
    again, _ = fresh.reset(seed=1234)
    assert all(np.array_equal(obs[k], again[k]) for k in obs)
    env.close()
    fresh.close()


def test_the_wall_layout_places_one_wall_with_one_opening_by_the_city_seed():
    config = load_scenario("tiny-wall")
    openings = set()
    for seed in range(40):
        from world import generate_city

        city = generate_city(config.replace(city_seed=seed))
        assert city.n_buildings == 2 and city.kinds == ("wall", "wall")
        (x0, _, _), (x1, y_top, _) = city.box_min
        assert x0 == x1 and config.blocks_x_m[0] <= x0 <= config.blocks_x_m[1]
        low, high = city.box_max[0][1], city.box_min[1][1]  # the opening runs from the first wall to the second
        assert config.gap_m[0] <= high - low <= config.gap_m[1]
        assert city.box_min[0][1] == 0.0 and city.box_max[1][1] == config.city_size_m[1]  # edge to edge
        assert np.all(city.box_max[:, 2] > config.ceiling_m)  # too tall to climb over
        openings.add(round((low + high) / 2))
    assert len(openings) > 10  # the opening moves from seed to seed
    with pytest.raises(ValueError, match="layout='maze' is unknown"):
        load_scenario("tiny", layout="maze")
