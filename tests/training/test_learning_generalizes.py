"""Learning that generalizes: trained on eight walls, a C51-Duel learner flies through walls it never saw.

The tiny-wall family: one UAV, an open field crossed by a wall too tall to climb over, with one opening placed by
the city seed. Flying straight ahead passes about one wall in five; a random policy passes none. The learner
trains on the eight walls of seeds 1000-1007 and is flown on held-out seeds (0-999): to arrive there it has to
find the opening in its camera, not remember where it was.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from training.config import make_config
from training.evaluate import greedy_action, run_episodes
from training.trainer import Trainer
from world import make_env

EPISODES = 60
EVAL_SEED = 77
HELD_OUT = "0-999"


def fly(policy, city_seeds: str) -> float:
    env = make_env("tiny-wall", city_seeds=city_seeds)
    try:
        return run_episodes(env, {"uav_0": policy}, episodes=EPISODES, seed=EVAL_SEED)["success_rate"]
    finally:
        env.close()


@pytest.fixture(scope="module")
def baselines():
    rng = np.random.default_rng(0)
    straight = fly(lambda frame: 2, HELD_OUT)  # always "front"
    random = fly(lambda frame: int(rng.integers(7)), HELD_OUT)
    assert straight <= 0.35 and random <= 0.1, "the family must not be solvable blind"
    return straight, random


def test_c51_duel_trained_on_a_few_walls_passes_unseen_ones(tmp_path, baselines):
    straight, random = baselines
    config = make_config("c51-duel", "cpu", scenario="tiny-wall", steps=2500, log_every=1000, buffer_size=10000,
                         learning_starts=300, train_every=2, target_update_every=300, epsilon_decay_steps=1500,
                         seed=2)
    trainer = Trainer(config, tmp_path / "walls")
    trainer.run(progress=False)
    trainer.env.close()
    policy = functools.partial(greedy_action, trainer.learners[0].online)
    held_out = fly(policy, HELD_OUT)
    assert held_out >= 0.4, f"unseen walls: {held_out:.2f}"  # 0.57 on these 60 episodes
    assert held_out >= straight + 0.2 and held_out >= random + 0.35
