"""The agent process: one UAV's learner (train mode) or greedy policy (fly mode) over Zenoh.

It connects as role ``uav<I>``, whose router grant is its own observation and action keys and nothing
else, so it has no way to reach another UAV. In train mode it runs the same `UavStream.step` as the
in-process trainer, in the same order, so a lockstep run over Zenoh gives the same actions.

Each (episode, step) is acted on once: a repeat of the last one (the world re-sending a frame) is dropped
by the intake. A frame that does not follow the last one handled (a step was lost), or that the world
re-sent to this agent after it rejoined, is a resume, not a transition: the pending action's outcome is
unknown, so the chain ends there (``UavStream.cut``) and a new one starts, within the episode; and when the
re-sent frame is the one the pending action was taken from (the agent restarted from a checkpoint taken at
that step), that action is sent again and nothing is stored. A world restarted from its checkpoint (a new
world stream, the same episodes and steps) re-sends the step it resumed at: the frame of the pending action is
answered with that action again, and the step after the last one handled is a transition like any other. The
frame an agent restarted from a checkpoint last acted on is the origin of its replay's pending slot. The learner
stores the action the world says it applied (hover for an action that came too late), not the one it chose.
Checkpoints are taken after the action has gone out and written on a thread of their own.

The shared-policy baseline (``central``) is the one exception: one process, role ``central``, reads
every UAV's observations and answers for each of them with one learner, in UAV order per step.
"""

from __future__ import annotations

import json
import queue
import threading
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MODES = ("train", "fly")
EXIT_WORLD_SILENT = 3
"""Exit status when no observation came from the world for ``world_timeout_s``."""


@dataclass(frozen=True)
class AgentConfig:
    """One agent process: which UAV, what it runs, where it keeps its checkpoints, how it reaches the router."""

    run: str = "default"
    """Run name: the second chunk of every key."""
    uav: int = 0
    """Index of the UAV this agent flies; ignored by the central agent."""
    mode: str = "train"
    """'train': learn from its own transitions; 'fly': greedy actions of a trained policy."""
    train_config: Path | None = None
    """TOML of the learner (training.TrainConfig); required in train mode."""
    checkpoint_dir: Path = Path("runs/default/agents")
    """Where this agent keeps its checkpoint (uav<I>/ under it); read back when it restarts."""
    policy: Path | None = None
    """Fly mode: a learner checkpoint (.pt from training) or an exported TorchScript policy."""
    checkpoint_every: int = 5000
    """Train mode: transitions between checkpoints."""
    world_timeout_s: float = 60.0
    """Exit with a clear message after this long without an observation from the world."""
    central: bool = False
    """Act for every UAV with one learner (the shared-policy baseline), as role 'central'."""
    num_uavs: int = 1
    """Central agent: how many UAVs it answers for."""
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """Router endpoints."""
    creds_dir: Path = Path("runs/default/creds")
    """Folder of the run's credentials."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode={self.mode!r} is unknown: one of {', '.join(MODES)} is allowed")
        if isinstance(self.uav, bool) or not isinstance(self.uav, int) or self.uav < 0:
            raise ValueError(f"uav={self.uav!r} is out of range: an integer >= 0 is allowed")
        if self.mode == "train" and self.train_config is None:
            raise ValueError("train mode needs train_config (a learner TOML)")
        if self.mode == "fly" and self.policy is None:
            raise ValueError("fly mode needs policy (a checkpoint or an exported policy file)")
        if self.world_timeout_s <= 0:
            raise ValueError(f"world_timeout_s={self.world_timeout_s!r} is out of range: > 0 is allowed")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every={self.checkpoint_every!r} is out of range: >= 1 is allowed")

    @property
    def role(self) -> str:
        return "central" if self.central else f"uav{self.uav}"


class WorldSilent(RuntimeError):
    """No observation from the world for longer than the agent is configured to wait."""


@dataclass
class AgentStats:
    observations: int = 0
    actions: int = 0
    episodes: int = 0
    dropped: int = 0
    restarts_seen: int = 0
    repeats: int = 0
    """Observations of an (episode, step) already handled (dropped)."""
    resumes: int = 0
    """Frames that did not follow the last one handled (a lost step, a re-sent frame): a new chain began."""


class Policy:
    """What chooses the actions: a learner's streams (train), or a greedy network (fly)."""

    def __init__(self, cfg: AgentConfig) -> None:
        from training.runtime import configure_torch

        self.cfg = cfg
        self.learner = None
        self.streams: list[Any] = []
        self._greedy: Callable[[np.ndarray], int] | None = None
        self._checkpoint = cfg.checkpoint_dir / cfg.role / "learner.pt"
        self._since_checkpoint = 0
        self._segments: list[list] = []
        self._writer = None
        self.resumes = 0
        self.board = None
        """Train mode: the learner's loss and epsilon for TensorBoard, beside its checkpoint."""
        if cfg.mode == "train":
            from training.config import load_config
            from training.learner import Learner, update_offset

            tcfg = load_config(cfg.train_config)
            configure_torch(tcfg.torch_threads)
            n = cfg.num_uavs if cfg.central else 1
            seed = tcfg.seed if cfg.central else tcfg.seed + cfg.uav
            offset = 0 if cfg.central else update_offset(tcfg, cfg.uav)
            self.learner = Learner(tcfg, seed, num_streams=n, offset=offset)
            self.streams = list(self.learner.streams)
            self.resumed = self._resume()
            if not self.resumed:
                from training.finetune import start_learners

                start_learners([self.learner], tcfg, 0 if cfg.central else cfg.uav)
            from training.tensorboard import LearnerBoard

            resumed_at = self.learner.clock + 1 if self.resumed else None
            self.board = LearnerBoard(self._checkpoint.parent, purge_step=resumed_at)
        else:
            _configure_torch_to_fly(configure_torch)
            self._greedy = load_greedy_policy(cfg.policy)
            self.resumed = False
        self._last_key: list[tuple[int, int, int] | None] = [None] * max(1, len(self.streams))
        """Per slot: (world stream, episode, step) of the last observation handled."""
        self._sent: dict[int, int] = {}
        """Fly mode: each slot's last action sent."""

    def _resume(self) -> bool:
        from training.checkpoint import load_learner

        if not self._checkpoint.exists():
            return False
        self._segments = load_learner(self.learner, self._checkpoint, self._checkpoint.parent)
        return True

    def act(
        self,
        slot: int,
        frame: np.ndarray,
        reward: float,
        terminated: bool,
        truncated: bool,
        first: bool,
        run_step: int,
        *,
        key: tuple[int, int, int] | None = None,
        applied: int | None = None,
        resent: bool = False,
    ) -> int | None:
        """The action for one UAV's observation, or None once its episode is over.

        ``key`` is the observation's (world stream, episode, step), ``applied`` the action the world says it
        applied at the previous step, ``resent`` whether the world marked the frame as sent again.
        """
        if self._greedy is not None:
            if terminated or truncated:
                return None
            step = None if key is None else key[2]
            # The UAV's move of the last step, for a network that takes it: what the world says it applied, else
            # (poses from telemetry: the world applies none) the move this agent sent.
            last = None if first or step == 0 else (applied if applied is not None else self._sent.get(slot))
            action = self._greedy(frame, step=step, last=last)
            self._sent[slot] = action
            return action
        stream = self.streams[slot]
        pending = self.learner.replay.pending(stream.index) if stream.in_episode else None
        last, self._last_key[slot] = self._last_key[slot], key
        if last is None and pending is not None and pending[0][0] >= 0:
            last = pending[0]  # restarted from a checkpoint: the frame its last action was taken from
        if resent and key is not None and last is not None and key[0] != last[0]:
            # A restarted world (a new stream) that resumed from its checkpoint: the same episodes and steps.
            if pending is not None and key[1:] == tuple(pending[0][1:]):
                self.resumes += 1
                return pending[1]  # the frame of the pending action: the same action again, nothing stored
            if stream.in_episode and key[1] == last[1] and key[2] == last[2] + 1:
                resent, last = False, (key[0], *last[1:])  # the step after the last one handled: it follows
        if resent and pending is not None and key == pending[0]:
            # The frame of the pending action again (this agent restarted before the world stepped): the same
            # action goes out again, and nothing is stored twice.
            self.resumes += 1
            return pending[1]
        if not first:
            if key is None:
                follows = stream.in_episode
            else:
                follows = last is not None and key[:2] == last[:2] and key[2] == last[2] + 1
            if resent or not follows or not stream.in_episode:
                # A resume (a restart, a lost step, a re-sent frame): the pending action's outcome is unknown.
                if stream.in_episode:
                    stream.cut()
                self.resumes += 1
                if terminated or truncated:
                    return None
                first = True
        elif stream.in_episode:
            stream.cut()  # a new episode began while the last one's end never came
            self.resumes += 1
        action = stream.step(
            frame, reward, terminated, truncated, first, env_step=run_step, applied=applied, origin=key,
            defer_updates=True,
        )
        self._since_checkpoint += 1
        return action

    def after_action(self) -> None:
        """Called once the action is out: run the updates due after it (their replay samples included, left by
        ``act``), then take a checkpoint if one is due (written on the writer thread)."""
        if self.learner is not None:
            self.learner.run_due()
        if self.board is not None:
            self.board.learner(self.learner, f"learner_{0 if self.cfg.central else self.cfg.uav}")
        if self.learner is not None and self._since_checkpoint >= self.cfg.checkpoint_every:
            self.save(wait=False)

    def save(self, wait: bool = True) -> None:
        """Checkpoint the learner (networks, optimiser, generators, replay) atomically; fly mode saves nothing.

        The snapshot is taken now; with ``wait=False`` the writer thread writes it while the agent goes on.
        """
        if self.learner is None:
            return
        from training.checkpoint import CheckpointWriter, snapshot_learner

        if self._writer is None:
            self._writer = CheckpointWriter(self._checkpoint, self._checkpoint.parent)
        snapshot = snapshot_learner(self.learner, frames_dir=Path("replay"), segments=self._segments)
        self._segments = snapshot.segments
        self._since_checkpoint = 0
        self._writer.submit(snapshot)
        if wait:
            self._writer.flush()

    def close(self) -> None:
        """Write the final checkpoint and stop the writer thread (and a pipelined learner's update thread)."""
        self.save(wait=True)
        if self.board is not None:
            self.board.learner(self.learner, f"learner_{0 if self.cfg.central else self.cfg.uav}", force=True)
            self.board.close()
        if self._writer is not None:
            self._writer.close()
        if self.learner is not None:
            self.learner.close()


def _configure_torch_to_fly(configure_torch: Callable[[int], None]) -> None:
    """``configure_torch(1)`` for a greedy policy, with deterministic algorithms set at ATen's level.

    ``torch.use_deterministic_algorithms`` also sets the flag of torch.compile's compiler (inductor), and importing
    inductor's config to do so loads about 800 modules, some 70 MB of an agent's memory; nothing compiled runs in
    fly mode, so the ops run as they would with it. Where this torch lacks the ATen call, ``configure_torch``."""
    import torch
    import torch.utils.deterministic

    from training.runtime import _keep_large_blocks_in_heap

    set_deterministic = getattr(torch._C, "_set_deterministic_algorithms", None)
    if set_deterministic is None:
        configure_torch(1)
        return
    torch.set_num_threads(1)
    set_deterministic(True, warn_only=False)
    torch.utils.deterministic.fill_uninitialized_memory = False
    _keep_large_blocks_in_heap()


def load_greedy_policy(path: Path) -> Callable[..., int]:
    """A function (frame, step=None, last=None) -> greedy action, from a learner checkpoint or an exported
    TorchScript policy. An exported policy with a flight level (its metadata's ``climb_steps``,
    ``training.levels``) keeps to it, and needs the episode's ``step``; a policy whose network also takes its
    UAV's last move (metadata ``inputs``, or a checkpoint's ``last_move_input``) is given ``last``, the move of the
    previous step (None at an episode's first)."""
    import torch

    from agents.levels import level_action, policy_climb, policy_takes_last_move, vertical_moves

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"policy {path} does not exist")

    def last_input(last: int | None, num_actions: int) -> torch.Tensor:
        """The ``last`` input: the move, or ``num_actions`` (none) at an episode's first step."""
        return torch.tensor(num_actions if last is None else int(last), dtype=torch.int64)

    if _is_torchscript(path):
        extra = {"policy.json": ""}
        scripted = torch.jit.load(str(path), _extra_files=extra)
        scripted.eval()
        try:
            info = json.loads(extra["policy.json"]) if extra["policy.json"] else {}
        except json.JSONDecodeError:
            info = {}
        climb = policy_climb(info, str(path))
        takes_last = policy_takes_last_move(info, str(path))

        def scores(frame: np.ndarray, last: int | None) -> torch.Tensor:
            frames = torch.from_numpy(np.ascontiguousarray(frame))
            with torch.no_grad():
                if takes_last:
                    return scripted.q_values_after(frames, last_input(last, int(scripted.num_actions)))
                return scripted.q_values(frames)

        if climb is None:
            if takes_last:
                def act_after(frame: np.ndarray, step: int | None = None, last: int | None = None) -> int:
                    return int(scores(frame, last).argmax().item())

                return act_after

            def act_scripted(frame: np.ndarray, step: int | None = None, last: int | None = None) -> int:
                with torch.no_grad():
                    return int(scripted(torch.from_numpy(np.ascontiguousarray(frame))).item())

            return act_scripted
        up, down = vertical_moves(info.get("action_names", ()))

        def act_level(frame: np.ndarray, step: int | None = None, last: int | None = None) -> int:
            return level_action(scores(frame, last), step, climb, up, down)

        return act_level
    from training.checkpoint import load_policy_network, read_learner_file
    from training.config import TrainConfig

    config = TrainConfig.from_dict(json.loads(read_learner_file(path)["config"]))
    net = load_policy_network(path, config)
    net.eval()

    def act_network(frame: np.ndarray, step: int | None = None, last: int | None = None) -> int:
        with torch.no_grad():
            q = net.q_values(torch.from_numpy(np.ascontiguousarray(frame)).unsqueeze(0),
                             last_input(last, net.num_actions).reshape(1) if net.last_move else None)
        return int(q.argmax(dim=1).item())

    return act_network


def _is_torchscript(path: Path) -> bool:
    """Whether ``path`` is a TorchScript archive (a zip with compiled code) rather than a learner checkpoint."""
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as archive:
        return any(name.endswith("/constants.pkl") for name in archive.namelist())


class Agent:
    """Subscribes to its UAV's observations, answers each with an action, until the world goes silent."""

    def __init__(self, cfg: AgentConfig, announce: Callable[[str], None] = print) -> None:
        self.cfg = cfg
        self.announce = announce
        self.policy = Policy(cfg)
        self.stats = AgentStats()
        self._stop = threading.Event()
        self._inbox: queue.Queue = queue.Queue()
        self.intakes: dict[int, Any] = {}
        """Per UAV, the intake of its observation key while it runs (its counts say what it dropped and why)."""

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> AgentStats:
        import zenoh

        from swarm.fabric import codec, keyspace, open_session

        cfg = self.cfg
        uavs = list(range(cfg.num_uavs)) if cfg.central else [cfg.uav]
        stream_id = codec.new_stream_id()
        seq = 0
        with open_session(cfg.role, cfg.run, list(cfg.connect), cfg.creds_dir) as session:
            intakes = self.intakes = {i: codec.observation_intake(cfg.run, once_per_step=True) for i in uavs}
            subs = [
                session.declare_subscriber(
                    keyspace.obs_key(cfg.run, i), intakes[i].callback(lambda m, i=i: self._inbox.put((i, m)))
                )
                for i in uavs
            ]
            pubs = {
                i: session.declare_publisher(
                    keyspace.action_key(cfg.run, i), congestion_control=zenoh.CongestionControl.BLOCK, express=True
                )
                for i in uavs
            }
            tokens = [session.liveliness().declare_token(keyspace.presence_key(cfg.run, i)) for i in uavs]
            self.announce(
                f"ready: agent {cfg.role} run={cfg.run} mode={cfg.mode}"
                + (" resumed from checkpoint" if self.policy.resumed else "")
            )
            try:
                self._loop(pubs, stream_id, seq, codec)
            finally:
                self.stats.dropped = sum(intake.counts.dropped for intake in intakes.values())
                self.stats.restarts_seen = sum(intake.counts.restarts for intake in intakes.values())
                self.stats.repeats = sum(intake.counts.repeats for intake in intakes.values())
                self.stats.resumes = self.policy.resumes
                self.policy.close()
                for token in tokens:
                    token.undeclare()
                for sub in subs:
                    sub.undeclare()
        return self.stats

    def _loop(self, pubs, stream_id: int, seq: int, codec) -> None:
        from swarm.fabric import wait_matched

        cfg = self.cfg
        last_seen = time.monotonic()
        slots = {i: k for k, i in enumerate(sorted(pubs))}
        gather = StepGather(sorted(pubs))
        while not self._stop.is_set():
            try:
                uav, msg = self._inbox.get(timeout=0.05)
            except queue.Empty:
                ready = gather.overdue()
                if not ready and time.monotonic() - last_seen > cfg.world_timeout_s:
                    raise WorldSilent(
                        f"agent {cfg.role}: no observation from the world for {cfg.world_timeout_s:g} s; giving up"
                    ) from None
            else:
                last_seen = time.monotonic()
                ready = gather.add(uav, msg)
            for uav, msg in ready:
                self.stats.observations += 1
                first = msg.step == 0
                if first:
                    self.stats.episodes += 1
                frame = np.array(msg.frame)  # the decoded frame is a read-only view of the message
                action = self.policy.act(
                    slots[uav], frame, msg.reward, msg.terminated, msg.truncated, first, msg.run_step,
                    key=(msg.stream, msg.episode, msg.step), applied=msg.applied, resent=msg.resent,
                )
                gather.answered(uav, msg, action is not None)
                if action is None:
                    continue
                seq += 1
                wait_matched(pubs[uav], 5.0, self._stop.is_set)
                pubs[uav].put(
                    codec.encode_action(codec.Action(cfg.run, stream_id, msg.episode, msg.step, seq, action))
                )
                self.stats.actions += 1
                self.policy.after_action()


class StepGather:
    """Hands over a step's observations in UAV order, once every UAV expected at that step has sent one.

    Zenoh calls back each subscriber on its own thread, so observations of different UAVs can arrive in
    any order; a learner acting for several UAVs (the shared policy) must see them in the order the
    in-process trainer does. A single UAV's agent passes every observation straight through.
    """

    def __init__(self, uavs: list[int], patience_s: float = 2.0) -> None:
        self.uavs = uavs
        self.patience_s = patience_s
        self._waiting: dict[tuple[int, int, int], dict[int, Any]] = {}
        self._since: dict[tuple[int, int, int], float] = {}
        self._expected: dict[tuple[int, int, int], set[int]] = {}

    def add(self, uav: int, msg: Any) -> list[tuple[int, Any]]:
        if len(self.uavs) == 1:
            return [(uav, msg)]
        key = (msg.stream, msg.episode, msg.step)
        self._waiting.setdefault(key, {})[uav] = msg
        self._since.setdefault(key, time.monotonic())
        expected = set(self.uavs) if msg.step == 0 else self._expected.get(key, set(self.uavs))
        if expected <= set(self._waiting[key]):
            return self._release(key)
        return []

    def answered(self, uav: int, msg: Any, continues: bool) -> None:
        """Record that this UAV expects an observation at the next step (it acted) or not (it ended)."""
        if len(self.uavs) == 1:
            return
        following = (msg.stream, msg.episode, msg.step + 1)
        expected = self._expected.setdefault(following, set())
        if continues:
            expected.add(uav)

    def overdue(self) -> list[tuple[int, Any]]:
        """Steps waited on longer than the patience (a UAV's observation was lost): released as they are."""
        now = time.monotonic()
        out: list[tuple[int, Any]] = []
        for key in sorted(k for k, t in self._since.items() if now - t > self.patience_s):
            out.extend(self._release(key))
        return out

    def _release(self, key: tuple[int, int, int]) -> list[tuple[int, Any]]:
        msgs = self._waiting.pop(key, {})
        self._since.pop(key, None)
        self._expected.pop(key, None)
        return sorted(msgs.items())
