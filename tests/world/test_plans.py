"""Cities of every plan (``layout = "plan"``, world.plans): drawn by seed, irregular, reachable, and apart from s1."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

import world.plans
from swarm.cli import main
from world import City, load_scenario, make_env
from world.city import generate_city
from world.plans import PLAN_TRIES, ZONE_CLEARANCE_M, reachable_cells
from world.pools import HELD_OUT, VALIDATION, is_training_pool, parse_city_seeds

PLANS = load_scenario("plans")


def plan_city(seed: int, **changes) -> City:
    return generate_city(dataclasses.replace(PLANS, city_seed=seed, **changes))


def test_the_same_seed_gives_the_same_plan():
    a, b = plan_city(1234), plan_city(1234)
    assert np.array_equal(a.box_min, b.box_min) and np.array_equal(a.box_max, b.box_max)
    assert np.array_equal(a.colours, b.colours) and a.kinds == b.kinds
    assert (a.size_m, a.target_zone, a.start_region) == (b.size_m, b.target_zone, b.start_region)
    for key in ("extent", "block_m", "road_m", "columns", "rows", "offsets", "merged", "dead_ends", "streets"):
        assert a.plan[key] == b.plan[key], key
    assert a.plan["columns"] and all(a.plan["rows"])


def test_seeds_draw_their_own_extent_blocks_roads_and_zone_within_the_ranges():
    cities = [plan_city(seed) for seed in range(1000, 1030)]
    lo_ext, hi_ext = PLANS.plan_extent_m
    for city in cities:
        sx, sy = city.size_m
        assert city.plan["extent"] == (sx, sy)
        assert lo_ext <= sx <= hi_ext and lo_ext <= sy <= hi_ext
        assert PLANS.plan_block_m[0] <= city.plan["block_m"] <= PLANS.plan_block_m[1]
        assert PLANS.plan_road_m[0] <= city.plan["road_m"] <= PLANS.plan_road_m[1]
        assert np.all(city.box_min[:, :2] >= 0.0) and np.all(city.box_max[:, 0] <= sx)
        assert np.all(city.box_max[:, 1] <= sy)
    for key in ("extent", "block_m", "road_m"):
        assert len({c.plan[key] for c in cities}) == len(cities), key
    assert len({c.target_zone for c in cities}) == len(cities)
    assert len({c.n_buildings for c in cities}) > 10


def test_the_irregular_features_occur_over_a_few_dozen_seeds():
    cities = [plan_city(seed) for seed in range(1000, 1040)]
    shifted = [c for c in cities if len(set(c.plan["offsets"])) > 1]
    dead = [c for c in cities if c.plan["dead_ends"]]
    merged = [c for c in cities if c.plan["merged"]]
    assert 3 <= len(shifted) < len(cities)
    assert 3 <= len(dead) < len(cities)
    assert 3 <= len(merged) < len(cities)
    for city in shifted:  # a shifted column's rows are not those of the column west of it
        offsets = city.plan["offsets"]
        c = next(k for k in range(1, len(offsets)) if offsets[k] != offsets[k - 1])
        assert city.plan["rows"][c][0] != pytest.approx(city.plan["rows"][c - 1][0])
    for city in dead:  # each dead end is a tall building of the city, across a street
        corners = {(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
                   for lo, hi in zip(city.box_min, city.box_max, strict=True)}
        for plug in city.plan["dead_ends"]:
            assert tuple(plug) in corners
        assert np.all(city.box_max[[k for k, kind in enumerate(city.kinds) if kind == "tall"], 2] > PLANS.ceiling_m)
    for city in merged:  # a merged block covers two blocks and the road between them, but for one narrow gap
        block, rows, columns = city.plan["block_m"], city.plan["rows"], city.plan["columns"]
        for (c, r), (oc, orow) in city.plan["merged"]:
            lo = np.array([columns[c], rows[c][r]])
            hi = np.array([columns[oc], rows[oc][orow]]) + block
            axis = 0 if oc != c else 1
            inside = np.all((city.box_min[:, :2] >= lo - 1e-9) & (city.box_max[:, :2] <= hi + 1e-9), axis=1)
            assert 1 <= inside.sum() <= 2
            covered = (city.box_max[inside, axis] - city.box_min[inside, axis]).sum()
            assert covered >= hi[axis] - lo[axis] - PLANS.gap_m[1] - 1e-9
            assert hi[axis] - lo[axis] == pytest.approx(2 * block + city.plan["road_m"])


def test_the_target_zone_lies_free_in_its_region_and_the_strip_is_clear():
    for seed in range(1000, 1020):
        city = plan_city(seed)
        sx, sy = city.size_m
        assert city.plan["target_region"] == pytest.approx((sx - 46.0, 4.0, sx - 4.0, sy - 4.0))
        x0, y0, x1, y1 = city.target_zone
        rx0, ry0, rx1, ry1 = city.plan["target_region"]
        assert rx0 <= x0 and x1 <= rx1 + 1e-9 and ry0 <= y0 and y1 <= ry1 + 1e-9
        assert (x1 - x0, y1 - y0) == pytest.approx(PLANS.target_zone_size_m)  # long side north-south
        grown_lo = np.array([x0, y0]) - ZONE_CLEARANCE_M
        grown_hi = np.array([x1, y1]) + ZONE_CLEARANCE_M
        assert not np.any(np.all((city.box_min[:, :2] < grown_hi) & (city.box_max[:, :2] > grown_lo), axis=1))
        assert city.plan["east_x"] < rx0  # the blocks stop west of the region
        sx0, sy0, sx1, sy1 = city.start_region
        assert (sx0, sy0, sx1, sy1) == pytest.approx((3.0, 5.0, 20.0, sy - 5.0))
        assert np.all(city.box_min[:, 0] > sx1 + city.plan["road_m"] - 1e-9)


def test_the_target_can_be_reached_from_the_strip_and_a_sealed_city_is_drawn_again(monkeypatch):
    for seed in (1000, 1001, 1002):
        city = plan_city(seed)
        reach = reachable_cells(PLANS, city.size_m, city.box_min, city.box_max, city.target_zone)
        i0, i1 = int(city.start_region[0]), int(city.start_region[2])
        assert reach[i0:i1, int(city.start_region[1]):int(city.start_region[3])].all()
    # a tall wall from edge to edge between the strip and the zone cuts every route; a villa wall does not
    wall = (np.array([[100.0, 0.0, 0.0]]), np.array([[101.0, 200.0, 50.0]]))
    zone = (170.0, 80.0, 186.0, 130.0)
    assert not reachable_cells(PLANS, (200.0, 200.0), *wall, zone)[:20].any()
    low = (wall[0], np.array([[101.0, 200.0, 6.0]]))
    assert reachable_cells(PLANS, (200.0, 200.0), *low, zone)[:20].any()
    # a draw whose target cannot be reached is drawn again from the seed's next draws
    first = plan_city(1000)
    assert first.plan["draws"] == 1
    real, calls = world.plans.reachable_cells, []

    def sealed_twice(*args):
        calls.append(1)
        reach = real(*args)
        return np.zeros_like(reach) if len(calls) <= 2 else reach

    monkeypatch.setattr(world.plans, "reachable_cells", sealed_twice)
    third = plan_city(1000)
    assert third.plan["draws"] == 3 and third.size_m != first.size_m
    assert plan_city(1000).plan["draws"] == 1  # the same seed: the same draws again
    monkeypatch.setattr(world.plans, "reachable_cells", lambda *args: np.zeros_like(real(*args)))
    with pytest.raises(ValueError, match=f"no plan in {PLAN_TRIES} draws") as info:
        plan_city(1000)
    assert "\n" not in str(info.value) and "cannot be reached" in str(info.value)


def test_starts_are_drawn_in_each_city_s_own_strip():
    env = make_env("plans")
    try:
        seen = set()
        for episode in range(4):
            env.reset(seed=episode)
            seen.add(env.city_seed)
            city = env.city
            assert env.city_seed in parse_city_seeds(env.config.city_seeds)
            x0, y0, x1, y1 = city.start_region
            assert np.all((env.positions[:, 0] >= x0) & (env.positions[:, 0] <= x1))
            assert np.all((env.positions[:, 1] >= y0) & (env.positions[:, 1] <= y1))
            assert np.all(env.positions[:, 2] == 10.0)
            zx0, zy0, zx1, zy1 = city.target_zone
            assert zx0 <= env.target_xy[0] <= zx1 and zy0 <= env.target_xy[1] <= zy1
        assert len(seen) == 4
    finally:
        env.close()


def test_the_validation_and_held_out_pools_keep_off_the_training_one():
    training = parse_city_seeds(load_scenario("plans").city_seeds)
    assert is_training_pool(training)
    for name, family in (("plans-validation", VALIDATION), ("plans-held-out", HELD_OUT)):
        for camera in ("", "-cam150"):
            pool = parse_city_seeds(load_scenario(name + camera).city_seeds)
            assert pool.ranges == family.ranges and not pool.overlaps(training) and not is_training_pool(pool)
    for name in ("plans", "plans-validation", "plans-held-out"):
        plain, wide = load_scenario(name), load_scenario(name + "-cam150")
        assert (plain.fov_deg, wide.fov_deg) == (90.0, 150.0)
        differ = {f.name for f in dataclasses.fields(plain) if getattr(plain, f.name) != getattr(wide, f.name)}
        assert differ == {"scenario", "description", "fov_deg"}
    assert parse_city_seeds(load_scenario("plans-cam150").city_seeds).ranges == training.ranges


def test_s1_and_its_families_keep_their_cities():
    s1 = generate_city(load_scenario("s1"))
    assert s1.n_buildings == 48
    assert s1.box_min[:3].tolist() == [[25.0, 10.0, 0.0], [25.0, 34.0, 0.0], [25.0, 45.0, 0.0]]
    assert s1.box_max[0].tolist() == [50.0, 27.324378430028226, 47.605321117159214]
    assert s1.box_max[-1].tolist() == [155.0, 175.0, 43.884460688310114]
    assert s1.colours[0].tolist() == [0.6023237322909405, 0.6113343162275469, 0.3840233873272213]
    held = generate_city(load_scenario("s1-held-out", city_seed=0))
    assert held.n_buildings == 60
    assert held.box_max[0].tolist() == [38.04794937339201, 35.0, 67.2081784728871]
    wide = generate_city(load_scenario("s1-wide", city_seed=1234))
    assert wide.n_buildings == 56
    assert wide.box_max[-1].tolist() == [155.0, 175.0, 50.62200749799094]
    assert s1.plan is None and s1.start_region is None


@pytest.mark.parametrize("overrides", [
    {"plan_block_m": (35.0, 18.0)},
    {"plan_road_m": (0.0, 14.0)},
    {"plan_extent_m": (150.0, 400.0)},
    {"plan_extent_m": (150.0,)},
    {"plan_offset_rows": 1.5},
    {"plan_dead_ends": -0.1},
    {"plan_merged": 2.0},
    {"target_region": ()},
    {"start_region": ()},
    {"target_region": (-10.0, 4.0, -4.0, -4.0)},
    {"target_region": (40.0, 4.0, 90.0, -4.0)},
    {"start_region": (3.0, 5.0, 20.0, 140.0)},
    {"plan_extent_m": (40.0, 300.0)},
])
def test_bad_plan_ranges_are_one_line_errors(overrides):
    with pytest.raises(ValueError) as info:
        load_scenario("plans", **overrides)
    assert "\n" not in str(info.value)
    assert any(name in str(info.value) for name in overrides)


def test_the_street_teacher_flies_the_streets_of_the_plan():
    from training.teacher import StreetTeacher

    for seed in (1000, 1029):  # 1029's shifted rows leave no street through the blocks
        env = make_env("plans", city_seeds=str(seed))
        try:
            env.reset(seed=0)
            city = env.city
            teachers = [StreetTeacher(env.config, city, env.positions[i], layer_steps=2, index=i)
                        for i in range(env.config.n_uavs)]
            bands = teachers[0].bands
            assert bool(bands) == (seed == 1000)
            assert teachers[0].strip_x == (pytest.approx(city.plan["strip_x"] - 0.85) if bands else -np.inf)
            assert teachers[0].east_x == pytest.approx(city.plan["east_x"] + 0.85)
            for lo, hi in bands:  # a UAV centred in a band clears every building
                assert not np.any((city.box_min[:, 1] < hi + 0.7) & (city.box_max[:, 1] > lo - 0.7))
            outcomes = {}
            while env.agents:
                moves = {a: teachers[env._index[a]].action(env.positions[env._index[a]], env.target_xy)
                         for a in env.agents}
                *_, infos = env.advance(moves)
                outcomes.update({a: i["outcome"] for a, i in infos.items() if "outcome" in i})
            assert set(outcomes.values()) == {"arrived"}, outcomes
        finally:
            env.close()
    bare = dataclasses.replace(city, plan=None)
    with pytest.raises(ValueError, match="layout 'blocks' or 'plan'"):
        StreetTeacher(PLANS, bare, np.array([8.0, 40.0, 10.0]))


def test_world_show_draws_a_held_out_plan(tmp_path, capsys):
    assert main(["world", "show", "--scenario", "plans-held-out", "--out", str(tmp_path)]) == 0
    printed = [Path(line) for line in capsys.readouterr().out.split()]
    assert sorted(p.name for p in printed) == sorted(
        ["plans-held-out_map.png", "plans-held-out_views_x4.png"]
        + [f"plans-held-out_uav_{i}_view.png" for i in range(3)])
    for path in printed:
        image = cv2.imread(str(path))
        assert image is not None and image.std() > 5
