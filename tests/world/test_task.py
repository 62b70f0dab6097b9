"""The task itself: reward shaping, arrival, the moving target, the scenarios' starts, other UAVs in view."""

from __future__ import annotations

import numpy as np
import pytest

from world import UavCityEnv, generate_city, load_scenario, make_env

FRONT, BACK, HOVER = 2, 3, 6


def test_moving_toward_the_target_pays_and_away_costs(make_field):
    env = make_field()
    env.reset(seed=0)
    _, rewards, *_ = env.step({"uav_0": FRONT})
    assert rewards["uav_0"] > 2.0
    _, rewards, *_ = env.step({"uav_0": BACK})
    assert rewards["uav_0"] < -2.0
    _, rewards, *_ = env.step({"uav_0": HOVER})
    # Hovering: only the target's own 0.8 m of motion changes the distance.
    assert abs(rewards["uav_0"]) <= 0.8 + 1e-9


def test_reward_is_the_decrease_of_the_distance(make_field):
    env = make_field()
    _, infos = env.reset(seed=0)
    before = infos["uav_0"]["distance_m"]
    _, rewards, _, _, infos = env.step({"uav_0": FRONT})
    assert rewards["uav_0"] == pytest.approx(before - infos["uav_0"]["distance_m"])


def test_arrival_gives_plus_20_and_ends_the_uav(make_field):
    env = make_field(starts=((42.0, 20.0, 10.0),), target_speed_mps=0.0, arrival_radius_m=5.0)
    env.reset(seed=0)
    outcome = None
    for _ in range(5):
        _, rewards, terms, _, infos = env.step({"uav_0": FRONT})
        if terms["uav_0"]:
            outcome = infos["uav_0"]["outcome"]
            break
    assert outcome == "arrived" and rewards["uav_0"] == 20.0
    assert infos["uav_0"]["distance_m"] <= 5.0 + 1e-9
    assert env.agents == []


def test_target_stays_in_its_zone_and_moves_0_8_m_per_step(make_field):
    env = make_field(max_steps=200)
    env.reset(seed=3)
    x0, y0, x1, y1 = env.config.target_zone
    previous = env.target_xy.copy()
    steps, along = [], []
    for _ in range(60):
        env.step({"uav_0": HOVER})
        now = env.target_xy.copy()
        assert x0 <= now[0] <= x1 and y0 <= now[1] <= y1
        steps.append(float(np.linalg.norm(now - previous)))
        along.append(float(now[1] - previous[1]))  # the zone's long side is along y
        previous = now
    steps = np.array(steps)
    # 0.8 m per step, except the step that turns at an end of the zone (still 0.8 m of travel, folded).
    assert np.all(steps <= 0.8 + 1e-9)
    assert np.sum(np.isclose(steps, 0.8)) >= len(steps) - 6
    # 48 m of travel in a 10 m zone: it went both ways.
    assert max(along) == pytest.approx(0.8) and min(along) == pytest.approx(-0.8)


def test_target_phase_comes_from_the_seed():
    env = make_env("s1")
    try:
        env.reset(seed=1)
        a = env.target_xy.copy()
        env.reset(seed=2)
        b = env.target_xy.copy()
        env.reset(seed=1)
        assert np.array_equal(env.target_xy, a) and not np.array_equal(a, b)
    finally:
        env.close()


def test_scenario_1_starts_apart_and_scenario_2_starts_together():
    s1, s2 = load_scenario("s1"), load_scenario("s2")
    assert s1.n_uavs == s2.n_uavs == 3

    def spread(cfg):
        p = np.array(cfg.starts)
        return [float(np.linalg.norm(p[i] - p[j])) for i in range(3) for j in range(i + 1, 3)]

    assert min(spread(s1)) > 50.0
    assert max(spread(s2)) < 8.0  # one place
    assert min(spread(s2)) > 2 * s2.uav_radius_m + 2 * np.sqrt(2) * s2.start_jitter_m  # not one point
    env = make_env("s2")
    try:
        for seed in range(5):
            env.reset(seed=seed)
            p = env.positions
            assert min(np.linalg.norm(p[i] - p[j]) for i in range(3) for j in range(i + 1, 3)) > 1.4
    finally:
        env.close()


def test_a_uav_ahead_is_visible_in_the_camera(make_field):
    # uav_1 flies 6 m behind uav_0; the same view with uav_0 absent must differ where uav_0 is.
    with_ahead = make_field(starts=((16.0, 20.0, 10.0), (10.0, 20.0, 10.0)))
    alone = make_field(starts=((10.0, 20.0, 10.0),))
    seen, _ = with_ahead.reset(seed=0)
    empty, _ = alone.reset(seed=0)
    difference = np.any(seen["uav_1"] != empty["uav_0"], axis=2)
    assert difference.sum() >= 20  # a few dozen pixels at 6 m
    rows, cols = np.nonzero(difference)
    assert abs(rows.mean() - 42) < 10 and abs(cols.mean() - 42) < 10  # straight ahead, in the middle


def test_every_start_is_clear_and_buildings_of_the_real_city():
    for name in ("s1", "s2"):
        cfg = load_scenario(name)
        city = generate_city(cfg)
        kinds = set(city.kinds)
        assert {"tall", "villa", "wall"} <= kinds
        tall = city.box_max[[k != "villa" for k in city.kinds], 2]
        villas = city.box_max[[k == "villa" for k in city.kinds], 2]
        assert tall.min() > cfg.ceiling_m > villas.max()
        walls = [hi - lo for lo, hi, k in zip(city.box_min, city.box_max, city.kinds, strict=True) if k == "wall"]
        assert all(min(w[0], w[1]) <= cfg.thin_wall_m + 1e-9 for w in walls)
        UavCityEnv(cfg, city=city).close()  # raises if a start touches a building


def test_same_city_seed_same_city_and_colours_are_distinct():
    cfg = load_scenario("s1")
    a, b = generate_city(cfg), generate_city(cfg)
    assert np.array_equal(a.box_min, b.box_min) and np.array_equal(a.colours, b.colours)
    c = generate_city(cfg.replace(city_seed=8))
    assert not (a.box_min.shape == c.box_min.shape and np.array_equal(a.box_min, c.box_min))
    rgb = np.round(a.colours * 255).astype(int)
    assert len({tuple(x) for x in rgb}) == len(rgb)
    assert 200 * 200 * 0.9 <= cfg.city_size_m[0] * cfg.city_size_m[1] <= 200 * 200 * 1.1
