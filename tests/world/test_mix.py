"""Cities of every kind by turns (``layout = "mix"``): seed k is the city of seed k of the k-th scenario mixed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from world import episode_seed, load_scenario, make_env
from world.city import generate_city


def test_each_seed_is_the_city_its_own_scenario_gives_with_its_start_strip():
    mix = load_scenario("mix-held-out-cam150")
    kinds = set()
    for seed in (3, 4, 5, 6):
        city = generate_city(dataclasses.replace(mix, city_seed=seed))
        name = mix.mix[seed % 3]
        alone = generate_city(dataclasses.replace(load_scenario(name), city_seed=seed))
        assert np.array_equal(city.box_min, alone.box_min) and np.array_equal(city.box_max, alone.box_max)
        assert city.target_zone == alone.target_zone and city.size_m == alone.size_m
        assert city.start_region is not None and city.source.startswith(name)
        kinds.add(name)
    assert kinds == set(mix.mix)


def test_a_mixed_world_draws_starts_in_each_citys_own_strip_and_flies():
    env = make_env("mix-validation-cam150")
    try:
        sizes = set()
        for k in range(6):
            observations, _ = env.reset(seed=episode_seed(2, k))
            x0, y0, x1, y1 = env.city.start_region
            assert np.all((env.positions[:, 0] >= x0) & (env.positions[:, 0] <= x1))
            assert np.all((env.positions[:, 1] >= y0) & (env.positions[:, 1] <= y1))
            assert 500000 <= env.city_seed <= 500999
            assert all(frame.shape == (84, 84, 3) for frame in observations.values())
            sizes.add(env.city.size_m)
            env.step({agent: 2 for agent in env.agents})
        assert len(sizes) > 1  # plans have extents of their own
    finally:
        env.close()


def test_a_mix_of_scenarios_that_differ_is_refused_in_one_line(tmp_path):
    mix = load_scenario("mix-cam150")
    for scenarios, message in (
        (("s1-wide-fresh-cam150", "plans"), "differs from it: fov_deg 90.0 there, 150.0 here"),
        (("s1-wide-fresh-cam150", "mix-cam150"), "itself a mix"),
        (("nowhere",), "unknown scenario 'nowhere'"),
    ):
        config = dataclasses.replace(mix, mix=scenarios, city_seed=1)
        with pytest.raises(ValueError) as caught:
            generate_city(config)
        assert message in str(caught.value) and "\n" not in str(caught.value), caught.value
    with pytest.raises(ValueError, match="needs layout='mix'"):
        load_scenario("s1", mix=("plans",))
    with pytest.raises(ValueError, match="layout='mix' needs the names"):
        load_scenario("mix-cam150", mix=())


@pytest.mark.parametrize("split", ["mix", "mix-validation"])
def test_the_three_cameras_fly_the_same_cities(split):
    """A camera of 90, 120 or 150 degrees is the only difference between a mix's three versions, so that success
    against the field of view compares the same cities, starts and target zones."""
    configs = {fov: load_scenario(split if fov == 90 else f"{split}-cam{fov}") for fov in (90, 120, 150)}
    for fov, config in configs.items():
        assert config.fov_deg == float(fov)
        assert [load_scenario(name).fov_deg for name in config.mix] == [float(fov)] * 3
        same = dataclasses.replace(config, fov_deg=90.0, scenario=split,
                                   description=configs[90].description,
                                   mix=tuple(name.removesuffix(f"-cam{fov}") for name in config.mix))
        assert same == configs[90], fov
    seed = 500004 if split == "mix-validation" else 1000004
    cities = {fov: generate_city(dataclasses.replace(config, city_seed=seed)) for fov, config in configs.items()}
    for city in cities.values():
        assert np.array_equal(city.box_min, cities[90].box_min) and np.array_equal(city.box_max, cities[90].box_max)
        assert city.target_zone == cities[90].target_zone and city.start_region == cities[90].start_region
