"""Config: presets, validation that names field, value and range, TOML round trip, a docstring per field."""

from __future__ import annotations

from dataclasses import fields

import pytest

from training.config import TrainConfig, field_docs, make_config
from training.schedules import linear_epsilon


def test_paper_preset_is_table_1():
    for algo, n_step in (("dqn", 1), ("duel", 1), ("c51-duel", 3)):
        c = make_config(algo, "paper")
        assert (c.gamma, c.target_update_every, c.learning_rate, c.learning_starts) == (0.995, 1000, 1e-4, 2000)
        assert (c.buffer_size, c.epsilon_decay_steps, c.epsilon_final, c.batch_size) == (50_000, 50_000, 0.01, 1024)
        assert (c.num_atoms, c.v_min, c.v_max, c.n_step, c.train_every) == (51, -10.0, 10.0, n_step, 1)


def test_cpu_preset_departs_from_table_1_only_in_batch_update_rate_and_adam_eps():
    cpu, paper = make_config("c51-duel", "cpu"), make_config("c51-duel", "paper")
    differing = {f.name for f in fields(TrainConfig) if getattr(cpu, f.name) != getattr(paper, f.name)}
    assert differing == {"preset", "batch_size", "train_every", "adam_eps"}
    assert (cpu.batch_size, cpu.train_every, cpu.adam_eps) == (32, 4, 0.01 / 32)


def test_overrides_and_unknown_names():
    assert make_config("dqn", "cpu", n_step=2, scenario="tiny").n_step == 2
    with pytest.raises(KeyError, match="batch"):
        make_config("dqn", "cpu", batch=3)
    with pytest.raises(ValueError, match="algo = 'rainbow' is not known: allowed dqn, duel, c51-duel"):
        make_config("rainbow")
    with pytest.raises(ValueError, match="preset = 'gpu' is not known: allowed cpu, paper"):
        make_config("dqn", "gpu")


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("batch_size", 0, r"batch_size = 0 is out of range: allowed integers 1\.\."),
        ("gamma", 1.5, r"gamma = 1\.5 is out of range: allowed \[0\.0, 1\.0\]"),
        ("learning_rate", 0.0, r"learning_rate = 0\.0 is out of range: allowed \(0\.0, 1\.0\]"),
        ("n_step", 2.5, r"n_step = 2\.5 is out of range: allowed integers 1\.\.100"),
        ("torch_threads", True, r"torch_threads = True is out of range"),
        ("policy", "central", r"policy = 'central' is not known: allowed ip, sp"),
        ("epsilon_final", float("nan"), r"epsilon_final = nan is out of range"),
    ],
)
def test_out_of_range_values_name_field_value_and_range(field, value, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**{field: value})


def test_cross_field_checks():
    with pytest.raises(ValueError, match="v_min"):
        TrainConfig(v_min=5.0, v_max=1.0)
    with pytest.raises(ValueError, match="batch_size = 64 must not exceed buffer_size = 32"):
        TrainConfig(batch_size=64, buffer_size=32)


def test_toml_round_trip(tmp_path):
    config = make_config("duel", "paper", scenario="s2", seed=12, adam_eps=1e-8)
    path = tmp_path / "config.toml"
    config.write_toml(path)
    assert TrainConfig.from_toml(path) == config
    text = path.read_text()
    assert "# Discount factor per step." in text


def test_bad_toml_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("algo = \n")
    with pytest.raises(ValueError, match="not valid TOML"):
        TrainConfig.from_toml(bad)
    bad.write_text('algo = "dqn"\nlearning_rat = 0.1\n')
    with pytest.raises(ValueError, match="unknown config field.*learning_rat"):
        TrainConfig.from_toml(bad)
    bad.write_text("gamma = 2.0\n")
    with pytest.raises(ValueError, match="gamma = 2.0 is out of range"):
        TrainConfig.from_toml(bad)
    with pytest.raises(FileNotFoundError):
        TrainConfig.from_toml(tmp_path / "missing.toml")


def test_every_field_has_a_docstring():
    docs = field_docs()
    assert set(docs) == {f.name for f in fields(TrainConfig)}
    assert all(len(doc) > 10 for doc in docs.values())


def test_epsilon_schedule():
    assert linear_epsilon(0, 1.0, 0.01, 50_000) == 1.0
    assert linear_epsilon(25_000, 1.0, 0.01, 50_000) == pytest.approx(0.505)
    assert linear_epsilon(50_000, 1.0, 0.01, 50_000) == pytest.approx(0.01)
    assert linear_epsilon(80_000, 1.0, 0.01, 50_000) == pytest.approx(0.01)


def test_wilson_interval_known_values():
    from training.metrics import wilson_interval

    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    assert wilson_interval(10, 10) == (pytest.approx(0.7225, abs=1e-4), 1.0)
    low, high = wilson_interval(80, 100)
    assert (low, high) == (pytest.approx(0.7112, abs=1e-4), pytest.approx(0.8666, abs=1e-4))


def test_presets_cost_time_and_scale_rewards_into_the_c51_support_and_old_configs_keep_the_paper_reward(tmp_path):
    from training.config import DEFAULT_REWARD_SCALE, DEFAULT_STEP_COST, TrainConfig, make_config

    for algo in ("dqn", "duel", "c51-duel"):
        for preset in ("cpu", "paper"):
            config = make_config(algo, preset)
            assert (config.reward_scale, config.step_cost) == (DEFAULT_REWARD_SCALE, DEFAULT_STEP_COST)
    # A route's best return (about 180 m of progress at up to 4 per step, then +20) fits the support once scaled.
    config = make_config("c51-duel")
    assert 200 * config.reward_scale <= config.v_max
    # A run folder written before the fields existed has no reward_scale or step_cost line: it reads as the
    # paper's reward, unscaled and with no step cost.
    old = tmp_path / "old.toml"
    old.write_text('algo = "c51-duel"\nsteps = 10\n')
    old_config = TrainConfig.from_toml(old)
    assert (old_config.reward_scale, old_config.step_cost) == (1.0, 0.0)
    with pytest.raises(ValueError, match="reward_scale"):
        make_config("dqn", reward_scale=0.0)
    with pytest.raises(ValueError, match="step_cost"):
        make_config("dqn", step_cost=-1.0)
