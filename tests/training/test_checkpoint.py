"""Learner checkpoints: a round trip restores everything, frames are saved incrementally, bad files are named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from training.checkpoint import load_learner, load_policy_network, save_learner
from training.config import make_config
from training.learner import Learner


def small_config(algo: str = "c51-duel", **overrides):
    values = dict(
        buffer_size=64, batch_size=8, learning_starts=10, train_every=2, target_update_every=15, epsilon_decay_steps=60
    )
    values.update(overrides)
    return make_config(algo, "cpu", **values)


def feed(seed: int, steps: int):
    """UavStream.step arguments of a made-up UAV whose episodes last 11 steps; env_step = t - episodes begun."""
    rng = np.random.default_rng(seed)
    for t in range(steps):
        frame = rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)
        if t % 12 == 0:
            yield frame, 0.0, False, False, True, t - t // 12
        else:
            yield frame, float(rng.normal()), t % 12 == 11, False, False, t - t // 12


def save(learner, run_dir: Path, segments=None, name="learner_0.pt"):
    return save_learner(learner, run_dir / name, run_dir=run_dir, frames_dir=Path("replay"), segments=segments or [])


def test_round_trip_restores_everything_and_the_future(tmp_path):
    items = list(feed(0, 100))
    learner = Learner(small_config(), seed=3)
    for item in items[:50]:
        learner.streams[0].step(*item)
    segments = save(learner, tmp_path)
    restored = Learner(small_config(), seed=99)
    assert load_learner(restored, tmp_path / "learner_0.pt", tmp_path) == segments
    assert (restored.clock, restored.transitions, restored.updates) == (
        learner.clock,
        learner.transitions,
        learner.updates,
    )
    for a, b in zip(learner.online.state_dict().values(), restored.online.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(learner.target.state_dict().values(), restored.target.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    for name in ("frames", "actions", "rewards", "flags", "serials", "next_serials"):
        assert np.array_equal(getattr(learner.replay, name), getattr(restored.replay, name)), name
    assert restored.rng.bit_generator.state == learner.rng.bit_generator.state
    assert torch.equal(restored.torch_generator.get_state(), learner.torch_generator.get_state())
    # The same future: actions and parameters stay identical from here on.
    future = [learner.streams[0].step(*item) for item in items[50:]]
    assert future == [restored.streams[0].step(*item) for item in items[50:]]
    for a, b in zip(learner.online.parameters(), restored.online.parameters(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(
        learner.optimizer.state_dict()["state"][0]["exp_avg"], restored.optimizer.state_dict()["state"][0]["exp_avg"]
    )


def test_frames_are_saved_incrementally_and_overwritten_segments_dropped(tmp_path):
    learner = Learner(small_config(), seed=0)
    items = feed(1, 300)
    segments = []
    for round_ in range(5):
        for _ in range(40):
            learner.streams[0].step(*next(items))
        segments = save(learner, tmp_path, segments)
        # Each save writes only the frames written since the last one.
        first, end, name = segments[-1]
        assert end == learner.replay.write_count and (round_ == 0 or end - first <= 40)
        assert all(s[1] > learner.replay.write_count - learner.replay.capacity for s in segments)
        assert all((tmp_path / s[2]).is_file() for s in segments)
    restored = Learner(small_config(), seed=0)
    load_learner(restored, tmp_path / "learner_0.pt", tmp_path)
    assert np.array_equal(restored.replay.frames, learner.replay.frames)


def test_policy_network_alone(tmp_path):
    learner = Learner(small_config("duel"), seed=2)
    save(learner, tmp_path)
    network = load_policy_network(tmp_path / "learner_0.pt", small_config("duel"))
    for a, b in zip(network.state_dict().values(), learner.online.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_checkpoint_from_another_algo_is_refused(tmp_path):
    save(Learner(small_config("dqn"), seed=0), tmp_path)
    with pytest.raises(ValueError, match="written by algo 'dqn', but this run uses 'c51-duel'"):
        load_learner(Learner(small_config("c51-duel"), seed=0), tmp_path / "learner_0.pt", tmp_path)
    with pytest.raises(ValueError, match="written by algo 'dqn'"):
        load_policy_network(tmp_path / "learner_0.pt", small_config("duel"))


def test_truncated_or_foreign_files_are_named(tmp_path):
    learner = Learner(small_config(), seed=0)
    for item in feed(0, 30):
        learner.streams[0].step(*item)
    segments = save(learner, tmp_path)
    path = tmp_path / "learner_0.pt"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"learner_0\.pt is truncated or corrupt"):
        load_learner(Learner(small_config(), seed=0), path, tmp_path)
    path.write_bytes(data)
    segment = tmp_path / segments[0][2]
    segment.write_bytes(segment.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"replay segment .* is truncated or corrupt"):
        load_learner(Learner(small_config(), seed=0), path, tmp_path)
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not a learner checkpoint"):
        load_learner(Learner(small_config(), seed=0), tmp_path / "other.pt", tmp_path)
    with pytest.raises(FileNotFoundError):
        load_learner(Learner(small_config(), seed=0), tmp_path / "missing.pt", tmp_path)


def test_atomic_write_leaves_no_partial_file(tmp_path):
    from training.checkpoint import atomic_write

    def failing(temp):
        temp.write_bytes(b"half")
        raise OSError("disk full")

    target = tmp_path / "file.bin"
    target.write_bytes(b"old")
    with pytest.raises(OSError):
        atomic_write(target, failing)
    assert target.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [target]
