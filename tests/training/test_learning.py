"""Learning is real: on the tiny scenario, trained learners beat a random policy by a wide margin.

Tiny: one UAV, an open field, a target about ten moves ahead that drifts sideways. Flying straight ahead
reaches it only when it drifts little; reaching it every time needs steering by what the camera shows.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from training.config import make_config
from training.evaluate import greedy_action, run_episodes
from training.trainer import Trainer

EPISODES = 50
EVAL_SEED = 123


def tiny_learning_config(algo: str):
    # Table 1 except: learning starts at 200, epsilon decays over 1,500 transitions, target copies every 200,
    # one update every 2 steps, a 5,000-frame replay: sized for a 2,000-step run.
    return make_config(
        algo,
        "cpu",
        scenario="tiny",
        steps=2000,
        log_every=1000,
        buffer_size=5000,
        learning_starts=200,
        train_every=2,
        target_update_every=200,
        epsilon_decay_steps=1500,
    )


@pytest.fixture(scope="module")
def random_success(tmp_path_factory):
    from world import make_env

    env = make_env("tiny")
    rng = np.random.default_rng(0)
    try:
        result = run_episodes(env, {"uav_0": lambda frame: int(rng.integers(7))}, episodes=EPISODES, seed=EVAL_SEED)
    finally:
        env.close()
    assert result["success_rate"] <= 0.2
    return result["success_rate"]


def train_and_evaluate(algo: str, run_dir) -> dict:
    trainer = Trainer(tiny_learning_config(algo), run_dir)
    trainer.run(progress=False)
    actor = functools.partial(greedy_action, trainer.learners[0].online)
    try:
        return run_episodes(trainer.env, {"uav_0": actor}, episodes=EPISODES, seed=EVAL_SEED)
    finally:
        trainer.env.close()


def test_c51_duel_learns_to_steer(tmp_path, random_success):
    result = train_and_evaluate("c51-duel", tmp_path / "c51")
    assert result["success_rate"] >= 0.9
    assert result["success_rate"] >= random_success + 0.7


def test_dqn_beats_random(tmp_path, random_success):
    # DQN learns to fly ahead in this budget (about 0.7 here), not yet to steer as C51-Duel does.
    result = train_and_evaluate("dqn", tmp_path / "dqn")
    assert result["success_rate"] >= 0.6
    assert result["success_rate"] >= random_success + 0.5
