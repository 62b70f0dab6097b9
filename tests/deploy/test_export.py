"""`swarm export`: the TorchScript policy acts exactly as the checkpoint's network, loads without the training
code, carries its metadata, and bad sources give clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.agent import load_greedy_policy
from deploy.export import export_policy, read_policy_info, run_learner
from swarm import __version__
from swarm.cli import main
from training.checkpoint import load_policy_network, read_learner_file, save_learner
from training.config import TrainConfig, make_config
from training.learner import Learner
from training.networks import QNetwork
from world import ACTION_NAMES, make_env

pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")

SMALL = {"buffer_size": 64, "batch_size": 8, "learning_starts": 4, "train_every": 2}
"""A learner that makes a few updates within the run's 12 steps, so the exported weights are trained ones."""


@pytest.fixture(scope="module")
def ip_run(tmp_path_factory) -> Path:
    """A 12-step C51-Duel run on s1 with one learner per UAV, trained through the CLI."""
    root = tmp_path_factory.mktemp("export")
    settings = root / "small.toml"
    settings.write_text("".join(f"{key} = {value}\n" for key, value in SMALL.items()))
    argv = ["train", "--scenario", "s1", "--steps", "12", "--log-every", "12", "--no-progress"]
    assert main([*argv, "--config", str(settings), "--out", str(root / "ip")]) == 0
    return root / "ip"


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    """Camera frames of s1's three UAVs over a few random steps, then random frames."""
    env = make_env("s1")
    rng = np.random.default_rng(0)
    observations, _ = env.reset(seed=0)
    seen = list(observations.values())
    for _ in range(4):
        observations, *_ = env.step({agent: int(rng.integers(len(ACTION_NAMES))) for agent in env.agents})
        seen.extend(observations.values())
    env.close()
    return np.concatenate([np.stack(seen), rng.integers(0, 256, (6, 84, 84, 3), dtype=np.uint8)])


def network_of(checkpoint: Path) -> QNetwork:
    config = TrainConfig.from_dict(json.loads(read_learner_file(checkpoint)["config"]))
    return load_policy_network(checkpoint, config).eval()


def learner_file(run: Path, uav: int) -> Path:
    return run / json.loads((run / "checkpoint.json").read_text())["learners"][uav]


def assert_same_policy(policy: torch.jit.ScriptModule, network: QNetwork, frames: np.ndarray) -> None:
    batch = torch.from_numpy(frames)
    expected = network.q_values(batch)
    # Bit-identical Q-values, so identical argmax; TorchScript optimises a method after its first calls, per grad mode.
    for grad in (True, False):
        with torch.set_grad_enabled(grad):
            for _ in range(3):
                assert torch.equal(policy.q_values(batch), expected)
    actions = policy(batch)
    assert actions.dtype == torch.int64 and torch.equal(actions, expected.argmax(dim=1))
    for frame, action in zip(batch, actions, strict=True):
        single = policy(frame)
        assert single.shape == () and single.item() == action.item()


def test_each_uav_of_an_ip_run_exports_its_own_learners_actions(ip_run, frames, tmp_path, capsys):
    networks = [network_of(learner_file(ip_run, uav)) for uav in range(3)]
    batch = torch.from_numpy(frames)
    assert not torch.equal(networks[0].q_values(batch), networks[2].q_values(batch))  # each UAV its own learner
    for uav in (0, 2):
        out = tmp_path / f"uav{uav}.pt"
        assert main(["export", str(ip_run), "--uav", str(uav), "--out", str(out)]) == 0
        printed = json.loads(capsys.readouterr().out)
        assert printed == read_policy_info(out)
        assert printed["uav"] == uav and printed["algo"] == "c51-duel" and printed["updates"] > 0
        assert_same_policy(torch.jit.load(str(out)), networks[uav], frames)
    # A view that is not contiguous (channels moved last) gives the same actions as the contiguous frames.
    channels_first = batch.permute(0, 3, 1, 2).contiguous()
    policy = torch.jit.load(str(tmp_path / "uav2.pt"))
    assert torch.equal(policy(channels_first.permute(0, 2, 3, 1)), policy(batch))


def test_the_agent_flies_the_export_as_it_flies_the_checkpoint(ip_run, frames, tmp_path):
    checkpoint, out = learner_file(ip_run, 1), tmp_path / "policy.pt"
    assert main(["export", str(checkpoint), "--out", str(out)]) == 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        from_checkpoint = load_greedy_policy(checkpoint)
    assert not [w for w in caught if "torch.jit" in str(w.message)], "a learner checkpoint went through torch.jit"
    from_export = load_greedy_policy(out)
    assert [from_export(f) for f in frames] == [from_checkpoint(f) for f in frames]
    assert read_policy_info(out)["uav"] == 1  # a learner file knows its UAV from its seed


@pytest.mark.parametrize("algo", ["dqn", "duel"])
def test_a_shared_learner_checkpoint_exports_for_any_of_its_uavs(algo, frames, tmp_path, capsys):
    config = make_config(algo, scenario="s1", policy="sp", seed=5, **SMALL)
    learner = Learner(config, 5, num_streams=3)
    checkpoint = tmp_path / "learner.pt"
    save_learner(learner, checkpoint, run_dir=tmp_path, frames_dir=Path("replay"), segments=[])
    out = tmp_path / "policy.pt"
    info = export_policy(checkpoint, out, uav=None, action_names=ACTION_NAMES)
    assert info["policy"] == "sp" and info["uav"] is None
    assert_same_policy(torch.jit.load(str(out)), network_of(checkpoint), frames)
    assert main(["export", str(checkpoint), "--uav", "2", "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["uav"] == 2
    assert main(["export", str(checkpoint), "--uav", "3", "--out", str(out)]) == 2
    assert "UAV 3 is out of range: the shared learner" in capsys.readouterr().err
    # A shared run folder has its one learner whatever the UAV.
    assert run_learner(tmp_path, config, {"learners": ["learner.pt"]}, 2) == checkpoint


def test_metadata_is_stored_in_the_file_and_shown_by_info(ip_run, tmp_path, capsys):
    out = tmp_path / "policy.pt"
    assert main(["export", str(ip_run), "--uav", "0", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["export", str(out), "--info"]) == 0
    info = json.loads(capsys.readouterr().out)
    expected = {
        "format": "uav-swarm-policy",
        "algo": "c51-duel",
        "policy": "ip",
        "scenario": "s1",
        "uav": 0,
        "frame_shape": [84, 84, 3],
        "action_names": list(ACTION_NAMES),
        "software_version": __version__,
        "rule": "none",
    }
    assert {key: info[key] for key in expected} == expected


def test_a_policy_file_says_which_rule_it_needs_and_a_rule_it_lacks_is_a_one_line_error(ip_run, frames, tmp_path):
    from agents.agent import load_greedy_policy

    out = tmp_path / "policy.pt"
    assert main(["export", str(ip_run), "--uav", "0", "--out", str(out)]) == 0
    extra = {"policy.json": ""}
    scripted = torch.jit.load(str(out), _extra_files=extra)
    info = json.loads(extra["policy.json"])
    assert info["rule"] == "none" and "climb_steps" not in info
    expected = network_of(learner_file(ip_run, 0)).q_values(torch.from_numpy(frames)).argmax(dim=1).tolist()
    assert [load_greedy_policy(out)(frame) for frame in frames] == expected  # no rule: the network's move
    for changes, message in (
        ({"rule": "formation"}, "needs the rule 'formation', which this flier does not know"),
        ({"rule": "flight-level"}, "needs the rule 'flight-level' but does not carry its climb"),
        ({"rule": "none", "climb_steps": 2}, "rule 'none' with climb_steps = 2"),
        ({"rule": "flight-level", "climb_steps": -1}, "climb_steps = -1 is not a number of steps"),
    ):
        bad = tmp_path / "bad.pt"
        torch.jit.save(scripted, str(bad), _extra_files={"policy.json": json.dumps(info | changes)})
        with pytest.raises(ValueError) as caught:
            load_greedy_policy(bad)
        assert message in str(caught.value) and "\n" not in str(caught.value), caught.value
    levelled = tmp_path / "levelled.pt"
    torch.jit.save(scripted, str(levelled), _extra_files={"policy.json": json.dumps(
        info | {"rule": "flight-level", "climb_steps": 2})})
    act = load_greedy_policy(levelled)
    assert [act(frames[0], step=k) for k in (0, 1)] == [ACTION_NAMES.index("up")] * 2


def test_the_export_loads_and_flies_without_the_training_code(ip_run, frames, tmp_path):
    out, frames_file = tmp_path / "policy.pt", tmp_path / "frames.npy"
    assert main(["export", str(ip_run), "--uav", "1", "--out", str(out)]) == 0
    np.save(frames_file, frames)
    expected = network_of(learner_file(ip_run, 1)).q_values(torch.from_numpy(frames)).argmax(dim=1).tolist()
    code = """
import json, sys
project = ("training", "world", "pybullet", "deploy", "swarm", "agents")
for name in project:
    sys.modules[name] = None  # importing any of them, or anything under them, now fails
import numpy as np, torch
frames = np.load(sys.argv[2])
bare = torch.jit.load(sys.argv[1])(torch.from_numpy(frames)).tolist()
del sys.modules["agents"]  # the agent's fly path, training still out of reach
from agents.agent import load_greedy_policy
act = load_greedy_policy(sys.argv[1])
agent = [act(frame) for frame in frames]
for name in ("deploy", "swarm", "training"):
    del sys.modules[name]
import deploy.export  # the exporter itself imports no world and no pybullet
print(json.dumps([bare, agent]))
"""
    result = subprocess.run([sys.executable, "-c", code, str(out), str(frames_file)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout) == [expected, expected]


def test_the_export_refuses_frames_it_cannot_read(ip_run, tmp_path):
    out = tmp_path / "policy.pt"
    assert main(["export", str(ip_run), "--uav", "0", "--out", str(out)]) == 0
    policy = torch.jit.load(str(out))
    for bad, message in [
        (torch.zeros(84, 84, 3), "expected uint8 frames"),
        (torch.zeros(2, 84, 80, 3, dtype=torch.uint8), r"expected frames of shape .* got \[2, 84, 80, 3\]"),
        (torch.zeros(0, 84, 84, 3, dtype=torch.uint8), "N >= 1"),
        (torch.zeros(84, 3, dtype=torch.uint8), "expected frames of shape"),
    ]:
        with pytest.raises(torch.jit.Error, match=message):
            policy(bad)


def test_bad_sources_give_clear_errors(ip_run, tmp_path, capsys):
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(learner_file(ip_run, 0).read_bytes()[:100_000])
    (tmp_path / "empty").mkdir()
    out = ["--out", str(tmp_path / "policy.pt")]
    cases = [
        (["export", str(tmp_path / "missing"), *out], "does not exist: give a run folder or a learner checkpoint"),
        (["export", str(tmp_path / "empty"), *out], "is not a run folder"),
        (["export", str(ip_run), "--uav", "3", *out], "UAV 3 is out of range"),
        (["export", str(ip_run), *out], "one learner per UAV (ip): choose UAV 0..2"),
        (["export", str(learner_file(ip_run, 1)), "--uav", "0", *out], "independent learner of UAV 1, not of UAV 0"),
        (["export", str(truncated), *out], "is truncated or corrupt"),
        (["export", str(ip_run), "--uav", "0"], "--out FILE is required"),
        (["export", str(learner_file(ip_run, 0)), "--info"], "is not an exported policy"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert not (tmp_path / "policy.pt").exists()


def test_all_exports_every_uav_with_a_manifest_the_launcher_can_fly(ip_run, frames, tmp_path, capsys):
    out = tmp_path / "policies"
    assert main(["export", str(ip_run), "--all", str(out), "--eval", "1"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == manifest
    assert manifest["policies"] == ["uav0.pt", "uav1.pt", "uav2.pt"]
    described = (manifest["algo"], manifest["policy"], manifest["scenario"], manifest["steps"])
    assert described == ("c51-duel", "ip", "s1", 12)
    assert manifest["evaluation"]["episodes"] == 1 and 0.0 <= manifest["evaluation"]["success_rate"] <= 1.0
    for uav in range(3):
        policy = torch.jit.load(str(out / f"uav{uav}.pt"))
        assert read_policy_info(out / f"uav{uav}.pt")["uav"] == uav
        assert_same_policy(policy, network_of(learner_file(ip_run, uav)), frames)


def test_all_refuses_what_it_cannot_do(ip_run, tmp_path, capsys):
    assert main(["export", str(ip_run), "--all", str(tmp_path / "a"), "--out", str(tmp_path / "x.pt")]) == 2
    assert "takes no --out" in capsys.readouterr().err
    assert main(["export", str(learner_file(ip_run, 0)), "--all", str(tmp_path / "b")]) == 2
    assert "needs a run folder" in capsys.readouterr().err
    assert main(["export", str(ip_run), "--out", str(tmp_path / "y.pt"), "--uav", "0", "--eval", "3"]) == 2
    assert "--eval goes with --all" in capsys.readouterr().err


def test_all_keeps_an_evaluation_per_city_condition_in_the_manifest(ip_run, tmp_path, capsys):
    out = tmp_path / "pooled"
    argv = ["export", str(ip_run), "--all", str(out), "--eval", "1", "--eval-city-seeds", "0-3",
            "--eval-city-seeds", "1000", "--eval-max-steps", "40"]
    assert main(argv) == 0
    evaluation = json.loads((out / "manifest.json").read_text())["evaluation"]
    assert evaluation["overrides"] == {"max_steps": 40}
    assert [c["condition"] for c in evaluation["conditions"]] == ["city_seeds=0-3", "city_seeds=1000"]
    assert evaluation["episodes"] == 2 and set(evaluation["cities"]) <= {"0", "1", "2", "3", "1000"}
    assert "1000" in evaluation["cities"]
    capsys.readouterr()
    assert main(["export", str(ip_run), "--all", str(tmp_path / "x"), "--eval-city-seeds", "0-3"]) == 2
    assert "--eval-city-seeds and --eval-max-steps go with --eval N" in capsys.readouterr().err


def test_several_sources_export_as_one_ensemble_per_uav_that_means_their_move_probabilities(
        ip_run, frames, tmp_path, capsys):
    from agents.policies import HERE

    shipped = HERE / "s1"
    out = tmp_path / "ensemble"
    assert main(["export", str(ip_run), str(shipped), "--all", str(out), "--eval", "1"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == manifest
    assert (manifest["algo"], manifest["policy"], manifest["scenario"]) == ("c51-duel", "ip", "s1")
    assert [(m["kind"], m["run"]) for m in manifest["ensemble"]] == [("run", "ip"), ("policies", "s1-c51-duel-ip")]
    assert manifest["steps"] == 12 + json.loads((shipped / "manifest.json").read_text())["steps"]
    assert manifest["evaluation"]["episodes"] == 1 and manifest["evaluation"]["source"] == str(out)
    batch = torch.from_numpy(frames)
    for uav in range(3):
        ensemble = torch.jit.load(str(out / f"uav{uav}.pt"))
        assert read_policy_info(out / f"uav{uav}.pt")["ensemble"] == [str(ip_run), str(shipped)]
        own = network_of(learner_file(ip_run, uav)).q_values(batch)
        theirs = torch.jit.load(str(shipped / f"uav{uav}.pt")).q_values(batch)
        mean = (torch.softmax(own, dim=1) + torch.softmax(theirs, dim=1)) / 2
        assert torch.allclose(ensemble.q_values(batch), mean.log(), atol=1e-6)
        assert torch.equal(ensemble(batch), mean.argmax(dim=1))
        act = load_greedy_policy(out / f"uav{uav}.pt")  # as an agent process flies it
        assert [act(frame) for frame in frames[:4]] == mean.argmax(dim=1)[:4].tolist()
    # A run with itself is the run: the mean of one distribution ranks the actions as its Q-values do.
    twice = tmp_path / "twice"
    assert main(["export", str(ip_run), str(ip_run), "--all", str(twice)]) == 0
    capsys.readouterr()
    for uav in range(3):
        expected = network_of(learner_file(ip_run, uav)).q_values(batch).argmax(dim=1)
        assert torch.equal(torch.jit.load(str(twice / f"uav{uav}.pt"))(batch), expected)


def test_an_ensemble_of_sources_that_disagree_is_refused(ip_run, tmp_path, capsys):
    from agents.policies import HERE

    assert main(["export", str(ip_run), str(HERE / "generalist"), "--all", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "has scenario 's1-wide-fresh-cam150'" in err and "must agree" in err and err.count("\n") == 1
    assert main(["export", str(ip_run), str(HERE / "s1"), "--out", str(tmp_path / "x.pt")]) == 2
    assert "2 sources make an ensemble, which goes with --all DIR" in capsys.readouterr().err
    assert main(["export", str(ip_run), str(tmp_path / "missing"), "--all", str(tmp_path / "b")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    shared = tmp_path / "shared"  # a policy folder of one shared policy (sp): no UAV of its own to ensemble
    shared.mkdir()
    manifest = json.loads((HERE / "s1" / "manifest.json").read_text())
    (shared / "manifest.json").write_text(json.dumps({**manifest, "policy": "sp", "policies": ["central.pt"]}))
    assert main(["export", str(HERE / "s1"), str(shared), "--all", str(tmp_path / "c")]) == 2
    assert "has one shared policy (sp): an ensemble is of independent policies" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in ("a", "b", "c"))
