"""The compressed frame store: rendered frames fit the memory bound, and it samples what the raw store samples."""

from __future__ import annotations

import numpy as np
import pytest

from training.config import make_config
from training.learner import Learner
from training.networks import PACKED_FRAME_BYTES
from training.replay import ReplayBuffer

BYTES_PER_TRANSITION_BOUND = 6_000
"""The goal: a stored transition (frame and bookkeeping) costs at most this, on rendered city frames."""


@pytest.fixture(scope="module")
def rendered() -> np.ndarray:
    """Packed frames rendered by the world: random flights in the plain, real-district and planned cities."""
    from bench.learner import rendered_frames

    return rendered_frames(["s1", "helsinki", "plans"], 30)


def replay_of(store: str, capacity: int, **kwargs) -> ReplayBuffer:
    return ReplayBuffer(capacity, gamma=0.9, n_step=3, frame_shape=(PACKED_FRAME_BYTES,), store=store, **kwargs)


def feed(replay: ReplayBuffer, frames: np.ndarray, seed: int = 0) -> None:
    """Two interleaved streams of episodes of 3..12 steps over ``frames``: terminated, truncated (with their
    last frame) and cut ends, an action the world replaced now and then."""
    rng = np.random.default_rng(seed)
    left = [0, 0]
    for stream in range(replay.num_streams):
        replay.begin_episode(stream)
    for index, frame in enumerate(frames):
        stream = index % replay.num_streams
        if left[stream] == 0:
            replay.begin_episode(stream)
            left[stream] = int(rng.integers(3, 13))
        replay.add(stream, frame, int(rng.integers(7)), origin=(stream, index, left[stream]))
        left[stream] -= 1
        end = ("terminated", "truncated", "cut")[int(rng.integers(3))] if left[stream] == 0 else None
        if end == "cut":
            replay.cut(stream)
            continue
        applied = int(rng.integers(7)) if rng.random() < 0.1 else None
        replay.record_outcome(stream, float(rng.normal()), end == "terminated", end == "truncated", applied=applied)
        if end == "truncated":
            replay.add_final_frame(stream, frames[(index + 1) % len(frames)])


def test_rendered_frames_cost_at_most_the_bound_per_transition(rendered):
    raw, packed = replay_of("raw", len(rendered)), replay_of("lz4", len(rendered))
    for replay in (raw, packed):
        replay.begin_episode(0)
        for frame in rendered:
            replay.add(0, frame, 0)
            replay.record_outcome(0, 0.0, False, False)
    per_transition = packed.nbytes / len(packed)
    assert raw.nbytes / len(raw) == PACKED_FRAME_BYTES + 47
    assert per_transition <= BYTES_PER_TRANSITION_BOUND, per_transition
    # Every frame of every city compresses, not just on average.
    assert max(len(blob) for blob in packed.frames.blobs) < PACKED_FRAME_BYTES // 3
    assert np.array_equal(np.asarray(packed.frames), np.asarray(raw.frames))


@pytest.mark.parametrize("capacity", [64, 4096])
def test_compressed_store_samples_the_batches_of_the_raw_store(rendered, capacity):
    """A ring that overwrites its frames many times (64) and one that holds them all (4096)."""
    frames = np.concatenate([rendered, rendered[::-1]])
    raw, packed = replay_of("raw", capacity, num_streams=2), replay_of("lz4", capacity, num_streams=2)
    feed(raw, frames)
    feed(packed, frames)
    for key, value in raw.state_dict().items():
        assert np.array_equal(value, packed.state_dict()[key]), key
    rng_raw, rng_packed = np.random.default_rng(5), np.random.default_rng(5)
    for batch_size in (1, 32, 256):
        a, b = raw.sample(batch_size, rng_raw), packed.sample(batch_size, rng_packed)
        assert a.frames.dtype == b.frames.dtype == np.uint8 and a.frames.shape == (batch_size, PACKED_FRAME_BYTES)
        for name in ("frames", "actions", "returns", "discounts", "next_frames"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    low, high = raw.live_serials()
    assert np.array_equal(raw.frames_in(low, high), packed.frames_in(low, high))


def test_a_batch_keeps_the_frames_it_drew_when_the_ring_overwrites_them(rendered):
    raw, packed = replay_of("raw", 64), replay_of("lz4", 64)
    feed(raw, rendered[:100])
    feed(packed, rendered[:100])
    a, b = raw.sample(32, np.random.default_rng(1)), packed.sample(32, np.random.default_rng(1))
    # b's frames are decompressed only when read: after the ring has been overwritten all over.
    feed(packed, rendered[100:300], seed=1)
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.next_frames, b.next_frames)


def test_frames_round_trip_between_stores_as_checkpoints_move_them(rendered):
    """frames_in / put_frames (checkpoint segments, distillation) carry the same frames either way."""
    source = replay_of("lz4", 128, num_streams=2)
    feed(source, np.concatenate([rendered, rendered[:40]]))
    low, high = source.live_serials()
    segments = [(first, source.frames_in(first, min(first + 50, high))) for first in range(low, high, 50)]
    for store in ("raw", "lz4"):
        restored = replay_of(store, 128, num_streams=2)
        restored.load_state_dict(source.state_dict())
        for first, frames in segments:
            restored.put_frames(first, frames)
        assert np.array_equal(np.asarray(restored.frames), np.asarray(source.frames)), store
        a, b = source.sample(64, np.random.default_rng(2)), restored.sample(64, np.random.default_rng(2))
        assert np.array_equal(a.frames, b.frames) and np.array_equal(a.next_frames, b.next_frames)


def test_frames_lz4_cannot_shrink_are_kept_as_they_are():
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (10, PACKED_FRAME_BYTES), dtype=np.uint8)
    replay = replay_of("lz4", 16)
    replay.begin_episode(0)
    for frame in noise:
        replay.add(0, frame, 0)
    assert all(len(blob) == PACKED_FRAME_BYTES for blob in replay.frames.blobs[:10])
    assert np.array_equal(replay.frames[np.arange(10)], noise)
    # Slots never written read as zeros, as in the raw store.
    assert not replay.frames[12].any() and replay.frames[12].shape == (PACKED_FRAME_BYTES,)
    # Tiny frames (the unit tests' 2x2x1) are never smaller compressed either.
    tiny = ReplayBuffer(8, gamma=0.9, n_step=1, frame_shape=(2, 2, 1))
    tiny.begin_episode(0)
    tiny.add(0, np.full((2, 2, 1), 7, np.uint8), 0)
    assert tiny.frames[0].shape == (2, 2, 1) and (tiny.frames[0] == 7).all()


def test_an_unknown_store_is_refused():
    with pytest.raises(ValueError, match="store = 'zip' is not known: allowed raw, lz4"):
        ReplayBuffer(8, gamma=0.9, n_step=1, store="zip")


def test_learners_store_compressed_and_learn_as_from_the_raw_store(rendered):
    """The learner's replay is the compressed one; the same frames give the same updates as raw frames."""
    config = make_config("c51-duel", "cpu", buffer_size=256, batch_size=16)
    learners = [Learner(config, seed=0), Learner(config, seed=0)]
    assert learners[0].replay.frames.kind == "lz4"
    learners[1].replay = ReplayBuffer(
        256, gamma=config.gamma, n_step=config.n_step, frame_shape=(PACKED_FRAME_BYTES,), store="raw"
    )
    losses = []
    for learner in learners:
        feed(learner.replay, rendered[:200])
        losses.append([learner.update(learner.replay.sample(16, learner.rng)) for _ in range(3)])
    assert losses[0] == losses[1]
    for a, b in zip(learners[0].online.parameters(), learners[1].online.parameters(), strict=True):
        assert np.array_equal(a.detach().numpy(), b.detach().numpy())
