"""Learner checkpoints: atomic files, replay frames saved incrementally, clear errors on bad files.

A learner checkpoint is one torch file (networks, optimiser, generators, replay bookkeeping) plus the
replay's frames in compressed segment files, each holding the frames written between two checkpoints.
A full replay is about 1 GB of frames per learner; writing only the new segment keeps a checkpoint to the
frames of one log interval (frames of the city compress about 50x). A segment is deleted once the ring has
overwritten all of its frames and no checkpoint lists it.
"""

from __future__ import annotations

import json
import os
import uuid
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from training.config import TrainConfig
from training.learner import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, Learner
from training.networks import QNetwork


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(temp)`` on a temporary file next to ``path``, then rename it over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # Created with open() rather than mkstemp so that the file gets the usual permissions (umask), not 0600.
    temp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")
    temp.open("xb").close()
    try:
        write(temp)
        with open(temp, "rb+") as stream:
            os.fsync(stream.fileno())
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise


def save_learner(learner: Learner, path: Path, *, run_dir: Path, frames_dir: Path, segments: list[list]) -> list[list]:
    """Write ``learner`` to ``path`` and its new replay frames to a segment in ``run_dir / frames_dir``.

    ``segments`` lists the [first serial, end serial, file relative to run_dir] saved by earlier
    checkpoints of this learner; returns the list this checkpoint refers to (segments the ring has fully
    overwritten are left out).
    """
    replay = learner.replay
    low, high = replay.live_serials()
    kept = [s for s in segments if s[1] > low]
    saved_end = max([s[1] for s in kept], default=low)
    first = max(saved_end, low)
    if high > first:
        name = frames_dir / f"frames-{first:010d}-{high:010d}.npz"
        frames = replay.frames_in(first, high)
        atomic_write(run_dir / name, lambda temp: _savez(temp, frames))
        kept.append([first, high, name.as_posix()])
    state = learner.state_dict()
    state["frame_segments"] = json.dumps(kept)
    atomic_write(path, lambda temp: torch.save(state, temp))
    return kept


def read_learner_file(path: Path) -> dict:
    """The state in a learner checkpoint, or a ValueError saying what is wrong with the file."""
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"checkpoint {path} is truncated or corrupt: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a learner checkpoint")
    if state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint {path} has version {state.get('version')}, this code reads {CHECKPOINT_VERSION}")
    return state


def check_compatible(state: dict, config: TrainConfig, path: Path) -> None:
    """Refuse a checkpoint written by another algorithm or with another network or replay shape."""
    saved = json.loads(state["config"])
    if saved["algo"] != config.algo:
        raise ValueError(f"checkpoint {path} was written by algo {saved['algo']!r}, but this run uses {config.algo!r}")
    for key in ("num_atoms", "v_min", "v_max", "buffer_size", "n_step", "gamma"):
        if saved[key] != getattr(config, key):
            raise ValueError(f"checkpoint {path} has {key} = {saved[key]!r}, but this run has {getattr(config, key)!r}")


def load_learner(learner: Learner, path: Path, run_dir: Path) -> list[list]:
    """Restore ``learner`` (networks, optimiser, generators, replay with its frames) from ``path``.

    Returns the frame segments the checkpoint refers to, for the next ``save_learner``.
    """
    state = read_learner_file(path)
    check_compatible(state, learner.config, path)
    try:
        learner.load_state_dict(state)
    except (KeyError, RuntimeError) as exc:
        raise ValueError(f"checkpoint {path} does not fit this learner: {exc}") from exc
    segments = json.loads(state["frame_segments"])
    for first, end, name in segments:
        frames = _loadz(run_dir / name)
        if frames.shape[0] != end - first:
            raise ValueError(f"replay segment {run_dir / name} holds {frames.shape[0]} frames, expected {end - first}")
        learner.replay.put_frames(first, frames)
    return segments


def load_policy_network(path: Path, config: TrainConfig) -> QNetwork:
    """The online network of a learner checkpoint, for acting only: no replay is built or read."""
    state = read_learner_file(path)
    check_compatible(state, config, path)
    network = QNetwork(config.algo, num_atoms=config.num_atoms, v_min=config.v_min, v_max=config.v_max)
    try:
        network.load_state_dict(state["online"])
    except RuntimeError as exc:
        raise ValueError(f"checkpoint {path} does not fit a {config.algo} network: {exc}") from exc
    network.requires_grad_(False)
    return network


def _savez(path: Path, frames: np.ndarray) -> None:
    with open(path, "wb") as stream:
        np.savez_compressed(stream, frames=frames)


def _loadz(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"replay segment {path} is missing")
    try:
        with np.load(path) as data:
            return data["frames"]
    except (zipfile.BadZipFile, EOFError, OSError, KeyError, ValueError) as exc:
        raise ValueError(f"replay segment {path} is truncated or corrupt: {exc}") from exc
