"""TensorBoard event files beside ``metrics.csv``: what `swarm train`, `swarm distill`, `swarm launch --mode train`
and `swarm eval` write into their run folders, so that ``tensorboard --logdir runs`` shows every run and sweep.

Tags (the x axis is always environment steps, the run's own count):

- ``uav_<i>/episode_reward``, ``uav_<i>/arrived``, ``uav_<i>/collision``, ``uav_<i>/out_of_bounds``: one point per
  episode and UAV (0 or 1 for the outcomes; TensorBoard's smoothing turns them into rates);
- ``mission/success``: one point per episode (every UAV arrived);
- ``mission/success_rate``, ``mission/mean_reward``, ``mission/collisions``, ... : the metrics.csv row, every
  ``log_every`` steps;
- ``train/epsilon``, ``train/steps_per_s``, ``learner_<i>/loss``: the learners, at the same rows;
- ``distill/...``: a distillation's distill.csv row, every iteration;
- ``eval/<scenario>/success_rate`` (and its interval, reward, per-UAV arrivals and collisions): a greedy evaluation
  of a run, at the step of the checkpoint it flew, in ``RUN/eval/``.

Each writer has a folder of its own (TensorBoard reads one folder's event files as one stream, in order): the run
folder for training, ``RUN/eval`` for evaluations, and in a launched session ``OUT`` for the world's figures and
``OUT/agents/<uav>`` for each agent's learner. A resumed run's writer purges the points logged after the checkpoint
it resumed from, as metrics.csv drops those rows.

The files are written with TensorBoard's own event writer (``tensorboard.summary.writer``: the one torch's
``SummaryWriter`` wraps, without torch, so that the launcher's process does not load it, and about three times
cheaper a point). ``tensorboard`` is imported only when a writer is made; where it is not installed the run goes on
without event files, saying so once.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

EVAL_DIR = "eval"
"""Where `swarm eval` writes a run's evaluations (one folder: evaluations of every checkpoint, by step)."""

_warned = threading.Event()


class Board:
    """One TensorBoard writer for a folder (made at once, so that importing the writer falls outside any timed
    window); ``purge_step``: hide points at or after it that an earlier writer of the folder logged (a resumed
    run)."""

    def __init__(self, folder: Path, purge_step: int | None = None, flush_secs: int = 30) -> None:
        self.folder = Path(folder)
        self.purge_step = purge_step or None
        self.flush_secs = flush_secs
        self._writer: Any = None
        self._failed = False
        _ = self.writer

    @property
    def writer(self) -> Any:
        if self._writer is None and not self._failed:
            try:
                from tensorboard.compat.proto.event_pb2 import Event, SessionLog
                from tensorboard.compat.proto.summary_pb2 import Summary
                from tensorboard.summary.writer.event_file_writer import EventFileWriter
            except ImportError as exc:  # tensorboard is a dependency; a stripped install runs on without it
                self._failed = True
                if not _warned.is_set():
                    _warned.set()
                    print(f"warning: no TensorBoard event files ({exc}); pip install tensorboard", file=sys.stderr)
                return None
            self.folder.mkdir(parents=True, exist_ok=True)
            self._event, self._summary = Event, Summary
            self._writer = EventFileWriter(str(self.folder), flush_secs=self.flush_secs)
            if self.purge_step is not None:  # TensorBoard hides the earlier points at or after this step
                self._writer.add_event(Event(step=self.purge_step, file_version="brain.Event:2"))
                self._writer.add_event(Event(step=self.purge_step, wall_time=time.time(),
                                             session_log=SessionLog(status=SessionLog.START)))
        return self._writer

    def scalar(self, tag: str, value: Any, step: int) -> None:
        """One point; a value that is not a finite number (NaN: no episode in the window) is left out."""
        try:
            number = float(value)
        except (TypeError, ValueError):
            return
        if not math.isfinite(number) or self.writer is None:
            return
        value = self._summary.Value(tag=tag, simple_value=number)
        self.writer.add_event(self._event(wall_time=time.time(), step=int(step), summary=self._summary(value=[value])))

    def scalars(self, prefix: str, values: Mapping[str, Any], step: int, skip: tuple[str, ...] = ()) -> None:
        for key, value in values.items():
            if key not in skip:
                self.scalar(f"{prefix}/{key}", value, step)

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class RunBoard(Board):
    """The training figures of one run folder (`swarm train`, `swarm distill`)."""

    def episode(self, step: int, tally: Any, agents: list[str] | None = None) -> None:
        """One ended episode (a ``training.metrics.EpisodeTally``): each UAV's reward and outcome, the mission."""
        for agent in agents if agents is not None else sorted(tally.outcomes):
            outcome = tally.outcomes.get(agent)
            self.scalar(f"{agent}/episode_reward", tally.rewards.get(agent, math.nan), step)
            self.scalar(f"{agent}/arrived", outcome == "arrived", step)
            self.scalar(f"{agent}/collision", outcome == "collision", step)
            self.scalar(f"{agent}/out_of_bounds", outcome == "out_of_bounds", step)
        self.scalar("mission/success", tally.success, step)

    def row(self, row: Mapping[str, Any], losses: list[float] | None = None) -> None:
        """A metrics.csv row (``training.metrics.Window.row``) and each learner's latest loss; then flush, so that
        the event files hold what the checkpoint taken next to the row holds."""
        step = int(row["step"])
        self.scalars("mission", row, step, skip=("step", "steps_per_s", "epsilon"))
        self.scalar("train/steps_per_s", row.get("steps_per_s"), step)
        self.scalar("train/epsilon", row.get("epsilon"), step)
        for i, loss in enumerate(losses or []):
            self.scalar(f"learner_{i}/loss", loss, step)
        self.flush()

    def distill_row(self, row: Mapping[str, Any]) -> None:
        """A distillation iteration's distill.csv row, at its environment steps."""
        step = int(row["env_steps"])
        self.scalars("distill", row, step, skip=("env_steps",))
        self.flush()


class SessionBoard(Board):
    """A launched session's figures, from the world's events as the launcher hears them (``uav_done``,
    ``episode_end``, ``status``): each UAV's reward and outcome, mission success, the world's steps per second.

    The x axis is the steps of the episodes that ended, counted from the session's start (the world's own total)."""

    def __init__(self, folder: Path, uavs: int, **kwargs: Any) -> None:
        super().__init__(folder, **kwargs)
        self.uavs = uavs
        self.steps_before = 0
        """Steps of the episodes that ended before the one in progress."""
        self.episodes = 0
        self.successes = 0

    def event(self, body: Mapping[str, Any]) -> None:
        kind = body.get("event")
        if kind == "uav_done":
            step = self.steps_before + int(body.get("step", 0))
            agent = f"uav_{int(body.get('uav', 0))}"
            outcome = body.get("outcome")
            self.scalar(f"{agent}/episode_reward", body.get("reward"), step)
            self.scalar(f"{agent}/arrived", outcome == "arrived", step)
            self.scalar(f"{agent}/collision", outcome == "collision", step)
            self.scalar(f"{agent}/out_of_bounds", outcome == "out_of_bounds", step)
        elif kind == "episode_end":
            self.steps_before += int(body.get("steps", 0))
            self.episodes += 1
            self.successes += bool(body.get("success"))
            self.scalar("mission/success", bool(body.get("success")), self.steps_before)
            self.scalar("mission/episode_reward", body.get("reward"), self.steps_before)
            self.scalar("mission/success_rate_so_far", self.successes / self.episodes, self.steps_before)

    def status(self, body: Mapping[str, Any]) -> None:
        if body.get("state") == "running" and body.get("total_steps"):
            self.scalar("train/steps_per_s", body.get("steps_per_s"), int(body["total_steps"]))


class LearnerBoard(Board):
    """An agent process's learner (`swarm agent --mode train`): its loss and epsilon every ``every`` steps."""

    def __init__(self, folder: Path, every: int = 500, **kwargs: Any) -> None:
        super().__init__(folder, **kwargs)
        self.every = max(1, int(every))
        self._last = None

    def learner(self, learner: Any, prefix: str, force: bool = False) -> None:
        step = int(learner.clock)
        if not force and self._last is not None and step - self._last < self.every:
            return
        self._last = step
        self.scalar(f"{prefix}/loss", learner.last_loss, step)
        self.scalar(f"{prefix}/epsilon", learner.epsilon, step)


def eval_board_of(source: Path | None) -> tuple[Path, int] | None:
    """Where `swarm eval` of ``source`` writes its figures, and at which step: ``RUN/eval`` at the run's checkpoint
    step for a run folder, the same folder at the snapshot's step for ``RUN/snapshots/<step>``; None for a policy
    folder (shipped files are left as they are) or a teacher."""
    if source is None:
        return None
    source = Path(source)
    if (source / "checkpoint.json").is_file():
        import json

        try:
            step = int(json.loads((source / "checkpoint.json").read_text())["step"])
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return source / EVAL_DIR, step
    if source.parent.name == "snapshots" and source.name.isdecimal() and (
            source.parent.parent / "checkpoint.json").is_file():
        return source.parent.parent / EVAL_DIR, int(source.name)
    return None


def write_eval(folder: Path, step: int, result: Mapping[str, Any]) -> None:
    """A `swarm eval` result (``training.evaluate.evaluate``) as points at ``step`` under ``eval/<scenario>/``: the
    success rate and its interval, the mean reward, per condition the success, and per UAV the share of episodes it
    arrived in and collided in (from the result's failures)."""
    board = Board(folder)
    try:
        prefix = f"eval/{result.get('scenario', 'scenario')}"
        episodes = int(result.get("episodes") or 0)
        board.scalar(f"{prefix}/success_rate", result.get("success_rate"), step)
        low, high = (list(result.get("success_ci95") or []) + [math.nan, math.nan])[:2]
        board.scalar(f"{prefix}/success_ci95_low", low, step)
        board.scalar(f"{prefix}/success_ci95_high", high, step)
        board.scalar(f"{prefix}/mean_reward", result.get("mean_reward"), step)
        board.scalar(f"{prefix}/mean_steps_to_arrival", result.get("mean_steps_to_arrival"), step)
        conditions = result.get("conditions") or []
        if len(conditions) > 1:
            for condition in conditions:
                name = str(condition.get("condition", "")).replace(" ", "").replace(",", "_") or "as-configured"
                board.scalar(f"{prefix}/{name}/success_rate", condition.get("success_rate"), step)
        if episodes:
            uavs = _eval_uavs(result)
            failed: dict[str, dict[str, int]] = {uav: {} for uav in uavs}
            for failure in result.get("failures") or []:
                counts = failed.setdefault(str(failure.get("uav")), {})
                counts[failure.get("outcome")] = counts.get(failure.get("outcome"), 0) + 1
            for uav, counts in sorted(failed.items()):
                board.scalar(f"{prefix}/{uav}/arrived", 1.0 - sum(counts.values()) / episodes, step)
                board.scalar(f"{prefix}/{uav}/collision", counts.get("collision", 0) / episodes, step)
    finally:
        board.close()


def _eval_uavs(result: Mapping[str, Any]) -> list[str]:
    """The UAVs an evaluation flew (``uav_0`` ... from its outcome counts: every UAV ends every episode once)."""
    episodes = int(result.get("episodes") or 0)
    ended = sum(int(v) for v in (result.get("outcomes") or {}).values())
    count = ended // episodes if episodes else 0
    return [f"uav_{i}" for i in range(count)]


def read_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar the event files of ``folder`` hold, as TensorBoard's own reader reads them: tag -> [(step,
    value), ...] (after a resumed run's purge)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: [(event.step, event.value) for event in accumulator.Scalars(tag)]
            for tag in accumulator.Tags()["scalars"]}
