"""Learners and UAV streams on synthetic frames: independence, determinism, the stream protocol."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.config import make_config
from training.learner import Learner
from training.networks import unpack_frames
from training.trainer import build_learners, uav_streams


def small_config(algo: str = "c51-duel", **overrides):
    values = dict(
        buffer_size=256,
        batch_size=8,
        learning_starts=20,
        train_every=2,
        target_update_every=25,
        epsilon_decay_steps=100,
    )
    values.update(overrides)
    return make_config(algo, "cpu", **values)


def synthetic_episode_feed(seed: int, steps: int, episode_length: int = 15):
    """(frame, reward, terminated, truncated, first) tuples of a made-up UAV: terminated episodes, then a truncation."""
    rng = np.random.default_rng(seed)
    for t in range(steps):
        k = t % episode_length
        frame = rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)
        if k == 0:
            yield frame, 0.0, False, False, True
        else:
            end = k == episode_length - 1
            kind = (t // episode_length) % 2
            yield frame, float(rng.normal()), end and kind == 0, end and kind == 1, False


def drive(stream, feed):
    """Feed one stream as the trainer does: env_step counts the world steps taken before each observation."""
    actions, env_step = [], 0
    for item in feed:
        env_step += not item[4]
        actions.append(stream.step(*item, env_step=env_step))
    return actions


def parameter_pointers(learner):
    return {p.data_ptr() for p in learner.online.parameters()} | {p.data_ptr() for p in learner.target.parameters()}


def test_ip_learners_share_nothing():
    config = small_config()
    learners = build_learners(config, 3)
    assert len(learners) == 3 and [learner.seed for learner in learners] == [0, 1, 2]
    for i, a in enumerate(learners):
        for b in learners[i + 1 :]:
            assert a.online is not b.online and a.target is not b.target and a.optimizer is not b.optimizer
            assert not parameter_pointers(a) & parameter_pointers(b)
            assert a.replay is not b.replay
            for name in ("frames", "actions", "rewards", "flags", "serials", "next_serials"):
                assert not np.shares_memory(getattr(a.replay, name), getattr(b.replay, name))
            assert a.rng is not b.rng and a.rng.bit_generator is not b.rng.bit_generator
            assert a.torch_generator is not b.torch_generator
            assert a.rng.bit_generator.state != b.rng.bit_generator.state
            assert not torch.equal(a.online.torso.conv1_weight, b.online.torso.conv1_weight)
    # Driving one learner changes nothing in the others.
    before = [learner.online.torso.conv1_weight.clone() for learner in learners]
    states = [learner.rng.bit_generator.state for learner in learners]
    drive(learners[0].streams[0], synthetic_episode_feed(0, 60))
    assert learners[0].updates > 0
    assert not torch.equal(learners[0].online.torso.conv1_weight, before[0])
    for other, weight, state in zip(learners[1:], before[1:], states[1:], strict=True):
        assert torch.equal(other.online.torso.conv1_weight, weight) and other.rng.bit_generator.state == state
        assert other.replay.write_count == 0 and other.transitions == 0 and other.clock == 0


def test_target_network_does_not_share_storage_with_online():
    learner = Learner(small_config(), seed=0)
    online = {p.data_ptr() for p in learner.online.parameters()}
    assert not online & {p.data_ptr() for p in learner.target.parameters()}
    assert all(not p.requires_grad for p in learner.target.parameters())


def test_sp_is_one_learner_with_a_stream_per_uav():
    learners = build_learners(small_config(policy="sp"), 3)
    assert len(learners) == 1
    streams = uav_streams(learners)
    assert [s.index for s in streams] == [0, 1, 2] and all(s.learner is learners[0] for s in streams)
    feeds = [list(synthetic_episode_feed(seed, 40)) for seed in range(3)]
    env_step = 0
    for items in zip(*feeds, strict=True):
        env_step += not items[0][4]
        for stream, item in zip(streams, items, strict=True):
            stream.step(*item, env_step=env_step)
    # Every UAV's transitions went into the one buffer, as three separate chains.
    learner = learners[0]
    assert learner.transitions == sum(sum(1 for f in feed if not (f[2] or f[3])) for feed in feeds)
    assert learner.replay.write_count == learner.transitions + sum(sum(f[3] for f in feed) for feed in feeds)
    # The clock counts each environment step once, not once per UAV.
    assert learner.clock == env_step + 1
    assert learner.updates == len([t for t in range(20, env_step + 2) if t % 2 == 0])


@pytest.mark.parametrize("algo", ["dqn", "duel", "c51-duel"])
def test_same_seed_same_actions_and_parameters(algo):
    def run(seed):
        learner = Learner(small_config(algo), seed=seed)
        actions = drive(learner.streams[0], synthetic_episode_feed(5, 120))
        return learner, actions

    a, actions_a = run(3)
    b, actions_b = run(3)
    c, actions_c = run(4)
    assert a.updates > 30
    assert actions_a == actions_b
    for pa, pb in zip(a.online.state_dict().values(), b.online.state_dict().values(), strict=True):
        assert torch.equal(pa, pb)
    assert actions_a != actions_c


def test_stream_protocol():
    learner = Learner(small_config(), seed=0)
    stream = learner.streams[0]
    frame = np.zeros((84, 84, 3), np.uint8)
    with pytest.raises(ValueError, match="first frame missing"):
        stream.step(frame, 1.0, False, False, False, env_step=0)
    action = stream.step(frame, 0.0, False, False, True, env_step=0)
    assert isinstance(action, int) and 0 <= action < 7
    assert stream.step(frame, 1.0, False, False, False, env_step=1) is not None
    assert stream.step(frame, -20.0, True, False, False, env_step=2) is None
    assert learner.transitions == 2 and learner.clock == 2
    # A truncated end stores the real last frame for bootstrapping.
    stream.step(frame, 0.0, False, False, True, env_step=2)
    last = np.full((84, 84, 3), 9, np.uint8)
    assert stream.step(last, 0.5, False, True, False, env_step=3) is None
    assert np.array_equal(unpack_frames(learner.replay.frames[learner.replay.write_count - 1]), last)


def test_epsilon_follows_the_learner_clock():
    config = small_config(epsilon_decay_steps=10, learning_starts=1000)
    learner = Learner(config, seed=0)
    assert learner.epsilon == 1.0
    drive(learner.streams[0], synthetic_episode_feed(0, 30))
    assert learner.epsilon == pytest.approx(0.01)
    # Once epsilon is at its floor nearly every action is greedy.
    frame = np.zeros((84, 84, 3), np.uint8)
    greedy = learner.greedy_action(frame)
    picks = [learner.explore_or_exploit(frame, learner.clock) for _ in range(200)]
    assert picks.count(greedy) >= 190


def test_updates_follow_train_every_and_learning_starts():
    learner = Learner(small_config(learning_starts=40, train_every=4), seed=0)
    drive(learner.streams[0], synthetic_episode_feed(0, 100))
    assert learner.updates == len([t for t in range(40, learner.clock + 1) if t % 4 == 0])


def test_a_learner_catches_up_on_steps_its_uav_missed():
    config = small_config(learning_starts=20, train_every=4, target_update_every=1000)
    learner = Learner(config, seed=0)
    stream = learner.streams[0]
    items = list(synthetic_episode_feed(0, 60, episode_length=30))
    env_step = 0
    for item in items[:30]:
        env_step += not item[4]
        stream.step(*item, env_step=env_step)
    updates = learner.updates
    # The UAV ended at step 29; the swarm flew on until step 500, then a new episode began.
    stream.step(*items[30], env_step=500)
    assert learner.clock == 501
    assert learner.updates == updates + len([t for t in range(env_step + 1, 502) if t % 4 == 0])
    assert learner.epsilon == learner.epsilon_at(501)


def test_the_stream_stores_rewards_less_the_step_cost_and_scaled():
    frame = np.zeros((84, 84, 3), np.uint8)
    stored = {}
    for scale, cost in ((1.0, 0.0), (0.05, 0.0), (0.05, 1.0)):
        learner = Learner(small_config(reward_scale=scale, step_cost=cost), seed=0)
        stream = learner.streams[0]
        stream.step(frame, 0.0, False, False, True, env_step=0)
        stream.step(frame, 4.0, False, False, False, env_step=1)
        stream.step(frame, 20.0, True, False, False, env_step=2)
        stored[scale, cost] = learner.replay.rewards[: learner.replay.write_count].copy()
    assert stored[1.0, 0.0].tolist() == [4.0, 20.0]
    assert np.allclose(stored[0.05, 0.0], [0.2, 1.0])
    assert np.allclose(stored[0.05, 1.0], [0.15, 0.95])
