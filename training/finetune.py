"""Where a fine-tuning run starts: the networks of ``TrainConfig.init_from``, one per learner.

A source is a run folder (its latest checkpoint: a ``swarm train`` or a ``swarm distill`` run), a run's
snapshot folder (``RUN/snapshots/<step>/learner_<i>.pt``) or a policy folder of single networks (what ``swarm
export --all`` writes: the TorchScript files hold the weights in the layout the network computes them in,
turned back here). A policy folder of ensembles starts from one member of each: ``FOLDER#K`` takes member K
of every UAV's ensemble (``agents/policies/generalist#0``). Each is checked before any weight is used: the
algorithm and the C51 support, the number of networks against the run's learners, and the camera of the
scenario the networks learnt with against the run's (a network taught on a 150-degree camera sees unlike
frames through a 90-degree one); every refusal is one line.

The learner then flies and learns from these weights (``Learner.start_from``); the options that follow the
starting network (``prior_weight``, ``guide_steps``, ``refit_steps``) keep a frozen copy of it.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from training.checkpoint import read_learner_file
from training.config import TrainConfig
from training.networks import CHANNELS, QNetwork, load_weights

SUPPORT_FIELDS = ("algo", "num_atoms", "v_min", "v_max")
"""What a starting network must share with the run it starts (its head's shape and support)."""


_LAST_MOVE_SOURCE = ("init_from = {source!r}: its networks also take their UAV's last move; give --last-move "
                     "(last_move_input = true) to start from them")


def init_networks(config: TrainConfig, num_learners: int) -> list[QNetwork]:
    """The starting network of each of the run's ``num_learners`` learners, from ``config.init_from``."""
    source, member = split_member(config.init_from)
    if member is not None and not (source / "manifest.json").is_file():
        raise ValueError(f"init_from = {config.init_from!r}: '#K' picks an ensemble member of a policy folder, "
                         f"and {source} holds no manifest.json")
    if not source.is_dir():
        raise FileNotFoundError(f"init_from = {config.init_from!r} does not exist: give a run folder, a snapshot "
                                "folder or a policy folder")
    if (source / "manifest.json").is_file():
        networks, scenario = _policy_folder(source, config, member)
    else:
        if (source / "checkpoint.json").is_file():
            from training.trainer import read_run

            run_config, record = read_run(source)
            files, saved = [source / name for name in record["learners"]], run_config.to_dict()
        else:
            files = sorted(source.glob("learner_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
            if not files:
                raise ValueError(f"init_from = {config.init_from!r} is neither a run folder (checkpoint.json), a "
                                 "snapshot folder (learner_<i>.pt) nor a policy folder (manifest.json)")
            saved = json.loads(read_learner_file(files[0])["config"])
        if saved.get("last_move_input") and not config.last_move_input:
            raise ValueError(_LAST_MOVE_SOURCE.format(source=config.init_from))
        for name in SUPPORT_FIELDS:
            if saved[name] != getattr(config, name):
                raise ValueError(f"init_from = {config.init_from!r} has {name} = {saved[name]!r}, this run "
                                 f"{getattr(config, name)!r}: its networks do not fit this run's learners")
        networks, scenario = _learner_files(files, config), str(saved["scenario"])
    if len(networks) != num_learners:
        raise ValueError(f"init_from = {config.init_from!r} holds {len(networks)} network(s), this run has "
                         f"{num_learners} learner(s) ({config.policy} on scenario {config.scenario!r})")
    _check_camera(config, scenario)
    return networks


def split_member(init_from: str) -> tuple[Path, int | None]:
    """``FOLDER#K`` as (FOLDER, K); any other source as (it, None)."""
    head, sep, tail = str(init_from).rpartition("#")
    if sep and tail.isdigit() and head:
        return Path(head), int(tail)
    return Path(init_from), None


def _check_camera(config: TrainConfig, scenario: str) -> None:
    from world import load_scenario
    from world.config import camera_mismatch

    mismatch = camera_mismatch(scenario, load_scenario(config.scenario))
    if mismatch:
        raise ValueError(f"init_from = {config.init_from!r}: {mismatch}")


def _learner_files(files: list[Path], config: TrainConfig) -> list[QNetwork]:
    networks = []
    for path in files:
        state = read_learner_file(path)
        network = _network(config)
        try:
            load_weights(network, state["online"])
        except RuntimeError as exc:
            raise ValueError(f"init_from: {path} does not fit a {config.algo} network: {exc}") from None
        networks.append(network)
    return networks


def _policy_folder(folder: Path, config: TrainConfig, member: int | None) -> tuple[list[QNetwork], str]:
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
        names, scenario = list(manifest["policies"]), str(manifest["scenario"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"init_from: {folder}/manifest.json is not a policy manifest: {exc}") from None
    networks = []
    for name in names:
        path = folder / name
        if not path.is_file():
            raise FileNotFoundError(f"init_from: {folder} lacks {name}, which its manifest names")
        extra = {"policy.json": ""}
        scripted = torch.jit.load(str(path), _extra_files=extra)
        info = json.loads(extra["policy.json"] or "{}")
        if "last_move" in info.get("inputs", ()) and not config.last_move_input:
            raise ValueError(_LAST_MOVE_SOURCE.format(source=config.init_from))
        members = info.get("ensemble") or []
        buffers = scripted.state_dict()
        if members and member is None:
            raise ValueError(f"init_from: {path} is an ensemble of {len(members)} networks, one network cannot "
                             f"start from it: give one of its members, {folder}#0 .. {folder}#{len(members) - 1}")
        if member is not None:
            if not members:
                raise ValueError(f"init_from = {config.init_from!r}: {path} is one network, not an ensemble: "
                                 f"give {folder} without '#{member}'")
            if member >= len(members):
                raise ValueError(f"init_from = {config.init_from!r}: {path} has {len(members)} members, "
                                 f"0 .. {len(members) - 1}")
            prefix = f"members.{member}."
            buffers = {k[len(prefix):]: v for k, v in buffers.items() if k.startswith(prefix)}
        if info.get("algo") != config.algo:
            raise ValueError(f"init_from = {config.init_from!r} has algo = {info.get('algo')!r}, this run "
                             f"{config.algo!r}: its networks do not fit this run's learners")
        networks.append(_from_exported(buffers, config, path))
    return networks, scenario


def _from_exported(buffers: dict[str, torch.Tensor], config: TrainConfig, path: Path) -> QNetwork:
    """A ``QNetwork`` from an exported policy's buffers (``deploy.export.GreedyPolicy``'s layout turned back)."""
    c1, c2, c3 = CHANNELS
    try:
        state = {
            "torso.conv1_weight": (buffers["conv1_weight"] * 255.0).reshape(4, 4, 3, c1).permute(3, 2, 0, 1),
            "torso.conv2_weight": buffers["conv2_weight"].reshape(4, 4, c1, c2).permute(3, 2, 0, 1),
            "torso.conv3_weight": buffers["conv3_weight"].reshape(5, 5, c2, c3).permute(3, 2, 0, 1),
            **{f"torso.{name}": buffers[name] for name in ("conv1_bias", "conv2_bias", "conv3_bias", "fc1_weight",
                                                           "fc1_bias", "fc2_weight", "fc2_bias")},
            "head_weight": buffers["head_weight"],
            "head_bias": buffers["head_bias"],
        }
        network = _network(config)
        if network.distributional:
            state["support"] = buffers["support"]
        if buffers.get("last_move_weight", torch.zeros(0)).numel():  # a frame-only file holds it empty
            state["last_move_weight"] = buffers["last_move_weight"]
        load_weights(network, {k: v.contiguous().clone() for k, v in state.items()})
    except (KeyError, RuntimeError) as exc:
        raise ValueError(f"init_from: {path} does not fit a {config.algo} network: {exc}") from None
    return network


def _network(config: TrainConfig) -> QNetwork:
    return QNetwork(config.algo, num_atoms=config.num_atoms, v_min=config.v_min, v_max=config.v_max,
                    last_move=config.last_move_input)


def start_learners(learners: list, config: TrainConfig, first_uav: int = 0) -> None:
    """Start each of a new run's learners from its network of ``config.init_from`` (nothing where it is empty).

    In-process, ``learners`` are all of the run's, in UAV order; an agent process holds one, the learner of UAV
    ``first_uav`` (IP) or the shared one (SP), and ``num_learners`` is the run's (its scenario's UAVs for IP).
    """
    if not config.init_from:
        return
    from world import load_scenario

    total = load_scenario(config.scenario).n_uavs if config.policy == "ip" else 1
    networks = init_networks(config, total)
    for offset, learner in enumerate(learners):
        learner.start_from(networks[first_uav + offset])


def source_scenario(source: Path) -> str:
    """The scenario a starting network's source learnt on (the default scenario of a run started from it)."""
    source, _ = split_member(str(source))
    if not source.is_dir():
        raise FileNotFoundError(f"init_from = {str(source)!r} does not exist: give a run folder, a snapshot "
                                "folder or a policy folder")
    try:
        if (source / "manifest.json").is_file():
            return str(json.loads((source / "manifest.json").read_text())["scenario"])
        if (source / "checkpoint.json").is_file():
            from training.trainer import read_run

            return read_run(source)[0].scenario
        files = sorted(source.glob("learner_*.pt"))
        if files:
            return str(json.loads(read_learner_file(files[0])["config"])["scenario"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"init_from = {str(source)!r} names no scenario: {exc}") from None
    raise ValueError(f"init_from = {str(source)!r} is neither a run folder (checkpoint.json), a snapshot folder "
                     "(learner_<i>.pt) nor a policy folder (manifest.json)")


def source_takes_last_move(source: Path) -> bool:
    """Whether a starting network's source also takes its UAV's last move (a run started from it then does too)."""
    source, _ = split_member(str(source))
    if (source / "manifest.json").is_file():
        names = json.loads((source / "manifest.json").read_text()).get("policies") or []
        if not names or not (source / names[0]).is_file():
            return False
        extra = {"policy.json": ""}
        torch.jit.load(str(source / names[0]), _extra_files=extra)
        return "last_move" in json.loads(extra["policy.json"] or "{}").get("inputs", [])
    if (source / "checkpoint.json").is_file():
        from training.trainer import read_run

        return read_run(source)[0].last_move_input
    files = sorted(source.glob("learner_*.pt"))
    return bool(files) and bool(json.loads(read_learner_file(files[0])["config"]).get("last_move_input"))
