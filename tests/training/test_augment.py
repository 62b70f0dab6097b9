"""DrQ's random shift: what each update learns from when ``augment = "shift"``; acting is never augmented."""

from __future__ import annotations

import numpy as np
import pytest

from training.config import make_config
from training.learner import Learner, random_shift
from training.networks import pack_frames


def frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 84, 84, 3), dtype=np.uint8)


def test_a_shift_moves_the_picture_by_at_most_pad_pixels_and_repeats_the_edges():
    original = frames(16)
    shifted = random_shift(pack_frames(original), 4, np.random.default_rng(1))
    assert shifted.shape == original.shape and shifted.dtype == np.uint8
    moved = 0
    for before, after in zip(original, shifted, strict=True):
        padded = np.pad(before, ((4, 4), (4, 4), (0, 0)), mode="edge")
        found = [(dy, dx) for dy in range(9) for dx in range(9)
                 if np.array_equal(padded[dy:dy + 84, dx:dx + 84], after)]
        assert found, "every output is a crop of the edge-padded frame"
        moved += found[0] != (4, 4)
    assert moved >= 12  # offsets are drawn: most of 16 frames move


def test_a_vertical_shift_moves_rows_only_so_every_column_keeps_its_bearing():
    original = frames(16, seed=2)
    shifted = random_shift(pack_frames(original), 4, np.random.default_rng(1), vertical=True)
    moved = 0
    for before, after in zip(original, shifted, strict=True):
        padded = np.pad(before, ((4, 4), (0, 0), (0, 0)), mode="edge")
        found = [dy for dy in range(9) if np.array_equal(padded[dy:dy + 84], after)]
        assert found, "every output is a vertical crop of the edge-padded frame"
        moved += found[0] != 4
    assert moved >= 12
    # A frame whose columns differ and whose rows are alike comes back as it was: nothing moves sideways.
    columns = np.broadcast_to(np.arange(84, dtype=np.uint8)[None, :, None] * 3, (84, 84, 3))
    still = np.repeat(columns[None], 8, axis=0)
    assert np.array_equal(random_shift(pack_frames(still), 4, np.random.default_rng(3), vertical=True), still)
    assert not np.array_equal(random_shift(pack_frames(still), 4, np.random.default_rng(3)), still)


def test_a_learner_with_vshift_learns_from_vertically_shifted_frames():
    config = make_config(buffer_size=64, batch_size=8, augment="vshift")
    learner = Learner(config, seed=3)
    stream = learner.streams[0]
    stream.step(frames(1, 0)[0], 0.0, False, False, True, env_step=0)
    for t in range(1, 40):
        stream.step(frames(1, t)[0], 1.0, False, False, False, env_step=t)
    batch = learner.replay.sample(8, np.random.default_rng(0))
    both = Learner(make_config(buffer_size=64, batch_size=8, augment="shift"), seed=3)
    none = Learner(make_config(buffer_size=64, batch_size=8), seed=3)
    losses = {learner.update(batch), both.update(batch), none.update(batch)}
    assert len(losses) == 3  # three different pictures of the same batch


def test_no_pad_is_the_frame_itself_and_the_draws_follow_the_generator():
    original = frames(4)
    assert np.array_equal(random_shift(pack_frames(original), 0, np.random.default_rng(0)), original)
    a = random_shift(pack_frames(original), 4, np.random.default_rng(7))
    b = random_shift(pack_frames(original), 4, np.random.default_rng(7))
    assert np.array_equal(a, b)


def test_augmentation_changes_updates_but_not_the_replay_draws_nor_acting():
    plain = Learner(make_config(buffer_size=64, batch_size=8), seed=3)
    shifted = Learner(make_config(buffer_size=64, batch_size=8, augment="shift"), seed=3)
    for learner in (plain, shifted):
        stream = learner.streams[0]
        stream.step(frames(1, 0)[0], 0.0, False, False, True, env_step=0)
        for t in range(1, 40):
            stream.step(frames(1, t)[0], 1.0, False, False, False, env_step=t)
    batch_rng_state = plain.rng.bit_generator.state
    assert batch_rng_state == shifted.rng.bit_generator.state  # augmentation draws from its own generator
    frame = frames(1, 99)[0]
    assert plain.greedy_action(frame) == shifted.greedy_action(frame)  # no update has run yet: same weights
    batch = plain.replay.sample(8, np.random.default_rng(0))
    loss_plain = plain.update(batch)
    loss_shifted = shifted.update(batch)
    assert loss_plain != pytest.approx(loss_shifted, rel=1e-9)


def test_augmentation_is_a_checked_config_field():
    with pytest.raises(ValueError, match="augment = 'flip' is not known"):
        make_config(augment="flip")
    with pytest.raises(ValueError, match="augment_pad = 40 is out of range"):
        make_config(augment="shift", augment_pad=40)


def test_the_augmentation_generator_is_saved_and_restored():
    learner = Learner(make_config(augment="shift"), seed=5)
    learner.augment_rng.integers(10, size=3)
    state = learner.state_dict()
    other = Learner(make_config(augment="shift"), seed=6)
    other.load_state_dict(state)
    assert other.augment_rng.integers(1 << 30) == learner.augment_rng.integers(1 << 30)
