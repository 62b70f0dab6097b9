"""n-step replay: returns and bootstraps at episode ends, frames stored once, several streams apart."""

from __future__ import annotations

import numpy as np
import pytest

from training.replay import ReplayBuffer

GAMMA = 0.5


def frame(value: int) -> np.ndarray:
    """A tiny frame whose every byte is ``value``, so a sampled frame tells which step it was."""
    return np.full((2, 2, 1), value, dtype=np.uint8)


def feed_episode(replay, stream, rewards, *, end, first_value, actions=None):
    """One episode of len(rewards) steps; frame values first_value, first_value + 1, ..."""
    replay.begin_episode(stream)
    for k, reward in enumerate(rewards):
        replay.add(stream, frame(first_value + k), actions[k] if actions else k % 7)
        last = k == len(rewards) - 1
        replay.record_outcome(
            stream, reward, terminated=last and end == "terminated", truncated=last and end == "truncated"
        )
        if last and end == "truncated":
            replay.add_final_frame(stream, frame(first_value + len(rewards)))


def targets_by_start_frame(replay):
    """{start frame value: (return, discount, bootstrap frame value)} for every valid start."""
    slots = np.arange(len(replay))
    valid, returns, discounts, bootstrap = replay.n_step_targets(slots)
    return {
        int(replay.frames[s].flat[0]): (float(r), float(d), int(replay.frames[b].flat[0]))
        for s, v, r, d, b in zip(slots, valid, returns, discounts, bootstrap, strict=True)
        if v
    }


def test_terminated_episode_does_not_bootstrap():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=3, frame_shape=(2, 2, 1))
    feed_episode(replay, 0, [1.0, 2.0, 4.0, 8.0], end="terminated", first_value=10)
    t = targets_by_start_frame(replay)
    # Full windows bootstrap from the frame 3 steps on with gamma^3.
    assert t[10] == pytest.approx((1 + 0.5 * 2 + 0.25 * 4, 0.125, 13))
    # Windows that reach the terminal step sum what is left and do not bootstrap.
    assert t[11][:2] == pytest.approx((2 + 0.5 * 4 + 0.25 * 8, 0.0))
    assert t[12][:2] == pytest.approx((4 + 0.5 * 8, 0.0))
    assert t[13][:2] == pytest.approx((8.0, 0.0))
    assert len(t) == 4


def test_truncated_episode_bootstraps_from_the_real_last_frame():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=3, frame_shape=(2, 2, 1))
    feed_episode(replay, 0, [1.0, 2.0, 4.0], end="truncated", first_value=20)
    t = targets_by_start_frame(replay)
    assert t[20] == pytest.approx((1 + 0.5 * 2 + 0.25 * 4, 0.125, 23))
    assert t[21] == pytest.approx((2 + 0.5 * 4, 0.25, 23))
    assert t[22] == pytest.approx((4.0, 0.5, 23))
    # The last frame is stored once, as a bootstrap frame only: it starts no transition.
    assert 23 not in t
    assert len(replay) == 4


def test_window_never_crosses_into_the_next_episode():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=3, frame_shape=(2, 2, 1))
    feed_episode(replay, 0, [1.0, 1.0], end="terminated", first_value=30)
    feed_episode(replay, 0, [5.0, 5.0, 5.0, 5.0], end="terminated", first_value=40)
    t = targets_by_start_frame(replay)
    assert t[30][:2] == pytest.approx((1.5, 0.0))
    assert t[31][:2] == pytest.approx((1.0, 0.0))
    assert t[40] == pytest.approx((5 * 1.75, 0.125, 43))


def test_steps_without_their_window_yet_are_not_sampled():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=3, frame_shape=(2, 2, 1))
    replay.begin_episode(0)
    for k in range(4):
        replay.add(0, frame(k), 0)
        replay.record_outcome(0, 1.0, False, False)
    replay.add(0, frame(4), 0)  # acted on, outcome not known yet
    # Start 0 has frames 1..3 and frame 3 is stored; starts 1.. need frames not stored yet.
    t = targets_by_start_frame(replay)
    assert sorted(t) == [0, 1]
    assert t[1] == pytest.approx((1.75, 0.125, 4))


def test_one_step_returns():
    replay = ReplayBuffer(64, gamma=0.9, n_step=1, frame_shape=(2, 2, 1))
    feed_episode(replay, 0, [1.0, 2.0, 3.0], end="truncated", first_value=0)
    t = targets_by_start_frame(replay)
    assert t == {0: pytest.approx((1.0, 0.9, 1)), 1: pytest.approx((2.0, 0.9, 2)), 2: pytest.approx((3.0, 0.9, 3))}


def test_streams_sharing_a_buffer_keep_their_windows_apart():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=3, num_streams=2, frame_shape=(2, 2, 1))
    replay.begin_episode(0)
    replay.begin_episode(1)
    # Interleaved writes, as the shared learner receives them: stream 0 frames 0.., stream 1 frames 100..
    for k in range(5):
        for stream, base, reward in ((0, 0, 1.0), (1, 100, 10.0)):
            replay.add(stream, frame(base + k), 0)
            replay.record_outcome(stream, reward, terminated=k == 4, truncated=False)
    t = targets_by_start_frame(replay)
    assert t[0] == pytest.approx((1.75, 0.125, 3))
    assert t[100] == pytest.approx((17.5, 0.125, 103))
    assert t[3][:2] == pytest.approx((1.5, 0.0))
    assert t[103][:2] == pytest.approx((15.0, 0.0))


def test_ring_overwrites_oldest_and_keeps_survivors_consistent():
    replay = ReplayBuffer(8, gamma=GAMMA, n_step=3, frame_shape=(2, 2, 1))
    feed_episode(replay, 0, [1.0] * 20, end="terminated", first_value=0)
    assert len(replay) == 8
    t = targets_by_start_frame(replay)
    assert sorted(t) == list(range(12, 20))
    assert t[12] == pytest.approx((1.75, 0.125, 15))


def test_sample_returns_valid_rows_only():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=3, frame_shape=(2, 2, 1))
    feed_episode(replay, 0, [1.0, 2.0, 4.0], end="truncated", first_value=0)
    batch = replay.sample(32, np.random.default_rng(0))
    starts = batch.frames[:, 0, 0, 0]
    assert set(starts.tolist()) <= {0, 1, 2}
    assert np.all(batch.next_frames[:, 0, 0, 0] == 3)
    expected = {0: 1 + 1 + 1.0, 1: 2 + 2.0, 2: 4.0}
    assert batch.returns == pytest.approx([expected[s] for s in starts.tolist()])


def test_memory_per_transition_is_one_frame_plus_bookkeeping():
    replay = ReplayBuffer(50_000, gamma=0.995, n_step=3, store="raw")
    frame_bytes = 84 * 84 * 3
    per_transition = replay.nbytes / replay.capacity
    assert replay.frames.nbytes == 50_000 * frame_bytes
    assert per_transition <= 1.1 * frame_bytes
    # 24: the (stream, episode, step) origin of each frame; 1: the move made before it
    assert per_transition == frame_bytes + 22 + 24 + 1
    # The compressed store, empty, holds its bookkeeping and one pointer a slot (rendered frames:
    # tests/training/test_replay_store.py).
    empty = ReplayBuffer(50_000, gamma=0.995, n_step=3)
    assert empty.nbytes / empty.capacity == 22 + 24 + 1 + 8


def test_next_frame_is_not_a_second_copy():
    replay = ReplayBuffer(64, gamma=GAMMA, n_step=1, frame_shape=(2, 2, 1))
    feed_episode(replay, 0, [1.0] * 10, end="terminated", first_value=0)
    # Ten transitions, ten frames: each next frame is the following transition's own frame.
    assert replay.write_count == 10


def test_outcome_without_action_is_an_error():
    replay = ReplayBuffer(8, gamma=GAMMA, n_step=1, frame_shape=(2, 2, 1))
    replay.begin_episode(0)
    with pytest.raises(ValueError, match="no action waiting"):
        replay.record_outcome(0, 1.0, False, False)


def test_wrong_frame_shape_is_refused():
    replay = ReplayBuffer(8, gamma=GAMMA, n_step=1, frame_shape=(2, 2, 1))
    with pytest.raises(ValueError, match="expected a uint8 frame"):
        replay.add(0, np.zeros((3, 2, 1), np.uint8), 0)
