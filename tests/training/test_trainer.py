"""In-process trainer on the real world: determinism, exact resume, run folder, IP and SP on three UAVs."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from training.config import TrainConfig, make_config
from training.trainer import Trainer, read_run, train


def tiny_config(algo: str = "c51-duel", **overrides) -> TrainConfig:
    values = dict(
        scenario="tiny",
        steps=400,
        log_every=100,
        buffer_size=300,
        batch_size=8,
        learning_starts=50,
        train_every=2,
        target_update_every=50,
        epsilon_decay_steps=300,
    )
    values.update(overrides)
    return make_config(algo, "cpu", **values)


def metrics_rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as stream:
        return [{k: v for k, v in row.items() if k != "steps_per_s"} for row in csv.DictReader(stream)]


def assert_same_learners(a, b):
    assert len(a) == len(b)
    for la, lb in zip(a, b, strict=True):
        assert (la.clock, la.transitions, la.updates) == (lb.clock, lb.transitions, lb.updates)
        for pa, pb in zip(la.online.state_dict().values(), lb.online.state_dict().values(), strict=True):
            assert torch.equal(pa, pb)
        for name in ("frames", "actions", "rewards", "flags", "next_serials"):
            assert np.array_equal(getattr(la.replay, name), getattr(lb.replay, name)), name
        assert la.rng.bit_generator.state == lb.rng.bit_generator.state


def test_same_seed_same_run(tmp_path):
    config = tiny_config(steps=250)
    first = Trainer(config, tmp_path / "a")
    first.run(progress=False)
    second = Trainer(config, tmp_path / "b")
    second.run(progress=False)
    assert first.learners[0].updates > 50
    assert_same_learners(first.learners, second.learners)
    assert metrics_rows(tmp_path / "a") == metrics_rows(tmp_path / "b")
    other = Trainer(config.replace(seed=1), tmp_path / "c")
    other.run(progress=False)
    assert not np.array_equal(other.learners[0].replay.actions, first.learners[0].replay.actions)


def test_resume_continues_exactly_from_inside_an_episode(tmp_path, grid_world):
    # A world whose frames depend on its state alone: a resumed run must then match a straight one bit for bit.
    config = tiny_config()
    straight = Trainer(config, tmp_path / "straight", env=grid_world())
    straight.run(progress=False)

    Trainer(config.replace(steps=230), tmp_path / "split", env=grid_world()).run(progress=False)
    _, record = read_run(tmp_path / "split")
    assert record["step"] == 230 and record["episode_actions"], "the stop should fall inside an episode"
    resumed = Trainer(config, tmp_path / "split", resume=True, env=grid_world())
    resumed.run(progress=False)

    assert straight.learners[0].updates > 100
    assert_same_learners(straight.learners, resumed.learners)
    assert resumed.episode == straight.episode
    assert metrics_rows(tmp_path / "straight") == metrics_rows(tmp_path / "split")
    assert [r["step"] for r in metrics_rows(tmp_path / "split")] == ["100", "200", "300", "400"]


def test_resume_brings_the_city_world_back_to_the_checkpoint(tmp_path):
    config = tiny_config(steps=330)
    train(config.replace(steps=230), tmp_path / "run", progress=False)
    # Resuming replays the episode in progress and checks the frames against the checkpoint's CRC.
    resumed = Trainer(config, tmp_path / "run", resume=True)
    assert resumed.step == 230 and resumed.feed
    resumed.run(progress=False)
    assert [r["step"] for r in metrics_rows(tmp_path / "run")] == ["100", "200", "300"]


def test_resume_refuses_a_world_that_does_not_come_back(tmp_path, grid_world):
    class OtherStarts(grid_world):
        def reset(self, seed=None, options=None):
            return super().reset(seed=seed + 1, options=options)

    config = tiny_config(steps=230)
    Trainer(config, tmp_path / "run", env=grid_world()).run(progress=False)
    with pytest.raises(ValueError, match="did not come back to the checkpointed state"):
        Trainer(config, tmp_path / "run", resume=True, env=OtherStarts())


def test_run_folder(tmp_path):
    config = tiny_config(steps=300, buffer_size=150)
    train(config, tmp_path / "run", progress=False)
    run = tmp_path / "run"
    assert TrainConfig.from_toml(run / "config.toml") == config
    saved, record = read_run(run)
    assert record["step"] == 300 and record["algo"] == "c51-duel"
    # Only the latest checkpoint's files remain; replay segments the ring overwrote are gone.
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["learner_0-0000000300.pt"]
    segments = sorted(p.name for p in (run / "replay" / "learner_0").iterdir())
    assert segments and "frames-0000000000-0000000100.npz" not in segments
    rows = metrics_rows(run)
    assert [r["step"] for r in rows] == ["100", "200", "300"]
    assert all(int(r["episodes"]) > 0 for r in rows)
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in rows)
    with pytest.raises(ValueError, match="already holds a run"):
        train(config, run, progress=False)


@pytest.mark.parametrize("policy", ["ip", "sp"])
def test_three_uavs(tmp_path, policy):
    config = tiny_config(scenario="s1", policy=policy, steps=120, log_every=60, learning_starts=30)
    trainer = Trainer(config, tmp_path / policy)
    acted = []
    step = trainer.env.step

    def counting_step(actions):
        acted.append(sorted(actions))
        return step(actions)

    trainer.env.step = counting_step
    trainer.run(progress=False)
    expected = 3 if policy == "ip" else 1
    assert len(trainer.learners) == expected
    _, record = read_run(tmp_path / policy)
    assert len(record["learners"]) == expected
    assert all(learner.updates > 0 for learner in trainer.learners)
    if policy == "ip":
        # Each learner acted for, and learned from, its own UAV only.
        assert [len(learner.streams) for learner in trainer.learners] == [1, 1, 1]
        for i, learner in enumerate(trainer.learners):
            assert learner.transitions == sum(f"uav_{i}" in step_actions for step_actions in acted)
    else:
        assert len(trainer.learners[0].streams) == 3
        assert trainer.learners[0].transitions == sum(len(step_actions) for step_actions in acted)
