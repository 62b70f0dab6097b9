"""Learner checkpoints: atomic files, replay frames saved incrementally, clear errors on bad files.

A learner checkpoint is one torch file (networks, optimiser, generators, replay bookkeeping) plus the
replay's frames in compressed segment files, each holding the frames written between two checkpoints.
A full replay is about 1 GB of frames per learner; writing only the new segment keeps a checkpoint to the
frames of one log interval (frames of the city compress about 50x). A segment is deleted once the ring has
overwritten all of its frames and no checkpoint lists it.

A checkpoint can also be taken in two parts: ``snapshot_learner`` copies what is to be saved (fast: the
networks, the bookkeeping, the frames new since the last checkpoint), and ``write_snapshot`` compresses and
writes it (slow), which ``CheckpointWriter`` does on its own thread, in order, so that an agent's next
action does not wait for it.
"""

from __future__ import annotations

import copy
import json
import os
import queue
import threading
import uuid
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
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


@dataclass
class LearnerSnapshot:
    """A learner's checkpoint as taken at one moment, not yet written."""

    state: dict
    frames: np.ndarray | None
    """The replay frames saved by no earlier checkpoint (a copy), or None."""
    frames_name: Path | None
    """Their segment file, relative to the run folder."""
    segments: list[list]
    """The segments this checkpoint refers to (for the next one)."""


def snapshot_learner(
    learner: Learner, *, frames_dir: Path, segments: list[list], copy_state: bool = True
) -> LearnerSnapshot:
    """Take ``learner``'s checkpoint now; ``copy_state=False`` leaves its tensors shared (write it at once).

    ``segments`` lists the [first serial, end serial, file relative to run_dir] saved by earlier
    checkpoints of this learner; the snapshot's ``segments`` is the list this checkpoint refers to
    (segments the ring has fully overwritten are left out).
    """
    replay = learner.replay
    low, high = replay.live_serials()
    kept = [s for s in segments if s[1] > low]
    saved_end = max([s[1] for s in kept], default=low)
    first = max(saved_end, low)
    name = frames = None
    if high > first:
        name = frames_dir / f"frames-{first:010d}-{high:010d}.npz"
        frames = replay.frames_in(first, high)
        kept.append([first, high, name.as_posix()])
    state = learner.state_dict()
    if copy_state:
        for key in ("online", "target", "optimizer"):
            state[key] = copy.deepcopy(state[key])
    state["frame_segments"] = json.dumps(kept)
    return LearnerSnapshot(state=state, frames=frames, frames_name=name, segments=kept)


def write_snapshot(snapshot: LearnerSnapshot, path: Path, *, run_dir: Path) -> None:
    """Write a snapshot: its frame segment first, then the learner file (each atomically)."""
    if snapshot.frames is not None:
        frames = snapshot.frames
        atomic_write(run_dir / snapshot.frames_name, lambda temp: _savez(temp, frames))
    atomic_write(path, lambda temp: torch.save(snapshot.state, temp))


def save_learner(learner: Learner, path: Path, *, run_dir: Path, frames_dir: Path, segments: list[list]) -> list[list]:
    """Write ``learner`` to ``path`` and its new replay frames to a segment in ``run_dir / frames_dir``.

    ``segments`` lists the [first serial, end serial, file relative to run_dir] saved by earlier
    checkpoints of this learner; returns the list this checkpoint refers to (segments the ring has fully
    overwritten are left out).
    """
    snapshot = snapshot_learner(learner, frames_dir=frames_dir, segments=segments, copy_state=False)
    write_snapshot(snapshot, path, run_dir=run_dir)
    return snapshot.segments


class CheckpointWriter:
    """Writes learner snapshots to one path on its own thread, in the order they are given.

    ``submit`` returns at once unless two snapshots are already waiting; ``flush`` waits until every
    snapshot given so far is on disk. A write that failed is raised by the next ``submit`` or ``flush``.
    """

    def __init__(self, path: Path, run_dir: Path) -> None:
        self.path = Path(path)
        self.run_dir = Path(run_dir)
        self.written = 0
        self._queue: queue.Queue[LearnerSnapshot | None] = queue.Queue(maxsize=2)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, daemon=True, name="checkpoint-writer")
        self._thread.start()

    def _work(self) -> None:
        while True:
            snapshot = self._queue.get()
            try:
                if snapshot is None:
                    return
                if self._error is None:
                    write_snapshot(snapshot, self.path, run_dir=self.run_dir)
                    self.written += 1
            except BaseException as exc:  # noqa: BLE001 - handed to the owner's thread
                self._error = exc
            finally:
                self._queue.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise RuntimeError(f"writing checkpoint {self.path} failed: {error}") from error

    def submit(self, snapshot: LearnerSnapshot) -> None:
        self._raise()
        self._queue.put(snapshot)

    def flush(self) -> None:
        self._queue.join()
        self._raise()

    def close(self) -> None:
        """Write what is waiting, then stop the thread."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self._raise()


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
    network = QNetwork(config.algo, num_atoms=config.num_atoms, v_min=config.v_min, v_max=config.v_max,
                       last_move=config.last_move_input)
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
