"""Pipelined learners: updates on their own thread, weights acting a fixed number of steps later, exactly."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from tests.training.test_learner import small_config, synthetic_episode_feed
from tests.training.test_learning import EPISODES, EVAL_SEED, tiny_learning_config
from tests.training.test_trainer import assert_same_learners, metrics_rows, tiny_config
from training.evaluate import greedy_action, run_episodes
from training.learner import Learner
from training.trainer import Trainer, read_run
from world import make_env
from world.remote import RemoteEnv


def weights(network) -> list[torch.Tensor]:
    return [p.detach().clone() for p in network.parameters()]


@pytest.mark.parametrize("lag", [1, 3])
def test_the_weights_of_an_update_act_exactly_lag_steps_later(lag):
    # Random actions only (epsilon 1): both learners store the same transitions and sample the same batches,
    # so the pipelined one's online network goes through the inline one's states, and acts with them late.
    config = small_config(epsilon_start=1.0, epsilon_final=1.0, train_every=1, learning_starts=10)
    inline, piped = Learner(config, 5), Learner(config.replace(update_lag=lag), 5)
    after = {}  # env_step -> the inline learner's online weights once it has acted at that step
    acted_with_update = 0
    try:
        env_step = 0
        for item in synthetic_episode_feed(1, 90):
            env_step += not item[4]
            acting = weights(piped.acting_network(env_step))
            if env_step - lag - 1 in after:  # the inline weights once every update through tick env_step - lag ran
                expected = after[env_step - lag - 1]
                assert all(torch.equal(a, b) for a, b in zip(acting, expected, strict=True)), env_step
                acted_with_update += not all(
                    torch.equal(a, b) for a, b in zip(acting, after[min(after)], strict=True))
            a = inline.streams[0].step(*item, env_step=env_step)
            b = piped.streams[0].step(*item, env_step=env_step)
            assert a == b
            after[env_step] = weights(inline.online)
        piped.worker.drain()
        assert inline.updates == piped.updates > 50
        assert all(torch.equal(a, b) for a, b in zip(weights(inline.online), weights(piped.online), strict=True))
        assert inline.rng.bit_generator.state == piped.rng.bit_generator.state
        assert acted_with_update > 30  # the comparison covers weights that the updates changed
    finally:
        piped.close()


def test_a_pipelined_learner_acts_otherwise_than_an_inline_one_once_it_learns():
    config = small_config(train_every=1, learning_starts=10, epsilon_decay_steps=20)
    inline, piped = Learner(config, 2), Learner(config.replace(update_lag=2), 2)
    try:
        ours = [inline.streams[0].step(*item, env_step=k) for k, item in enumerate(synthetic_episode_feed(3, 120))]
        theirs = [piped.streams[0].step(*item, env_step=k) for k, item in enumerate(synthetic_episode_feed(3, 120))]
    finally:
        piped.close()
    assert ours[:12] == theirs[:12]  # nothing learnt yet: the same draws, the same actions
    assert ours != theirs


def test_a_failed_update_is_raised_where_the_learner_acts(monkeypatch):
    config = small_config(train_every=1, learning_starts=5, update_lag=1)
    learner = Learner(config, 0)
    monkeypatch.setattr(learner, "gradient_step", lambda batch, tick: 1 / 0)
    try:
        with pytest.raises(RuntimeError, match="update thread failed: ZeroDivisionError"):
            for k, item in enumerate(synthetic_episode_feed(0, 40)):
                learner.streams[0].step(*item, env_step=k)
    finally:
        learner.close()


def test_a_pipelined_run_resumes_exactly_from_inside_an_episode(tmp_path, grid_world):
    config = tiny_config(update_lag=2)
    straight = Trainer(config, tmp_path / "straight", env=grid_world())
    straight.run(progress=False)
    first = Trainer(config.replace(steps=230), tmp_path / "split", env=grid_world())
    first.run(progress=False)
    first.close()
    _, record = read_run(tmp_path / "split")
    assert record["step"] == 230 and record["episode_actions"]
    resumed = Trainer(config, tmp_path / "split", resume=True, env=grid_world())
    resumed.run(progress=False)
    try:
        assert straight.learners[0].updates > 100
        assert_same_learners(straight.learners, resumed.learners)
        assert metrics_rows(tmp_path / "straight") == metrics_rows(tmp_path / "split")
    finally:
        straight.close()
        resumed.close()


def test_the_world_in_a_child_process_gives_the_same_run(tmp_path):
    config = tiny_config(steps=160, update_lag=2)
    local = Trainer(config, tmp_path / "local", env=make_env("tiny"))
    local.run(progress=False)
    remote = Trainer(config, tmp_path / "remote")  # pipelined: the trainer steps the world in a child process
    assert isinstance(remote.env, RemoteEnv)
    remote.run(progress=False)
    try:
        assert local.learners[0].updates > 40
        assert_same_learners(local.learners, remote.learners)
    finally:
        local.close()
        local.env.close()
        remote.close()
    assert remote.env._process.poll() == 0  # closing the trainer stopped its world


def test_the_remote_world_reports_bad_settings():
    with pytest.raises(RuntimeError, match="unknown scenario 'nowhere'"):
        RemoteEnv("nowhere")


def test_pipelined_c51_duel_learns_to_steer(tmp_path):
    trainer = Trainer(tiny_learning_config("c51-duel").replace(update_lag=2), tmp_path / "piped")
    trainer.run(progress=False)
    trainer.close()
    env = make_env("tiny")
    rng = np.random.default_rng(0)
    try:
        taught = run_episodes(env, {"uav_0": functools.partial(greedy_action, trainer.learners[0].online)},
                              episodes=EPISODES, seed=EVAL_SEED)["success_rate"]
        random = run_episodes(env, {"uav_0": lambda frame: int(rng.integers(7))}, episodes=EPISODES,
                              seed=EVAL_SEED)["success_rate"]
    finally:
        env.close()
    assert taught >= 0.9 and taught >= random + 0.7, (taught, random)
