"""In-process training: the world and every learner in one process, stepped in lockstep.

Each environment step feeds every UAV's latest observation to its ``UavStream`` in the order uav_0, uav_1,
... and steps the world with the actions they return: the same calls, in the same order, as the world
server and the agent processes make, so both give the same run for the same seed.

Run folder::

    config.toml         the full TrainConfig
    metrics.csv         one row every log_every steps (training.metrics.METRICS_COLUMNS)
    checkpoint.json     the latest complete checkpoint: step, learner files, trainer state
    checkpoints/        learner_<i>-<step>.pt, one per learner
    snapshots/<step>/   learner_<i>.pt kept every ``snapshot_every`` steps (for curves over a run), if asked
    replay/learner_<i>/ compressed replay frame segments (training.checkpoint)

Pipelined learners (``update_lag`` >= 1) update on their own threads while the world steps, which it then
does in a child process (``world.remote``); the run is as deterministic as an inline one.

Resuming: a checkpoint may fall inside an episode. The world is not saved; episode k always starts from
``reset(seed=episode_seed(run seed, k))`` and the checkpoint keeps the actions taken since, so a resumed run
resets with that seed and replays those actions, which brings the world back to the same state (the
frames are checked against a CRC taken at the checkpoint). Learners are restored whole, replay included.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import zlib
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from training.checkpoint import atomic_write, load_learner, save_learner
from training.config import TrainConfig
from training.learner import Learner, UavStream, update_offset
from training.metrics import EpisodeTally, Window, append_row, truncate_after, write_header
from training.runtime import configure_torch
from training.stopping import StopOnSignal
from training.tensorboard import RunBoard
from world import episode_seed, make_env

CONFIG_FILE = "config.toml"
CHECKPOINT_FILE = "checkpoint.json"
METRICS_FILE = "metrics.csv"
SNAPSHOT_DIR = "snapshots"
RUN_FORMAT = "uav-swarm-run"
RUN_VERSION = 1

Feed = Mapping[str, tuple[np.ndarray, float, bool, bool, bool]]
"""Per UAV: its next UavStream.step arguments but env_step (frame, reward, terminated, truncated, first)."""


def build_learners(config: TrainConfig, num_uavs: int) -> list[Learner]:
    """IP: one learner per UAV, learner i seeded ``seed + i`` (its updates offset by ``update_offset``). SP: one
    learner with a stream per UAV."""
    if config.policy == "ip":
        return [Learner(config, config.seed + i, offset=update_offset(config, i)) for i in range(num_uavs)]
    return [Learner(config, config.seed, num_streams=num_uavs)]


def uav_streams(learners: list[Learner]) -> list[UavStream]:
    """The stream of each UAV, in UAV order."""
    return [stream for learner in learners for stream in learner.streams]


def read_run(run_dir: Path) -> tuple[TrainConfig, dict]:
    """A run folder's config and latest checkpoint record, or a clear error if it is not a run."""
    run_dir = Path(run_dir)
    config_path, checkpoint_path = run_dir / CONFIG_FILE, run_dir / CHECKPOINT_FILE
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir} is not a run folder: it does not exist")
    if not config_path.is_file() or not checkpoint_path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run folder: it has no {CONFIG_FILE} and {CHECKPOINT_FILE}")
    config = TrainConfig.from_toml(config_path)
    try:
        record = json.loads(checkpoint_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{checkpoint_path} is truncated or corrupt: {exc}") from exc
    if not isinstance(record, dict) or record.get("format") != RUN_FORMAT:
        raise ValueError(f"{checkpoint_path} is not a run checkpoint record")
    if record.get("version") != RUN_VERSION:
        raise ValueError(f"{checkpoint_path} has version {record.get('version')}, this code reads {RUN_VERSION}")
    return config, record


class Trainer:
    """Trains ``config`` into ``run_dir``; ``resume=True`` continues the run saved there."""

    def __init__(
        self, config: TrainConfig, run_dir: Path, *, resume: bool = False, env: Any = None, snapshot_every: int = 0
    ) -> None:
        configure_torch(config.torch_threads)
        if isinstance(snapshot_every, bool) or not isinstance(snapshot_every, int) or snapshot_every < 0:
            raise ValueError(f"snapshot_every={snapshot_every!r} is out of range: an integer >= 0 is allowed")
        if snapshot_every and snapshot_every % config.log_every:
            raise ValueError(
                f"snapshot_every={snapshot_every} must be a multiple of log_every={config.log_every} "
                "(snapshots are taken at checkpoints)"
            )
        self.snapshot_every = snapshot_every
        """Steps between kept copies of the learners (``snapshots/<step>/learner_<i>.pt``); 0: none."""
        self.config = config
        self.run_dir = Path(run_dir)
        self.env = env if env is not None else _world(config)
        self._owns_env = env is None
        self.agents = list(self.env.possible_agents)
        self.learners = build_learners(config, len(self.agents))
        self.streams = dict(zip(self.agents, uav_streams(self.learners), strict=True))
        self.step = 0
        self.episode = 0
        self.episode_actions: list[list[int]] = []
        """Per step of the episode in progress: each UAV's action, -1 once it has ended."""
        self.tally = EpisodeTally()
        self.window = Window()
        self.recent: deque[tuple[bool, float]] = deque(maxlen=50)
        """(success, episode reward) of the latest episodes, for the progress bar."""
        self.segments: list[list[list]] = [[] for _ in self.learners]
        self.feed: Feed = {}
        self._checkpointed_step = -1
        self.board: RunBoard | None = None
        try:
            if resume:
                self._resume()
            else:
                self._start()
        except BaseException:
            self.close()
            raise
        self.board = RunBoard(self.run_dir, purge_step=self.step + 1 if resume else None)  # TensorBoard events
        self._window_clock = (time.perf_counter(), self.step)

    # --- the loop ------------------------------------------------------------------------------------

    def run(self, *, progress: bool = True) -> dict:
        """Train until ``config.steps``; returns a summary. Writes metrics and checkpoints on the way."""
        from tqdm import tqdm

        bar = tqdm(total=self.config.steps, initial=self.step, unit="step", disable=not progress, smoothing=0.05)
        stop = StopOnSignal()  # the first SIGINT or SIGTERM ends the run at the next step, checkpointed there
        try:
            while self.step < self.config.steps and not stop.requested:
                if not self.act_and_step():
                    continue
                if self.step % self.config.log_every == 0:
                    self._log()
                    self.checkpoint()
                bar.update(1)
                if self.step % 50 == 0:
                    bar.set_postfix(self._bar_figures(), refresh=False)
            if self._checkpointed_step != self.step:
                self.checkpoint()
        finally:
            bar.close()
            stop.restore()
        stop.raise_if_requested(f"stopped at step {self.step}, checkpointed: --resume {self.run_dir} continues")
        return {"step": self.step, "episode": self.episode, **self._bar_figures()}

    def act_and_step(self) -> bool:
        """Feed every UAV's observation to its stream and step the world; False if an episode began instead.

        Pipelined, the updates due after the actions (their replay samples) are started once the world has
        the actions, while it renders the next frames (``UavStream.step``'s ``defer_updates``): the same draws
        in the same order as inline.
        """
        actions = {}
        defer = self.config.update_lag > 0
        for agent in self.agents:
            if agent in self.feed:
                action = self.streams[agent].step(*self.feed[agent], env_step=self.step, defer_updates=defer)
                if action is not None:
                    actions[agent] = action
        if not actions:
            self.episode += 1
            self._begin_episode()
            return False
        self._step_world(actions, count=True)
        for learner in self.learners:
            learner.run_due()
        self.step += 1
        return True

    def _begin_episode(self) -> None:
        observations, _ = self.env.reset(seed=episode_seed(self.config.seed, self.episode))
        self.feed = {agent: (observations[agent], 0.0, False, False, True) for agent in self.agents}
        self.episode_actions = []
        self.tally = EpisodeTally()

    def _step_world(self, actions: dict[str, int], *, count: bool) -> None:
        """Step the world; ``count=False`` when replaying a resumed episode (its end is already counted)."""
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        self.episode_actions.append([actions.get(agent, -1) for agent in self.agents])
        self.tally.add_step(rewards, terminations, truncations, infos, len(self.episode_actions))
        self.feed = StepFeed(observations, rewards, terminations, truncations)
        if count and not self.env.agents:
            self.board.episode(self.step + 1, self.tally, self.agents)
            self.window.add(self.tally)
            self.recent.append((self.tally.success, sum(self.tally.rewards.values())))

    def close(self) -> None:
        """Stop the learners' update threads and close the world this trainer made (not one it was given)."""
        for learner in self.learners:
            learner.close()
        if self.board is not None:
            self.board.close()
        if self._owns_env:
            self.env.close()

    # --- figures -------------------------------------------------------------------------------------

    def _bar_figures(self) -> dict[str, str]:
        if self.recent:
            success = f"{np.mean([s for s, _ in self.recent]):.2f}"
            reward = f"{np.mean([r for _, r in self.recent]):.1f}"
        else:
            success = reward = "-"
        return {"success": success, "reward": reward, "eps": f"{self.learners[0].epsilon:.3f}"}

    def _log(self) -> None:
        now = time.perf_counter()
        started, first_step = self._window_clock
        rate = (self.step - first_step) / max(now - started, 1e-9)
        row = self.window.row(self.step, rate, self.learners[0].epsilon)
        append_row(self.run_dir / METRICS_FILE, row)
        self.board.row(row, [learner.last_loss for learner in self.learners])
        self.window = Window()
        self._window_clock = (now, self.step)

    # --- run folder ----------------------------------------------------------------------------------

    def _start(self) -> None:
        for name in (CONFIG_FILE, CHECKPOINT_FILE):
            if (self.run_dir / name).exists():
                raise ValueError(f"{self.run_dir} already holds a run: resume it or choose another folder")
        from training.finetune import start_learners

        start_learners(self.learners, self.config)  # checked before the folder is made
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.config.write_toml(self.run_dir / CONFIG_FILE)
        write_header(self.run_dir / METRICS_FILE)
        self._begin_episode()
        self.checkpoint()

    def checkpoint(self) -> None:
        """Save every learner, then commit the run's checkpoint record (the atomic switch-over point)."""
        files = []
        for i, learner in enumerate(self.learners):
            path = self.run_dir / "checkpoints" / f"learner_{i}-{self.step:010d}.pt"
            self.segments[i] = save_learner(
                learner,
                path,
                run_dir=self.run_dir,
                frames_dir=Path("replay") / f"learner_{i}",
                segments=self.segments[i],
            )
            files.append(path.relative_to(self.run_dir).as_posix())
        record = {
            "format": RUN_FORMAT,
            "version": RUN_VERSION,
            "step": self.step,
            "algo": self.config.algo,
            "policy": self.config.policy,
            "learners": files,
            "episode": self.episode,
            "episode_actions": self.episode_actions,
            "feed_crc": {agent: _crc(feed[0]) for agent, feed in self.feed.items()},
            "window": self.window.to_dict(),
            "recent": list(self.recent),
            "snapshot_every": self.snapshot_every,
        }
        atomic_write(self.run_dir / CHECKPOINT_FILE, lambda temp: temp.write_text(json.dumps(record)))
        self._checkpointed_step = self.step
        if self.snapshot_every and self.step and self.step % self.snapshot_every == 0:
            keep_snapshot(self.run_dir, self.step, files)
        self._remove_stale(files)

    def _remove_stale(self, files: list[str]) -> None:
        keep = {self.run_dir / f for f in files}
        for path in (self.run_dir / "checkpoints").glob("learner_*.pt"):
            if path not in keep:
                path.unlink()
        for i, segments in enumerate(self.segments):
            referenced = {self.run_dir / s[2] for s in segments}
            for path in (self.run_dir / "replay" / f"learner_{i}").glob("frames-*.npz"):
                if path not in referenced:
                    path.unlink()

    def _resume(self) -> None:
        saved_config, record = read_run(self.run_dir)
        if asdict(saved_config) | {"steps": self.config.steps} != asdict(self.config):
            raise ValueError(f"{self.run_dir} holds a run with another config; resume it with its own")
        if len(record["learners"]) != len(self.learners):
            raise ValueError(
                f"{self.run_dir} has {len(record['learners'])} learner checkpoints, this run needs {len(self.learners)}"
            )
        for i, (learner, name) in enumerate(zip(self.learners, record["learners"], strict=True)):
            self.segments[i] = load_learner(learner, self.run_dir / name, self.run_dir)
        self.step = self._checkpointed_step = int(record["step"])
        self.episode = int(record["episode"])
        self.window = Window(**record["window"])
        self.recent.extend((bool(s), float(r)) for s, r in record["recent"])
        truncate_after(self.run_dir / METRICS_FILE, self.step)
        # Bring the world back to the checkpoint: reset with the episode's seed, replay its actions.
        actions = record["episode_actions"]
        self._begin_episode()
        for step_actions in actions:
            self._step_world(
                {a: act for a, act in zip(self.agents, step_actions, strict=True) if act >= 0}, count=False
            )
        crc = {agent: _crc(feed[0]) for agent, feed in self.feed.items()}
        if crc != record["feed_crc"]:
            raise ValueError(
                f"{self.run_dir}: the world did not come back to the checkpointed state "
                "(its frames differ after replaying the episode); it cannot be resumed exactly"
            )


class StepFeed(Mapping):
    """A step's ``Feed``, each UAV's frame looked up only when its stream takes it: a world in a child process
    (``world.remote``) is still rendering the next UAVs' cameras while the first ones act."""

    def __init__(self, observations: Mapping, rewards: dict, terminations: dict, truncations: dict) -> None:
        self._observations, self._rewards = observations, rewards
        self._terminations, self._truncations = terminations, truncations

    def __getitem__(self, agent: str) -> tuple[np.ndarray, float, bool, bool, bool]:
        return (self._observations[agent], self._rewards[agent], self._terminations[agent],
                self._truncations[agent], False)

    def __iter__(self) -> Iterator[str]:
        return iter(self._observations)

    def __len__(self) -> int:
        return len(self._observations)


def keep_snapshot(run_dir: Path, step: int, files: list[str]) -> None:
    """Keep a checkpoint's learner files (relative to ``run_dir``) under snapshots/<step>/learner_<i>.pt, as hard
    links (no copy of the bytes) where the file system allows."""
    folder = Path(run_dir) / SNAPSHOT_DIR / f"{step:010d}"
    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(files):
        target = folder / f"learner_{i}.pt"
        if not target.exists():
            try:
                os.link(Path(run_dir) / name, target)
            except OSError:
                shutil.copyfile(Path(run_dir) / name, target)


def _crc(frame: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(frame).tobytes())


def train(
    config: TrainConfig, run_dir: Path, *, resume: bool = False, progress: bool = True, snapshot_every: int = 0
) -> dict:
    """Train a new run into ``run_dir`` (or continue the one there with ``resume``); returns a summary."""
    trainer = Trainer(config, run_dir, resume=resume, snapshot_every=snapshot_every)
    try:
        return trainer.run(progress=progress)
    finally:
        trainer.close()


def _world(config: TrainConfig) -> Any:
    """The scenario's world: in this process, or, for pipelined learners, in a child process (``world.remote``),
    so that its rendering does not hold the interpreter lock that the update threads need."""
    if config.update_lag:
        from world.remote import RemoteEnv

        return RemoteEnv(config.scenario)
    return make_env(config.scenario)
