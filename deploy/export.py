"""Onboard export: one UAV's greedy policy as a self-contained TorchScript file, frames in, actions out.

The file holds the network's weights and compiled code, and a ``policy.json`` of metadata (algorithm,
scenario, UAV, frame shape, action names, software version); ``torch.jit.load`` runs it with neither the
training code nor this project installed.

``QNetwork`` cannot be scripted or traced whole: its torso reads module-level tuples, and it views frame bytes
as int32 words, which TorchScript reads as a view to a shape. Its packed-frame path has neither, so the
network's own ``q_values`` is traced on packed frames, and a scripted wrapper checks the input, packs the
frames as ``training.networks.pack_frames`` does and takes the argmax. The ops are the network's, in its
order, so the Q-values are bit-identical to the checkpoint's network.
"""

from __future__ import annotations

import contextlib
import io
import json
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from swarm import __version__
from training.checkpoint import atomic_write, load_policy_network, read_learner_file
from training.config import TrainConfig
from training.networks import FRAME_SHAPE, pack_frames

POLICY_FORMAT = "uav-swarm-policy"
POLICY_VERSION = 1
METADATA_FILE = "policy.json"
"""Name of the metadata inside the TorchScript archive (``torch.jit.load(..., _extra_files=...)``)."""


class GreedyPolicy(nn.Module):
    """uint8 frames (84, 84, 3) -> int64 action of shape (), or (N, 84, 84, 3) -> int64 actions (N,)."""

    def __init__(self, network: torch.jit.ScriptModule) -> None:
        super().__init__()
        self.network = network
        self.frame_shape = list(FRAME_SHAPE)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.q_values(frames).argmax(dim=-1)

    @torch.jit.export
    def q_values(self, frames: torch.Tensor) -> torch.Tensor:
        """Q-values (actions,) of one frame, or (N, actions) of N frames."""
        if frames.dtype != torch.uint8:
            raise ValueError("expected uint8 frames, got another dtype")
        single = frames.dim() == 3
        batch = frames.unsqueeze(0) if single else frames
        if batch.dim() != 4 or batch.shape[1:] != self.frame_shape or batch.shape[0] == 0:
            raise ValueError(f"expected frames of shape (84, 84, 3) or (N, 84, 84, 3), N >= 1, got {frames.shape}")
        q = self.network.q_values(_pack(batch))
        return q[0] if single else q


def _pack(frames: torch.Tensor) -> torch.Tensor:
    """(N, 84, 84, 3) -> (N, 21168) in the layout of ``pack_frames``: conv1's patches, then the unused border."""
    n = frames.shape[0]
    core = frames[:, :80, :80].reshape(n, 5, 4, 4, 5, 4, 4, 3).permute(0, 1, 4, 2, 5, 3, 6, 7).reshape(n, -1)
    return torch.cat([core, frames[:, 80:].reshape(n, -1), frames[:, :80, 80:].reshape(n, -1)], dim=1)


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


def export_policy(checkpoint: Path, out: Path, *, uav: int | None, action_names: Sequence[str]) -> dict[str, Any]:
    """Write the greedy policy of a learner checkpoint to ``out`` (TorchScript); returns its metadata.

    ``uav``: the UAV it flies. An independent learner flies its own UAV (its seed is the run seed plus the
    UAV's index), so ``None`` means that one and another index is refused; a shared learner flies any of its
    UAVs, and ``None`` leaves the UAV unnamed.
    """
    checkpoint = Path(checkpoint)
    state = read_learner_file(checkpoint)
    config = TrainConfig.from_dict(json.loads(state["config"]))
    network = load_policy_network(checkpoint, config).eval()
    if len(action_names) != network.num_actions:
        raise ValueError(f"{len(action_names)} action names given, the network of {checkpoint} has {network.num_actions}")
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
    }
    example = torch.from_numpy(pack_frames(np.zeros((2, *FRAME_SHAPE), np.uint8)))
    with _quiet_jit():
        traced = torch.jit.trace_module(network, {"q_values": example})
        scripted = torch.jit.script(GreedyPolicy(traced))
        # Saved to memory first: saved to atomic_write's temporary file, the archive would be named after it.
        archive = io.BytesIO()
        torch.jit.save(scripted, archive, _extra_files={METADATA_FILE: json.dumps(info, sort_keys=True)})
    atomic_write(Path(out), lambda temp: temp.write_bytes(archive.getvalue()))
    return info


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
    """Silence torch.jit's deprecation notices, and the tracer's notes that the network's input checks are fixed."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit\.")
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        yield
