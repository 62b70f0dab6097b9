"""One source of learner defaults: a partial config file means the same to `swarm agent` and `swarm train`."""

from __future__ import annotations

import pytest

from training.config import load_config, make_config


@pytest.fixture
def dqn_only(tmp_path):
    path = tmp_path / "train.toml"
    path.write_text('algo = "dqn"\n')
    return path


def test_a_partial_file_takes_its_algorithms_preset_defaults(dqn_only, tmp_path):
    config = load_config(dqn_only)
    assert config == make_config("dqn", "cpu")
    assert (config.n_step, config.reward_scale, config.step_cost) == (1, 0.05, 1.0)
    paper = tmp_path / "paper.toml"
    paper.write_text('preset = "paper"\nseed = 4\n')
    assert load_config(paper) == make_config("c51-duel", "paper", seed=4)
    assert load_config(paper, seed=9, algo="duel") == make_config("duel", "paper", seed=9)


def test_a_complete_file_reads_back_as_written(tmp_path):
    config = make_config("duel", "paper", scenario="s2", seed=12, n_step=5, reward_scale=0.5)
    path = tmp_path / "full.toml"
    config.write_toml(path)
    assert load_config(path) == config


def test_bad_files_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('algo = "dqn"\ngamma = 2.0\n')
    with pytest.raises(ValueError, match=r"bad.toml.*gamma = 2.0 is out of range"):
        load_config(bad)
    bad.write_text('algo = "nope"\n')
    with pytest.raises(ValueError, match=r"bad.toml.*algo"):
        load_config(bad)


def test_swarm_agent_reads_the_file_as_swarm_train_does(dqn_only, tmp_path, monkeypatch):
    from agents.agent import AgentConfig, Policy
    from swarm.cli import main

    policy = Policy(AgentConfig(mode="train", train_config=dqn_only, checkpoint_dir=tmp_path / "agents"))
    agent_config = policy.learner.config

    seen = {}

    def fake_train(config, out, **kwargs):
        seen["config"] = config
        return {}

    monkeypatch.setattr("training.trainer.train", fake_train)
    assert main(["train", "--config", str(dqn_only), "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    assert agent_config == seen["config"] == make_config("dqn", "cpu")
