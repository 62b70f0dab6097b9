"""Fine-tuning: a run that starts from distilled networks (``--init-from``) and learns on from the reward.

On the tiny-wall family a distilled student taught briefly passes about one unseen wall in four. A fine-tune
with plain TD from it forgets what it was taught (the distilled scores are logits, not returns); one where
the student flies the first steps of each episode (jump-start RL, its span falling to 0) learns past it on
walls neither run saw.
"""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch

from swarm.cli import main
from training.config import make_config
from training.distill import DistillConfig, distill
from training.evaluate import greedy_action, load_policies, run_episodes
from training.finetune import init_networks
from training.learner import margin_loss
from training.trainer import Trainer, train
from world import episode_seed, make_env

HELD_OUT = "0-999"
EPISODES = 60


def fly(network, city_seeds: str = HELD_OUT) -> float:
    env = make_env("tiny-wall", city_seeds=city_seeds)
    try:
        return run_episodes(env, {"uav_0": functools.partial(greedy_action, network)}, episodes=EPISODES,
                            seed=77)["success_rate"]
    finally:
        env.close()


def tune_config(source, **changes):
    values = dict(scenario="tiny-wall", log_every=1000, buffer_size=10000, learning_starts=300, train_every=2,
                  target_update_every=300, epsilon_decay_steps=3000, init_from=str(source))
    return make_config("c51-duel", "cpu", **(values | changes))


@pytest.fixture(scope="module")
def weak(tmp_path_factory):
    """A student of two short DAgger iterations on the eight training walls."""
    run = tmp_path_factory.mktemp("weak") / "distilled"
    distill(DistillConfig(scenario="tiny-wall", iterations=2, episodes_per_iteration=10, updates_per_iteration=100,
                          seed=0), run, announce=lambda line: None)
    return run


def test_a_fine_tune_starts_from_the_given_weights_exactly(weak, tmp_path):
    source, _ = load_policies(weak)
    trainer = Trainer(tune_config(weak, steps=10, guide_steps=5, prior_weight=1.0), tmp_path / "tuned")
    try:
        learner = trainer.learners[0]
        for network in (learner.online, learner.target, learner.prior):
            for name, value in source[0].state_dict().items():
                assert torch.equal(network.state_dict()[name], value), name
        env = make_env("tiny-wall", city_seeds=HELD_OUT)
        frames = []
        for k in range(4):
            observations, _ = env.reset(seed=episode_seed(3, k))
            frames.append(observations["uav_0"])
        env.close()
        assert [learner.greedy_action(f) for f in frames] == [greedy_action(source[0], f) for f in frames]
    finally:
        trainer.close()


def test_a_policy_folder_starts_a_fine_tune_with_the_same_moves(weak, tmp_path, capsys):
    folder = tmp_path / "policies"
    assert main(["export", str(weak), "--all", str(folder)]) == 0
    capsys.readouterr()
    config = tune_config(folder, steps=10)
    networks = init_networks(config, 1)
    source, _ = load_policies(weak)
    env = make_env("tiny-wall", city_seeds=HELD_OUT)
    try:
        moves, theirs = [], []
        for k in range(12):
            observations, _ = env.reset(seed=episode_seed(4, k))
            for _ in range(3):
                frame = observations["uav_0"]
                moves.append(greedy_action(networks[0], frame))
                theirs.append(greedy_action(source[0], frame))
                observations, *_ = env.step({"uav_0": moves[-1]})
                if not env.agents:
                    break
    finally:
        env.close()
    assert moves == theirs and len(set(moves)) > 1


def test_jump_start_fine_tuning_improves_a_weak_student_on_unseen_walls(weak, tmp_path):
    source, _ = load_policies(weak)
    start = fly(source[0])
    trainer = Trainer(tune_config(weak, steps=3000, seed=4, epsilon_start=0.3, guide_steps=40,
                                  guide_decay_steps=3000), tmp_path / "jump-start")
    try:
        trainer.run(progress=False)
        tuned = fly(trainer.learners[0].online)
    finally:
        trainer.close()
    assert start <= 0.35, start  # a weak start: it passes about one unseen wall in four
    assert tuned >= start + 0.12, (tuned, start)  # the same 60 held-out episodes for both


def test_the_margin_loss_is_zero_once_the_experts_move_leads_by_the_margin():
    q = torch.tensor([[1.0, 0.1, -0.5], [0.0, 0.5, 0.4]])
    expert = torch.tensor([0, 2])
    # row 0: leads by 0.9 >= 0.8, nothing to pay; row 1: max(0 + .8, .5 + .8, .4) - .4 = 0.9
    assert torch.isclose(margin_loss(q, expert, 0.8), torch.tensor(0.45))
    assert margin_loss(q, torch.tensor([0, 1]), 0.0) == 0.0


def test_a_fine_tune_resumes_exactly_with_its_prior(weak, tmp_path):
    config = tune_config(weak, steps=600, seed=5, epsilon_start=0.3, guide_steps=20, guide_decay_steps=600,
                         prior_weight=0.5, refit_steps=400, log_every=300)
    train(config.replace(steps=300), tmp_path / "split", progress=False)
    train(config, tmp_path / "split", resume=True, progress=False)
    train(config, tmp_path / "whole", progress=False)
    split, _ = load_policies(tmp_path / "split")
    whole, _ = load_policies(tmp_path / "whole")
    for name, value in whole[0].state_dict().items():
        assert torch.equal(split[0].state_dict()[name], value), name
    metrics = [(tmp_path / run / "metrics.csv").read_text() for run in ("split", "whole")]
    assert metrics[0].splitlines()[1:] and [r.split(",")[:3] for r in metrics[0].splitlines()] == [
        r.split(",")[:3] for r in metrics[1].splitlines()]


def test_bad_fine_tune_settings_are_one_line_errors(weak, tmp_path, capsys):
    cam150 = tmp_path / "cam150"
    distill(DistillConfig(scenario="s1-cam150", iterations=1, episodes_per_iteration=1, updates_per_iteration=1,
                          max_steps=3), cam150, announce=lambda line: None)
    not_a_run = tmp_path / "empty"
    not_a_run.mkdir()
    for argv, message in (
        (["--init-from", str(tmp_path / "nowhere")], "does not exist"),
        (["--init-from", str(not_a_run)], "is neither a run folder"),
        (["--init-from", str(cam150), "--scenario", "s1"], "has another camera than 's1-cam150'"),
        (["--init-from", str(weak), "--scenario", "s1"], "holds 1 network(s), this run has 3 learner(s)"),
        (["--init-from", "agents/policies/generalist"], "is an ensemble of 3 networks"),
        (["--init-from", str(weak), "--algo", "dqn"], "has algo = 'c51-duel', this run 'dqn'"),
        (["--prior-weight", "1"], "prior_weight = 1.0 needs init_from"),
        (["--init-from", str(weak), "--guide-steps", "-1"], "guide_steps = -1 is out of range"),
    ):
        out = tmp_path / f"run-{len(argv)}-{abs(hash(message))}"
        assert main(["train", "--out", str(out), "--steps", "10", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (argv, err)
        assert not out.exists()  # refused before any folder is made


def test_a_fine_tune_takes_its_scenario_from_the_source(weak, tmp_path, capsys):
    out = tmp_path / "tuned"
    assert main(["train", "--init-from", str(weak), "--out", str(out), "--steps", "20", "--log-every", "10",
                 "--epsilon-start", "0.1", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 20
    text = (out / "config.toml").read_text()
    assert 'scenario = "tiny-wall"' in text and f'init_from = "{weak}"' in text
    networks, scenario = load_policies(out)
    assert scenario == "tiny-wall" and len(networks) == 1
    assert np.isfinite(networks[0].head_weight.detach().numpy()).all()
    settings = tmp_path / "tune.toml"
    settings.write_text("epsilon_start = 0.2\nguide_steps = 5\n")  # a config file that names no scenario
    assert main(["train", "--init-from", str(weak), "--config", str(settings), "--out", str(tmp_path / "again"),
                 "--steps", "10", "--no-progress"]) == 0
    text = (tmp_path / "again" / "config.toml").read_text()
    assert 'scenario = "tiny-wall"' in text and "guide_steps = 5" in text


def test_a_member_of_a_shipped_ensemble_starts_a_fine_tune_with_its_own_moves():
    folder = "agents/policies/generalist"
    files = [torch.jit.load(f"{folder}/uav{i}.pt") for i in range(3)]
    env = make_env("plans-cam150")
    try:
        for member in (0, 2):
            networks = init_networks(make_config("c51-duel", "cpu", scenario="plans-cam150",
                                                 init_from=f"{folder}#{member}"), 3)
            moves, theirs = [], []
            for k in range(3):
                observations, _ = env.reset(seed=episode_seed(5, k))
                for uav, name in enumerate(env.agents):
                    frame = observations[name]
                    moves.append(greedy_action(networks[uav], frame))
                    theirs.append(int(files[uav].members._modules[str(member)](torch.from_numpy(frame)[None])[0]))
            assert moves == theirs
    finally:
        env.close()
    with pytest.raises(ValueError, match=r"ensemble of 3 networks.*generalist#0 \.\. .*generalist#2"):
        init_networks(make_config("c51-duel", "cpu", scenario="plans-cam150", init_from=folder), 3)
    with pytest.raises(ValueError, match="has 3 members, 0 .. 2"):
        init_networks(make_config("c51-duel", "cpu", scenario="plans-cam150", init_from=f"{folder}#3"), 3)
    with pytest.raises(ValueError, match="camera"):
        init_networks(make_config("c51-duel", "cpu", scenario="plans", init_from=f"{folder}#0"), 3)


def test_a_distillation_starts_from_a_policy_folders_member(tmp_path):
    from training.distill import Distiller

    source = init_networks(make_config("c51-duel", "cpu", scenario="plans-cam150",
                                       init_from="agents/policies/generalist#1"), 3)
    distiller = Distiller(DistillConfig(scenario="plans-cam150", teacher="street", flight_levels=1,
                                        init_from="agents/policies/generalist#1"), tmp_path / "d",
                          announce=lambda line: None)
    try:
        for learner, network in zip(distiller.learners, source, strict=True):
            for name, value in network.state_dict().items():
                assert torch.equal(learner.online.state_dict()[name], value), name
    finally:
        distiller.env.close()
