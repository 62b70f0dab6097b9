"""Pipelined learners: updates on their own thread, weights acting a fixed number of steps later, exactly."""

from __future__ import annotations

import functools
import os
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.training.test_learner import small_config, synthetic_episode_feed
from tests.training.test_learning import EPISODES, EVAL_SEED, tiny_learning_config
from tests.training.test_trainer import assert_same_learners, metrics_rows, tiny_config
from training.evaluate import greedy_action, run_episodes
from training.learner import LOW_PRIORITY_NICE, Learner, update_offset
from training.trainer import Trainer, build_learners, read_run
from world import make_env
from world.remote import RemoteEnv


def weights(network) -> list[torch.Tensor]:
    return [p.detach().clone() for p in network.parameters()]


@pytest.mark.parametrize(("lag", "every", "offset", "priority", "defer"),
                         [(1, 1, 0, "normal", False), (3, 1, 0, "normal", False), (2, 2, 1, "idle", True)])
def test_the_weights_of_an_update_act_exactly_lag_steps_later(lag, every, offset, priority, defer):
    # Random actions only (epsilon 1): both learners store the same transitions and sample the same batches,
    # so the pipelined one's online network goes through the inline one's states, and acts with them late.
    # The last case: staggered updates (offset 1), the update thread at SCHED_IDLE, and the updates due after
    # each action run by run_due once the action is out, as an agent process runs them.
    config = small_config(epsilon_start=1.0, epsilon_final=1.0, train_every=every, learning_starts=10)
    inline = Learner(config, 5, offset=offset)
    piped = Learner(config.replace(update_lag=lag, update_priority=priority), 5, offset=offset)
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
            b = piped.streams[0].step(*item, env_step=env_step, defer_updates=defer)
            assert a == b
            if defer and b is not None:
                assert piped.clock == env_step  # the updates due wait for run_due
                piped.run_due()
            assert piped.clock == inline.clock
            after[env_step] = weights(inline.online)
        piped.worker.drain()
        assert inline.updates == piped.updates > 50 // every
        assert all(torch.equal(a, b) for a, b in zip(weights(inline.online), weights(piped.online), strict=True))
        assert inline.rng.bit_generator.state == piped.rng.bit_generator.state
        assert acted_with_update > 30  # the comparison covers weights that the updates changed
        assert piped.worker.priority == (priority if sys.platform.startswith("linux") else "normal")
    finally:
        piped.close()


def test_staggered_learners_update_at_their_own_steps():
    config = small_config(epsilon_start=1.0, epsilon_final=1.0, train_every=4, learning_starts=10)
    assert [update_offset(config, i) for i in range(6)] == [0] * 6
    staggered = config.replace(update_stagger=True)
    assert [update_offset(staggered, i) for i in range(6)] == [0, 1, 2, 3, 0, 1]
    assert [learner.offset for learner in build_learners(staggered, 3)] == [0, 1, 2]
    assert [learner.offset for learner in build_learners(staggered.replace(policy="sp"), 3)] == [0]
    for offset in range(4):
        learner = Learner(config, 1, offset=offset)
        ticks = []
        for env_step, item in enumerate(synthetic_episode_feed(2, 60, episode_length=60)):
            before = learner.updates
            learner.streams[0].step(*item, env_step=env_step)
            if learner.updates > before:
                ticks.append(learner.clock)
        assert ticks and all((t + offset) % 4 == 0 and t >= 10 for t in ticks), (offset, ticks)
        assert len(ticks) == len([t for t in range(10, learner.clock + 1) if (t + offset) % 4 == 0])


def _thread_nice_and_policy(tid: int) -> tuple[int, int]:
    # /proc/<pid>/task/<tid>/stat: after the command's closing parenthesis, field 19 is the nice value and
    # field 41 the scheduling policy (proc(5)).
    fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[16]), int(fields[38])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread priorities are Linux's")
@pytest.mark.parametrize("priority", ["normal", "low", "idle"])
def test_the_update_thread_runs_at_the_priority_asked_for(priority):
    learner = Learner(small_config(update_lag=1, update_priority=priority), 0)
    try:
        assert learner.worker.wait_started()
        tid = learner.worker.native_id
        assert tid is not None and tid != threading.get_native_id()
        nice, policy = _thread_nice_and_policy(tid)
        own_nice, own_policy = _thread_nice_and_policy(threading.get_native_id())
        assert own_policy == os.SCHED_OTHER
        assert os.getpriority(os.PRIO_PROCESS, tid) == nice
        if priority == "normal":
            assert (nice, policy) == (own_nice, os.SCHED_OTHER)
        elif priority == "low":
            assert (nice, policy) == (min(19, own_nice + LOW_PRIORITY_NICE), os.SCHED_OTHER)
        else:
            assert policy == os.SCHED_IDLE == os.sched_getscheduler(tid)
        assert learner.worker.priority == priority
        assert _thread_nice_and_policy(threading.get_native_id()) == (own_nice, own_policy)  # this thread's kept
    finally:
        learner.close()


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
