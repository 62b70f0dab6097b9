"""The city world: PyBullet city, UAV kinematics and collisions, cameras, moving target, scenarios.

Nothing under `world/` imports torch. Start here::

    from world import make_env
    env = make_env("s1")
    observations, infos = env.reset(seed=0)
"""

from world.city import City, generate_city
from world.config import WorldConfig, list_scenarios, load_scenario
from world.env import OUTCOMES, UavCityEnv, check_action, episode_seed, make_env
from world.motion import ACTION_NAMES, HOVER, N_ACTIONS

__all__ = [
    "ACTION_NAMES",
    "HOVER",
    "N_ACTIONS",
    "OUTCOMES",
    "City",
    "UavCityEnv",
    "WorldConfig",
    "check_action",
    "episode_seed",
    "generate_city",
    "list_scenarios",
    "load_scenario",
    "make_env",
]
