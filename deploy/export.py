"""Onboard export: one UAV's greedy policy as a self-contained TorchScript file, frames in, actions out.

The file holds the network's weights and compiled code, and a ``policy.json`` of metadata (algorithm,
scenario, UAV, frame shape, action names, software version); ``torch.jit.load`` runs it with neither the
training code nor this project installed.

``QNetwork`` itself compiles neither by scripting (its torso reads module-level tuples) nor by tracing (it views
frame bytes as int32 words). ``GreedyPolicy`` therefore restates its forward pass in TorchScript: the same
products in the same order, on weights in the layout the network computes them in, so that its Q-values are
bit-identical to the network's (tests/deploy/test_export.py holds it to that, for every head).
"""

from __future__ import annotations

import contextlib
import io
import json
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

from swarm import __version__
from training.checkpoint import atomic_write, load_policy_network, read_learner_file
from training.config import TrainConfig
from training.levels import (
    INPUTS_KEY,
    LEVEL_KEY,
    RULE_KEY,
    check_flight_levels,
    climb_steps,
    policy_takes_last_move,
    run_flight_levels,
)
from training.networks import CHANNELS, FRAME_SHAPE, QNetwork

POLICY_FORMAT = "uav-swarm-policy"
POLICY_VERSION = 1
METADATA_FILE = "policy.json"
"""Name of the metadata inside the TorchScript archive (``torch.jit.load(..., _extra_files=...)``)."""


class GreedyPolicy(nn.Module):
    """uint8 frames (84, 84, 3) -> int64 action of shape (), or (N, 84, 84, 3) -> int64 actions (N,).

    The products of ``QNetwork``'s forward pass, in its order, on weights in the layout it computes them in.
    A network that also takes its UAV's last move (``takes_last``) is flown with ``q_values_after(frames,
    last)``, ``last`` the move of the previous step (int64, () or (N,); ``training.networks.LAST_NONE`` at an
    episode's first step); its ``forward`` and ``q_values``, which have no move to go on, refuse.
    """

    __constants__ = ["distributional", "dueling", "takes_last"]

    def __init__(self, network: QNetwork) -> None:
        super().__init__()
        torso = network.torso
        c1, c2, c3 = CHANNELS
        self.distributional = network.distributional
        self.dueling = network.algo != "dqn"
        self.num_actions = network.num_actions
        self.num_atoms = network.num_atoms
        self.frame_shape = list(FRAME_SHAPE)
        # addmm's beta and alpha, read from an attribute: TorchScript splits an addmm whose scale factors are
        # constants into mm + add, whose rounding differs from the network's.
        self.addmm_scale = 1.0
        self.register_buffer("conv1_weight", torso.conv1_weight.permute(2, 3, 1, 0).reshape(48, c1) * (1.0 / 255.0))
        self.register_buffer("conv2_weight", torso.conv2_weight.permute(2, 3, 1, 0).reshape(16 * c1, c2))
        self.register_buffer("conv3_weight", torso.conv3_weight.permute(2, 3, 1, 0).reshape(25 * c2, c3))
        for name in ("conv1_bias", "conv2_bias", "conv3_bias", "fc1_weight", "fc1_bias", "fc2_weight", "fc2_bias"):
            self.register_buffer(name, getattr(torso, name).detach().clone())
        self.register_buffer("head_weight", network.head_weight.detach().clone())
        self.register_buffer("head_bias", network.head_bias.detach().clone())
        if self.distributional:
            self.register_buffer("support", network.support.clone())
        self.takes_last = network.last_move
        self.register_buffer("last_move_weight", network.last_move_weight.detach().clone() if network.last_move
                             else torch.zeros(0, torso.fc1_weight.shape[0]))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.q_values(frames).argmax(dim=-1)

    @torch.jit.export
    def q_values(self, frames: torch.Tensor) -> torch.Tensor:
        """Q-values (actions,) of one frame, or (N, actions) of N frames."""
        if self.takes_last:
            raise ValueError("this policy also takes its UAV's last move: fly it with q_values_after(frames, last)")
        return self._scores(frames, None)

    @torch.jit.export
    def q_values_after(self, frames: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """Q-values as ``q_values``, of frames whose UAV's move of the previous step was ``last`` (int64, () for
        one frame or (N,); ``num_actions`` where it made none). A frame-only policy ignores ``last``."""
        if not self.takes_last:
            return self._scores(frames, None)
        return self._scores(frames, last)

    def _scores(self, frames: torch.Tensor, last: Optional[torch.Tensor]) -> torch.Tensor:  # noqa: UP045 (TorchScript)
        if frames.dtype != torch.uint8:
            raise ValueError("expected uint8 frames, got another dtype")
        single = frames.dim() == 3
        batch = frames.unsqueeze(0) if single else frames
        if batch.dim() != 4 or batch.shape[1:] != self.frame_shape or batch.shape[0] == 0:
            raise ValueError(f"expected frames of shape (84, 84, 3) or (N, 84, 84, 3), N >= 1, got {frames.shape}")
        extra: Optional[torch.Tensor] = None  # noqa: UP045
        if last is not None:
            moves = last.reshape(-1)
            if moves.dtype != torch.int64 or moves.shape[0] != batch.shape[0]:
                raise ValueError("expected one int64 last move per frame")
            if bool(((moves < 0) | (moves > self.num_actions)).any()):
                raise ValueError("a last move is outside 0 .. num_actions (num_actions: none)")
            extra = self.last_move_weight[moves]
        q = self._head(self._torso(batch, extra))
        return q[0] if single else q

    def _torso(self, frames: torch.Tensor, extra: Optional[torch.Tensor]) -> torch.Tensor:  # noqa: UP045
        n = frames.shape[0]
        # conv1's 4x4 patches in the order of training.networks.pack_frames: (N * 400, 48).
        patches = frames[:, :80, :80].reshape(n, 5, 4, 4, 5, 4, 4, 3).permute(0, 1, 4, 2, 5, 3, 6, 7)
        h = torch.mm(patches.reshape(n * 400, 48).float(), self.conv1_weight).add_(self.conv1_bias).relu_()
        h = torch.mm(h.view(n * 25, -1), self.conv2_weight).add_(self.conv2_bias).relu_().view(n, -1)
        scale = self.addmm_scale
        h = torch.addmm(self.conv3_bias, h, self.conv3_weight, beta=scale, alpha=scale).relu_()
        h = torch.addmm(self.fc1_bias, h, self.fc1_weight.t(), beta=scale, alpha=scale)
        if extra is not None:
            h = h + extra
        h = torch.tanh(h)
        return torch.tanh(torch.addmm(self.fc2_bias, h, self.fc2_weight.t(), beta=scale, alpha=scale))

    def _head(self, features: torch.Tensor) -> torch.Tensor:
        scale = self.addmm_scale
        out = torch.addmm(self.head_bias, features, self.head_weight.t(), beta=scale, alpha=scale)
        if not self.dueling:
            return out
        atoms = self.num_atoms
        value = out[:, :atoms].unsqueeze(1)
        advantage = out[:, atoms:].view(-1, self.num_actions, atoms)
        combined = value + advantage - advantage.mean(dim=1, keepdim=True)
        if not self.distributional:
            return combined.squeeze(-1)
        return (torch.log_softmax(combined, dim=-1).exp() * self.support).sum(dim=-1)


def run_learner(run_dir: Path, config: TrainConfig, record: dict[str, Any], uav: int | None) -> Path:
    """The learner checkpoint of a run (``training.trainer.read_run``'s config and record) that flies ``uav``."""
    learners = record["learners"]
    if config.policy == "sp":
        return Path(run_dir) / learners[0]
    if uav is None:
        raise ValueError(f"{run_dir} has one learner per UAV (ip): choose UAV 0..{len(learners) - 1}")
    if not 0 <= uav < len(learners):
        raise ValueError(f"UAV {uav} is out of range: {run_dir} has learners for UAVs 0..{len(learners) - 1}")
    return Path(run_dir) / learners[uav]


def export_policy(checkpoint: Path, out: Path, *, uav: int | None, action_names: Sequence[str],
                  flight_levels: int = 0) -> dict[str, Any]:
    """Write the greedy policy of a learner checkpoint to ``out`` (TorchScript); returns its metadata.

    ``uav``: the UAV it flies. An independent learner flies its own UAV (its seed is the run seed plus the
    UAV's index), so ``None`` means that one and another index is refused; a shared learner flies any of its
    UAVs, and ``None`` leaves the UAV unnamed. With ``flight_levels`` (a run taught with them), the metadata's
    ``climb_steps`` is its UAV's climb at take-off, which every flier of the file keeps to
    (``training.levels``).
    """
    checkpoint = Path(checkpoint)
    state = read_learner_file(checkpoint)
    config = TrainConfig.from_dict(json.loads(state["config"]))
    network = load_policy_network(checkpoint, config).eval()
    if len(action_names) != network.num_actions:
        raise ValueError(f"{len(action_names)} action names for the {network.num_actions} actions of {checkpoint}")
    info = {
        "format": POLICY_FORMAT,
        "version": POLICY_VERSION,
        "algo": config.algo,
        "policy": config.policy,
        "scenario": config.scenario,
        "uav": _uav_of(state, config, uav, checkpoint),
        "frame_shape": list(FRAME_SHAPE),
        "action_names": list(action_names),
        "software_version": __version__,
        "checkpoint": str(checkpoint),
        "updates": int(state["updates"]),
        INPUTS_KEY: ["frame", "last_move"] if network.last_move else ["frame"],
    }
    if flight_levels:
        if info["uav"] is None:
            raise ValueError(f"{checkpoint}: a policy with flight levels flies one UAV's level, and this one "
                             "names no UAV")
        info[LEVEL_KEY] = climb_steps(flight_levels, info["uav"])
    info[RULE_KEY] = "flight-level" if flight_levels else "none"
    with _quiet_jit():
        scripted = torch.jit.script(GreedyPolicy(network))
        # Saved to memory first: saved to atomic_write's temporary file, the archive would be named after it.
        archive = io.BytesIO()
        torch.jit.save(scripted, archive, _extra_files={METADATA_FILE: json.dumps(info, sort_keys=True)})
    atomic_write(Path(out), lambda temp: temp.write_bytes(archive.getvalue()))
    return info


MANIFEST_FILE = "manifest.json"


def export_run(
    run_dir: Path, out_dir: Path, *, action_names: Sequence[str], evaluation: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Export every policy of a run folder into ``out_dir`` and write its manifest; returns the manifest.

    An ip run gives ``uav<i>.pt`` per UAV, an sp run ``central.pt``: the names ``swarm launch --mode fly
    --policy-dir`` looks for. The manifest names the run, its config, its step count and the files, and holds
    ``evaluation`` (a ``swarm eval`` summary) when given.
    """
    from training.trainer import read_run

    config, record = read_run(run_dir)
    levels = run_flight_levels(run_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    uavs: list[int | None] = [None] if config.policy == "sp" else list(range(len(record["learners"])))
    names = []
    for uav in uavs:
        name = "central.pt" if uav is None else f"uav{uav}.pt"
        export_policy(run_learner(run_dir, config, record, uav), out_dir / name, uav=uav, action_names=action_names,
                      flight_levels=levels)
        names.append(name)
    manifest = {
        "format": POLICY_FORMAT,
        "run": Path(run_dir).name,
        "algo": config.algo,
        "policy": config.policy,
        "scenario": config.scenario,
        "preset": config.preset,
        "seed": config.seed,
        "steps": int(record["step"]),
        "policies": names,
        # The run's config says the steps it was started for; a resumed run trained to another count.
        "config": config.replace(steps=int(record["step"])).to_dict(),
        "software_version": __version__,
    }
    if levels:
        manifest["flight_levels"] = levels
    if evaluation is not None:
        manifest["evaluation"] = evaluation
    write_manifest(out_dir, manifest)
    return manifest


class EnsemblePolicy(nn.Module):
    """Several policies of one UAV flown as one: frames in, actions out, as ``GreedyPolicy``.

    An action's score is the log of the mean, over the members, of the softmax of their Q-values: a distilled
    policy's Q-values are the logits of its move (``training.distill.set_cross_entropy``), so this is the mean
    of the members' probabilities for each move. One member's score ranks the actions as its Q-values do.
    """

    __constants__ = ["takes_last"]

    def __init__(self, members: Sequence[nn.Module], num_actions: int | None = None) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)
        self.size = len(members)
        self.num_actions = int(members[0].num_actions if num_actions is None else num_actions)
        self.takes_last = False

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.q_values(frames).argmax(dim=-1)

    @torch.jit.export
    def q_values(self, frames: torch.Tensor) -> torch.Tensor:
        """Ensemble scores (actions,) of one frame, or (N, actions) of N frames."""
        total = torch.zeros(1)
        for member in self.members:
            total = total + torch.softmax(member.q_values(frames), dim=-1)
        return torch.log(total / self.size)


class LastMoveEnsemblePolicy(EnsemblePolicy):
    """``EnsemblePolicy`` of members of which at least one also takes its UAV's last move: flown, as such a
    ``GreedyPolicy`` is, with ``q_values_after(frames, last)``, every member given the same move (a frame-only
    member ignores it); ``forward`` and ``q_values``, which have no move to go on, refuse."""

    def __init__(self, members: Sequence[nn.Module], num_actions: int | None = None) -> None:
        super().__init__(members, num_actions)
        self.takes_last = True

    @torch.jit.export
    def q_values(self, frames: torch.Tensor) -> torch.Tensor:
        raise ValueError("this policy also takes its UAV's last move: fly it with q_values_after(frames, last)")

    @torch.jit.export
    def q_values_after(self, frames: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """Ensemble scores, as ``EnsemblePolicy.q_values``, of frames whose UAV's move of the previous step was
        ``last`` (int64, () or (N,); ``num_actions`` where it made none)."""
        total = torch.zeros(1)
        for member in self.members:
            total = total + torch.softmax(member.q_values_after(frames, last), dim=-1)
        return torch.log(total / self.size)


def member_policies(source: Path) -> tuple[dict[str, Any], list[torch.jit.ScriptModule]]:
    """Each UAV's compiled greedy policy from a run folder (its latest checkpoint), a run's snapshot folder
    (``learner_<i>.pt``) or a policy folder (``manifest.json``), with what it is (algo, policy, scenario, steps)."""
    source = Path(source)
    if not source.is_dir():
        raise FileNotFoundError(f"{source} is not a run, snapshot or policy folder: it does not exist")
    if (source / MANIFEST_FILE).is_file():
        manifest = json.loads((source / MANIFEST_FILE).read_text())
        about = {"source": str(source), "kind": "policies",
                 **{k: manifest[k] for k in ("algo", "policy", "scenario", "steps", "run")},
                 "flight_levels": check_flight_levels(manifest.get("flight_levels", 0))}
        _check_independent(about)
        with _quiet_jit():
            modules = [torch.jit.load(str(source / name), map_location="cpu") for name in manifest["policies"]]
        about["takes_last"] = any(policy_takes_last_move(read_policy_info(source / name), str(source / name))
                                  for name in manifest["policies"])
        return about, modules
    from training.evaluate import snapshot_files

    snapshots = snapshot_files(source)
    if snapshots:
        files, kind = snapshots, "snapshot"
        config = TrainConfig.from_dict(json.loads(read_learner_file(files[0])["config"]))
        steps = int(source.name) if source.name.isdigit() else None
    else:
        from training.trainer import read_run

        config, record = read_run(source)
        files, kind, steps = [source / name for name in record["learners"]], "run", int(record["step"])
    run = source.parent.parent.name if kind == "snapshot" else source.name
    about = {"source": str(source), "kind": kind, "algo": config.algo, "policy": config.policy,
             "scenario": config.scenario, "steps": steps, "run": run, "flight_levels": run_flight_levels(source)}
    _check_independent(about)
    about["takes_last"] = bool(config.last_move_input)
    with _quiet_jit():
        modules = [torch.jit.script(GreedyPolicy(load_policy_network(path, config).eval())) for path in files]
    return about, modules


def _check_independent(about: dict[str, Any]) -> None:
    if about["policy"] != "ip":
        raise ValueError(f"{about['source']} has one shared policy ({about['policy']}): an ensemble is of "
                         "independent policies, one per UAV")


def export_ensemble(sources: Sequence[Path], out_dir: Path, *, action_names: Sequence[str]) -> dict[str, Any]:
    """Each UAV's policies from several sources (``member_policies``) as one ``EnsemblePolicy`` per UAV in
    ``out_dir``, ``uav<i>.pt``, with a manifest naming the members; returns the manifest.

    The members must agree on the scenario they were trained on (so on the camera), the algorithm and the
    number of UAVs. Each UAV's file holds only that UAV's own policies: the UAVs stay independent.
    """
    if len(sources) < 2:
        raise ValueError("an ensemble needs at least two sources")
    members = [member_policies(source) for source in sources]
    first = members[0][0]
    for about, modules in members:
        for key in ("algo", "policy", "scenario", "flight_levels"):
            if about[key] != first[key]:
                raise ValueError(f"{about['source']} has {key} {about[key]!r}, {first['source']} {first[key]!r}: "
                                 "the members of an ensemble must agree")
        if len(modules) != len(members[0][1]):
            raise ValueError(f"{about['source']} has {len(modules)} UAVs' policies, {first['source']} "
                             f"{len(members[0][1])}")
    takes_last = any(about["takes_last"] for about, _ in members)
    if takes_last:  # every member is then flown with its move: a file written before members took one lacks it
        for about, modules in members:
            if not all(hasattr(module, "q_values_after") for module in modules):
                raise ValueError(f"{about['source']}: its files predate policies that take a last move (no "
                                 "q_values_after), and this ensemble's other members take one: export it again")
    ensemble = LastMoveEnsemblePolicy if takes_last else EnsemblePolicy
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for uav in range(len(members[0][1])):
        info = {
            "format": POLICY_FORMAT,
            "version": POLICY_VERSION,
            "algo": first["algo"],
            "policy": "ip",
            "scenario": first["scenario"],
            "uav": uav,
            "frame_shape": list(FRAME_SHAPE),
            "action_names": list(action_names),
            "software_version": __version__,
            "ensemble": [about["source"] for about, _ in members],
        }
        if takes_last:
            info[INPUTS_KEY] = ["frame", "last_move"]
        if first["flight_levels"]:
            info[LEVEL_KEY] = climb_steps(first["flight_levels"], uav)
        info[RULE_KEY] = "flight-level" if first["flight_levels"] else "none"
        with _quiet_jit():
            scripted = torch.jit.script(ensemble([modules[uav] for _, modules in members], len(action_names)))
            archive = io.BytesIO()
            torch.jit.save(scripted, archive, _extra_files={METADATA_FILE: json.dumps(info, sort_keys=True)})
        name, data = f"uav{uav}.pt", archive.getvalue()
        atomic_write(out_dir / name, lambda temp, data=data: temp.write_bytes(data))
        names.append(name)
    manifest = {
        "format": POLICY_FORMAT,
        "run": "ensemble of " + ", ".join(about["run"] for about, _ in members),
        "algo": first["algo"],
        "policy": "ip",
        "scenario": first["scenario"],
        "steps": sum(int(about["steps"] or 0) for about, _ in members),
        "ensemble": [about for about, _ in members],
        "policies": names,
        "software_version": __version__,
    }
    if first["flight_levels"]:
        manifest["flight_levels"] = first["flight_levels"]
    write_manifest(out_dir, manifest)
    return manifest


def write_manifest(out_dir: Path, manifest: dict[str, Any]) -> None:
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    atomic_write(Path(out_dir) / MANIFEST_FILE, lambda temp: temp.write_text(text))


def read_policy_info(path: Path) -> dict[str, Any]:
    """The metadata of an exported policy, or a clear error if ``path`` is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy {path} does not exist")
    extra = {METADATA_FILE: ""}
    try:
        with _quiet_jit():
            torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except RuntimeError as exc:
        raise ValueError(f"{path} is not an exported policy (TorchScript): {exc}") from exc
    try:
        info = json.loads(extra[METADATA_FILE])
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} has no readable {METADATA_FILE}: not written by swarm export") from exc
    if not isinstance(info, dict) or info.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is a TorchScript file, but not a policy written by swarm export")
    return info


def _uav_of(state: dict[str, Any], config: TrainConfig, uav: int | None, checkpoint: Path) -> int | None:
    if config.policy == "sp":
        uavs = len(json.loads(state["streams"]))
        if uav is not None and not 0 <= uav < uavs:
            raise ValueError(f"UAV {uav} is out of range: the shared learner of {checkpoint} flies UAVs 0..{uavs - 1}")
        return uav
    own = int(state["seed"]) - config.seed
    if uav is not None and uav != own:
        raise ValueError(f"{checkpoint} is the independent learner of UAV {own}, not of UAV {uav}")
    return own


@contextlib.contextmanager
def _quiet_jit() -> Iterator[None]:
    """Silence torch.jit's notices that it is deprecated: its archive is still what onboard runtimes load."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit\.")
        yield
