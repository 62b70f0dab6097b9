"""Small hand-made worlds: a field with a few boxes where every distance is known."""

from __future__ import annotations

import pytest

from world import City, UavCityEnv, WorldConfig

FIELD = WorldConfig(
    scenario="field",
    description="hand-made test field",
    city_size_m=(60.0, 40.0),
    blocks_x_m=(100.0, 100.0),
    ceiling_m=20.0,
    tall_height_m=(25.0, 30.0),
    villa_height_m=(2.0, 5.0),
    starts=((10.0, 20.0, 10.0),),
    start_jitter_m=0.0,
    target_zone=(50.0, 15.0, 58.0, 25.0),
    target_height_m=25.0,
    arrival_radius_m=3.0,
    max_steps=50,
)


def field_env(boxes=(), **changes) -> UavCityEnv:
    """A field world with the given (min corner, max corner) boxes and config changes."""
    config = FIELD.replace(**changes)
    city = City.from_boxes(list(boxes), config)
    return UavCityEnv(config, city=city)


@pytest.fixture
def make_field():
    envs = []

    def factory(boxes=(), **changes):
        env = field_env(boxes, **changes)
        envs.append(env)
        return env

    yield factory
    for env in envs:
        env.close()
