"""A learner (network, target network, optimiser, replay, generators) and the UAV streams that drive it.

The same code runs in the in-process trainer and in an agent process: both feed each UAV's observations to
``UavStream.step`` and send back the action it returns, so one seed gives the same actions in both.

The schedules (epsilon, learning starts, updates, target copies) run on environment steps: each
observation carries ``env_step``, the number of world steps taken in the run so far. A learner whose UAV
ended its episode early sees no observation until the next episode starts; it then catches up on the
updates and target copies those steps were due, in order, so every learner updates once every
``train_every`` environment steps whether its UAV flies or not. A shared learner (SP) counts each
environment step once, however many UAVs it acts for.

Pipelining (``update_lag`` >= 1): the updates due after an action are sampled from the replay at once, on
the caller's thread and with the learner's generator (so every draw happens in the same order as inline),
and computed on the learner's ``UpdateWorker`` thread, in order, while the world steps. Acting uses a copy
of the online network published after each update: the action of world step s uses the copy left by the
last update of tick s - update_lag or earlier, and waits for that update if it is still running. Which
weights act at which step is thus fixed by the steps, not by the timing, so neither the update thread's
scheduling priority (``update_priority``) nor when the caller runs the updates due changes the run. An agent
process (and the pipelined trainer) asks ``UavStream.step`` to leave them (``defer_updates``) and runs them with
``Learner.run_due`` once its action is published: the replay is then sampled off the path from frame to
action, in the same order.

Staggered updates (``update_stagger``): learner i updates at the steps t where t + i is a multiple of
``train_every`` (``update_offset``), so that the learners of an IP run do not all update at the same steps.

Losses:

- ``dqn`` and ``duel``: Huber loss between Q(s, a) and R + gamma^k max_a' Q_target(s', a').
- ``c51-duel``: cross-entropy between the online distribution of (s, a) and the target distribution
  R + gamma^k Z_target(s', a*), a* = argmax_a' E[Z_target(s', a')], projected onto the support
  (``project_distribution``).
"""

from __future__ import annotations

import copy
import json
import os
import sys
import threading
from collections import deque

import numpy as np
import torch
import torch.nn.functional as F

from swarm.fabric.actions import N_ACTIONS
from training.config import TrainConfig
from training.networks import (
    FRAME_SHAPE,
    LAST_NONE,
    PACKED_FRAME_BYTES,
    QNetwork,
    last_moves,
    pack_frames,
    unpack_frames,
)
from training.projection import project_distribution
from training.replay import Batch, ReplayBuffer
from training.schedules import linear_epsilon

CHECKPOINT_FORMAT = "uav-swarm-learner"
CHECKPOINT_VERSION = 1
LOW_PRIORITY_NICE = 10
"""How much nicer than its process a pipelined learner's update thread runs with ``update_priority = "low"``."""


def update_offset(config: TrainConfig, index: int) -> int:
    """The step offset of learner ``index``'s updates: ``index`` modulo ``train_every`` where ``update_stagger``
    is on, else 0 (every learner at the multiples of ``train_every``)."""
    return index % config.train_every if config.update_stagger else 0


class Learner:
    """One policy and everything it learns with; fed by ``num_streams`` UAV streams (1 for IP, N for SP).

    ``offset``: it updates at the environment steps t >= ``learning_starts`` where t + ``offset`` is a multiple
    of ``train_every`` (``update_offset``; 0 unless updates are staggered).
    """

    def __init__(self, config: TrainConfig, seed: int, *, num_streams: int = 1, offset: int = 0) -> None:
        self.config = config
        self.seed = seed
        self.offset = offset
        self.rng = np.random.default_rng(seed)
        """Draws exploration and replay samples."""
        self.torch_generator = torch.Generator().manual_seed(seed)
        """Draws the initial network weights."""
        self.augment_rng = np.random.default_rng([seed, 1])
        """Draws the shifts of ``augment = "shift"`` (its own stream: replay samples stay those of no augmentation)."""
        self.online = self._network()
        self.target = self._network()
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=config.learning_rate, eps=config.adam_eps)
        # Frames are stored packed (training.networks.pack_frames): the torso reads them without a shuffle.
        self.replay = ReplayBuffer(
            config.buffer_size,
            gamma=config.gamma,
            n_step=config.n_step,
            num_streams=num_streams,
            frame_shape=(PACKED_FRAME_BYTES,),
        )
        self.clock = 0
        """Environment steps completed so far: the time of every schedule."""
        self.transitions = 0
        """Transitions acted on so far, over every stream."""
        self.updates = 0
        """Gradient updates done so far."""
        self.last_loss = float("nan")
        self._replay_ready = False
        self._due = 0
        """Environment steps whose updates a deferred ``UavStream.step`` left for ``run_due``."""
        self.streams = [UavStream(self, index) for index in range(num_streams)]
        self.prior: QNetwork | None = None
        """The network the run started from, frozen (``start_from``), where an option follows it
        (``prior_weight``, ``guide_steps``, ``refit_steps``); None otherwise."""
        self.worker = UpdateWorker(self) if config.update_lag else None
        """Runs the updates of a pipelined learner (``update_lag`` >= 1); None: updates run inline."""

    @property
    def follows_prior(self) -> bool:
        """Whether an option of the config follows the starting network (so it is kept, frozen)."""
        c = self.config
        return bool(c.prior_weight or c.guide_steps or c.refit_steps)

    def start_from(self, network: QNetwork) -> None:
        """Begin from ``network``'s weights (online and target alike, and the frozen prior where one is kept).
        Called on a new run only: a resumed one has them all in its checkpoint."""
        if self.worker is not None:
            self.worker.drain()
        self.online.load_state_dict(network.state_dict())
        self.target.load_state_dict(network.state_dict())
        if self.follows_prior:
            self.prior = self._network()
            self.prior.load_state_dict(network.state_dict())
            self.prior.requires_grad_(False)
        if self.worker is not None:
            self.worker.restore(None, self.clock)

    def prior_weight_at(self, env_step: int) -> float:
        """``prior_weight`` at ``env_step``, falling linearly to 0 over ``prior_decay_steps``."""
        c = self.config
        if not c.prior_decay_steps:
            return c.prior_weight
        return c.prior_weight * max(0.0, 1.0 - env_step / c.prior_decay_steps)

    def guided_span(self, env_step: int) -> float:
        """Steps at the start of an episode that the prior flies at ``env_step`` (``guide_steps``, falling)."""
        c = self.config
        return c.guide_steps * max(0.0, 1.0 - env_step / c.guide_decay_steps)

    def _network(self) -> QNetwork:
        c = self.config
        return QNetwork(c.algo, num_atoms=c.num_atoms, v_min=c.v_min, v_max=c.v_max,
                        last_move=c.last_move_input, generator=self.torch_generator)

    @property
    def epsilon(self) -> float:
        return self.epsilon_at(self.clock)

    def epsilon_at(self, env_step: int) -> float:
        c = self.config
        return linear_epsilon(env_step, c.epsilon_start, c.epsilon_final, c.epsilon_decay_steps)

    def greedy_action(self, frame: np.ndarray, network: QNetwork | None = None, last: int = LAST_NONE) -> int:
        """argmax_a Q(frame, a) of ``network`` (default: the online network); ``last``, the move made before the
        frame, for a network that takes it."""
        network = network or self.online
        with torch.no_grad():
            q = network.q_values(torch.from_numpy(np.ascontiguousarray(frame)).unsqueeze(0),
                                 last_moves([last]) if network.last_move else None)
        return int(q.argmax(dim=1).item())

    def acting_network(self, env_step: int) -> QNetwork:
        """The network that acts at world step ``env_step``: the online one, or a pipelined learner's copy."""
        if self.worker is None:
            return self.online
        network, loss = self.worker.acting(env_step - self.config.update_lag)
        if loss is not None:
            self.last_loss = loss
        return network

    def explore_or_exploit(self, frame: np.ndarray, env_step: int, episode_step: int = 0,
                           last: int = LAST_NONE) -> int:
        """An epsilon-greedy action at ``env_step``; one uniform draw always, a second only when exploring.
        Within the guided span (``guide_steps``) of the episode, ``episode_step`` steps in, the prior's greedy
        move instead (after the same draw). ``last``: the move made before ``frame`` (``LAST_NONE``: none)."""
        explore = self.rng.random() < self.epsilon_at(max(env_step, self.clock))
        if self.prior is not None and episode_step < self.guided_span(env_step):
            return self.greedy_action(frame, self.prior, last)
        if explore:
            return int(self.rng.integers(N_ACTIONS))
        return self.greedy_action(frame, self.acting_network(env_step), last)

    def advance_clock(self, env_steps_done: int) -> None:
        """Run (or, pipelined, start) the updates and target copies due up to ``env_steps_done`` steps, in order."""
        c = self.config
        for tick in range(self.clock + 1, env_steps_done + 1):
            batch = None
            due = (tick + self.offset) % c.train_every == 0
            if tick >= c.learning_starts and due and self._replay_can_sample():
                batch = self.replay.sample(c.batch_size, self.rng)
            copy_target = tick % c.target_update_every == 0
            if self.worker is not None:
                if batch is not None or copy_target:
                    self.worker.submit(tick, batch, copy_target)
                    self.updates += batch is not None
            else:
                if batch is not None:
                    self.last_loss = self.update(batch, tick)
                if copy_target:
                    self.target.load_state_dict(self.online.state_dict())
        self.clock = max(self.clock, env_steps_done)
        if self.worker is not None:  # this step's actions are out (a shared learner's other UAVs act at clock - 1)
            self.worker.advance_floor(self.clock - 1 - c.update_lag)

    def run_due(self) -> None:
        """Run (or start) the updates a deferred ``UavStream.step`` left; nothing if none are due."""
        if self._due > self.clock:
            self.advance_clock(self._due)

    def _replay_can_sample(self) -> bool:
        # A full scan, but only until the replay first holds a complete transition: it always will after.
        self._replay_ready = self._replay_ready or self.replay.can_sample()
        return self._replay_ready

    def update(self, batch: Batch, tick: int = 0) -> float:
        """One gradient step on ``batch`` (due at environment step ``tick``), counted; returns the loss."""
        loss = self.gradient_step(batch, tick)
        self.updates += 1
        return loss

    def augmented(self, packed: np.ndarray) -> torch.Tensor:
        """Packed frames as an update learns from them: shifted as ``augment`` says (its own generator)."""
        if self.config.augment == "none":
            return torch.from_numpy(packed)
        return torch.from_numpy(random_shift(packed, self.config.augment_pad, self.augment_rng,
                                             vertical=self.config.augment == "vshift"))

    def gradient_step(self, batch: Batch, tick: int = 0) -> float:
        """One gradient step of the online network on ``batch`` (random shifts drawn here), due at environment
        step ``tick`` (the time of the ``prior_weight`` and ``refit_steps`` schedules); returns the loss."""
        frames, next_frames = self.augmented(batch.frames), self.augmented(batch.next_frames)
        actions = torch.from_numpy(batch.actions)
        returns = torch.from_numpy(batch.returns)
        discounts = torch.from_numpy(batch.discounts)
        rows = torch.arange(actions.shape[0])
        refit = self.prior is not None and tick < self.config.refit_steps
        lasts = next_lasts = None
        if self.online.last_move:  # the moves made before each frame, as the replay keeps them
            lasts, next_lasts = torch.from_numpy(batch.lasts), torch.from_numpy(batch.next_lasts)
        out = self.online(frames, lasts)
        if self.online.distributional:
            with torch.no_grad():
                next_probs = self.target(next_frames, next_lasts).exp()
                if refit:  # the starting policy's next move: its own returns are fitted first
                    best = self.prior.q_values(next_frames, next_lasts).argmax(dim=1)
                else:
                    best = (next_probs * self.target.support).sum(dim=-1).argmax(dim=1)
                target = project_distribution(next_probs[rows, best], returns, discounts, self.target.support)
            loss = -(target * out[rows, actions]).sum(dim=-1).mean()
            q = self.online.expected_q(out)
        else:
            with torch.no_grad():
                next_q = self.target(next_frames, next_lasts)
                if refit:
                    best = self.prior.q_values(next_frames, next_lasts).argmax(dim=1)
                    following = next_q[rows, best]
                else:
                    following = next_q.max(dim=1).values
                target = returns + discounts * following
            loss = F.smooth_l1_loss(out[rows, actions], target)
            q = out
        weight = self.prior_weight_at(tick) if self.prior is not None else 0.0
        if weight > 0:
            loss = loss + weight * margin_loss(q, self.prior.q_values(frames, lasts).argmax(dim=1),
                                               self.config.prior_margin)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return float(loss.item())

    def state_dict(self) -> dict:
        """Everything needed to continue exactly, except the replay's frames (see training.checkpoint).

        A pipelined learner first finishes the updates it has started, and adds the acting copies that later
        steps will still act with.
        """
        self.run_due()
        extra = {}
        if self.worker is not None:
            self.worker.drain()
            extra["acting"] = self.worker.acting_state(self.clock - self.config.update_lag)
        replay = self.replay.state_dict()
        return extra | {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "algo": self.config.algo,
            "config": json.dumps(self.config.to_dict(), sort_keys=True),
            "seed": self.seed,
            "clock": self.clock,
            "transitions": self.transitions,
            "updates": self.updates,
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            **({"prior": self.prior.state_dict()} if self.prior is not None else {}),
            "optimizer": self.optimizer.state_dict(),
            "numpy_rng": json.dumps(self.rng.bit_generator.state),
            "torch_rng": self.torch_generator.get_state(),
            "augment_rng": json.dumps(self.augment_rng.bit_generator.state),
            "streams": json.dumps([s.state_dict() for s in self.streams]),
            "replay_scalars": json.dumps({k: v for k, v in replay.items() if not isinstance(v, np.ndarray)}),
            "replay_arrays": {k: torch.from_numpy(v) for k, v in replay.items() if isinstance(v, np.ndarray)},
        }

    def load_state_dict(self, state: dict) -> None:
        if self.worker is not None:
            self.worker.drain()
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        if self.follows_prior:
            if "prior" not in state:
                raise KeyError("prior: the checkpoint keeps no starting network, which this config follows")
            self.prior = self._network()
            self.prior.load_state_dict(state["prior"])
            self.prior.requires_grad_(False)
        self.optimizer.load_state_dict(state["optimizer"])
        self.rng.bit_generator.state = json.loads(state["numpy_rng"])
        self.torch_generator.set_state(state["torch_rng"])
        if "augment_rng" in state:  # checkpoints written before augmentation existed have none (and used none)
            self.augment_rng.bit_generator.state = json.loads(state["augment_rng"])
        self.clock = int(state["clock"])
        self.transitions = int(state["transitions"])
        self.updates = int(state["updates"])
        for stream, stream_state in zip(self.streams, json.loads(state["streams"]), strict=True):
            stream.load_state_dict(stream_state)
        replay = json.loads(state["replay_scalars"])
        replay.update({k: v.numpy() for k, v in state["replay_arrays"].items()})
        self.replay.load_state_dict(replay)
        if self.worker is not None:
            self.worker.restore(state.get("acting"), self.clock)

    def close(self) -> None:
        """Finish the updates started and stop the update thread (a pipelined learner); idempotent."""
        if self.worker is not None:
            self.worker.close()


class UpdateWorker:
    """The update thread of a pipelined learner, and the acting copies of the online network it publishes.

    Jobs (an update's batch and whether the target network is copied after it) run one at a time in the order
    submitted, so the online network, the target network, the optimiser and the augmentation generator go
    through exactly the states they would inline. After each update the online weights are copied into a
    spare acting network, published with the update's tick; ``acting(tick)`` returns the copy of the last
    update at ``tick`` or before, waiting for it if needed. A copy is reused only once a later one acts, so
    the thread never writes a network that may be acting.
    """

    def __init__(self, learner: Learner) -> None:
        self.learner = learner
        self._lock = threading.Condition()
        self._jobs: deque[tuple[int, Batch | None, bool]] = deque()
        self._busy = False
        self._running_tick = -1
        self._floor = -1
        """No step will act with an update older than this tick: older copies but the last can be reused."""
        self._closed = False
        self._error: BaseException | None = None
        self._spare: list[QNetwork] = []
        self._published: deque[tuple[int, QNetwork, float | None]] = deque([(-1, self._copy_of_online(), None)])
        """(tick, acting copy, loss) of each update since the one acting now, oldest first."""
        self.native_id: int | None = None
        """The update thread's id in the kernel (its /proc/self/task entry), once it runs."""
        self.priority = "normal"
        """The priority the update thread runs at: ``update_priority``'s, or ``normal`` where it could not be set."""
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"learner-{learner.seed}-updates", daemon=True)
        self._thread.start()

    def wait_started(self, timeout_s: float = 10.0) -> bool:
        """Wait until the update thread runs with its priority set; False if it did not within ``timeout_s``."""
        return self._started.wait(timeout_s)

    def _set_priority(self) -> None:
        """Lower the calling thread's (the update thread's) priority as ``update_priority`` says, on Linux.

        Linux schedules threads, not processes: the nice value and policy set here are this thread's alone
        (threads it starts would inherit them). Elsewhere the setting is ignored.
        """
        self.native_id = threading.get_native_id()
        wanted = self.learner.config.update_priority
        if wanted == "normal" or not sys.platform.startswith("linux"):
            return
        try:
            if wanted == "idle":
                os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            else:
                nice = os.getpriority(os.PRIO_PROCESS, self.native_id)
                os.setpriority(os.PRIO_PROCESS, self.native_id, min(19, nice + LOW_PRIORITY_NICE))
        except (OSError, AttributeError):  # not permitted here: the thread runs at the process's priority
            return
        self.priority = wanted

    def submit(self, tick: int, batch: Batch | None, copy_target: bool) -> None:
        with self._lock:
            self._raise()
            if self._closed:
                raise RuntimeError("the learner's update thread is closed")
            self._jobs.append((tick, batch, copy_target))
            self._lock.notify_all()

    def acting(self, tick: int) -> tuple[QNetwork, float | None]:
        """The acting copy left by the last update at ``tick`` or before, and that update's loss (None: none)."""
        with self._lock:
            while self._pending_through(tick):
                self._raise()
                self._lock.wait()
            self._raise()
            self._floor = max(self._floor, tick)
            self._prune()
            _, network, loss = self._published[0]
            return network, loss

    def advance_floor(self, tick: int) -> None:
        """No later step acts with an update older than ``tick``; call only once no acting copy is in use."""
        with self._lock:
            self._floor = max(self._floor, tick)
            self._prune()

    def _prune(self) -> None:
        while len(self._published) > 1 and self._published[1][0] <= self._floor:
            self._spare.append(self._published.popleft()[1])

    def drain(self) -> None:
        """Wait until every submitted job has run."""
        with self._lock:
            while self._jobs or self._busy:
                self._raise()
                self._lock.wait()
            self._raise()

    def acting_state(self, tick: int) -> list[dict]:
        """The acting copies steps from ``tick`` on will use (call after ``drain``), for a checkpoint."""
        with self._lock:
            keep = [entry for entry in self._published if entry[0] > tick]
            older = [entry for entry in self._published if entry[0] <= tick]
            if older:
                keep.insert(0, older[-1])
            return [{"tick": t, "loss": loss, "online": net.state_dict()} for t, net, loss in keep]

    def restore(self, saved: list[dict] | None, clock: int) -> None:
        """Acting copies from a checkpoint; without any (an inline learner's), the online network acts from now."""
        with self._lock:
            self._spare.extend(net for _, net, _ in self._published)
            self._published.clear()
            if not saved:
                self._published.append((-1, self._copy_of_online(), None))
                return
            for entry in saved:
                network = self._spare.pop() if self._spare else copy.deepcopy(self.learner.online)
                network.load_state_dict(entry["online"])
                loss = entry["loss"]
                self._published.append((int(entry["tick"]), network, None if loss is None else float(loss)))

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify_all()
        self._thread.join()

    def _pending_through(self, tick: int) -> bool:
        return bool(self._jobs and self._jobs[0][0] <= tick) or (self._busy and self._running_tick <= tick)

    def _copy_of_online(self) -> QNetwork:
        network = copy.deepcopy(self.learner.online)
        network.requires_grad_(False)
        return network

    def _raise(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"the learner's update thread failed: {self._error!r}") from self._error

    def _run(self) -> None:
        learner = self.learner
        self._set_priority()
        self._started.set()
        while True:
            with self._lock:
                while not self._jobs and not self._closed:
                    self._lock.wait()
                if not self._jobs:
                    return
                tick, batch, copy_target = self._jobs.popleft()
                self._busy, self._running_tick = True, tick
                network = self._spare.pop() if self._spare else None
            try:
                loss = None
                if batch is not None:
                    loss = learner.gradient_step(batch, tick)
                    if network is None:
                        network = self._copy_of_online()
                    else:
                        with torch.no_grad():
                            for mine, theirs in zip(network.parameters(), learner.online.parameters(), strict=True):
                                mine.copy_(theirs)
                if copy_target:
                    learner.target.load_state_dict(learner.online.state_dict())
            except BaseException as exc:  # handed to the thread that waits next
                with self._lock:
                    self._error, self._busy = exc, False
                    self._lock.notify_all()
                return
            with self._lock:
                if batch is not None:
                    self._published.append((tick, network, loss))
                    self._prune()
                elif network is not None:
                    self._spare.append(network)
                self._busy = False
                self._lock.notify_all()


def margin_loss(q: torch.Tensor, expert: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's large-margin loss: mean over rows of max_a [Q(s, a) + margin (a != a_E)] - Q(s, a_E); 0 where
    the expert's move ``a_E`` already leads every other by ``margin``."""
    rows = torch.arange(q.shape[0])
    margins = torch.full_like(q, float(margin))
    margins[rows, expert] = 0.0
    return ((q + margins).max(dim=1).values - q[rows, expert]).mean()


def random_shift(packed: np.ndarray, pad: int, rng: np.random.Generator, *, vertical: bool = False) -> np.ndarray:
    """DrQ's random shift of packed frames (B, 21168) -> uint8 frames (B, 84, 84, 3), one offset per frame.

    Each frame is padded by ``pad`` pixels (edge pixels repeated) and cropped back at an offset drawn
    uniformly in -pad..pad on each axis: the scene moves by up to ``pad`` pixels, its content stays. With
    ``vertical`` it moves up or down only (one offset drawn per frame): every column keeps its bearing.
    """
    frames = unpack_frames(packed)
    if pad == 0:
        return frames
    out = np.empty_like(frames)
    if vertical:
        padded = np.pad(frames, ((0, 0), (pad, pad), (0, 0), (0, 0)), mode="edge")
        for i, dy in enumerate(rng.integers(0, 2 * pad + 1, size=len(frames))):
            out[i] = padded[i, dy : dy + FRAME_SHAPE[0]]
        return out
    padded = np.pad(frames, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = rng.integers(0, 2 * pad + 1, size=(len(frames), 2))
    for i, (dy, dx) in enumerate(offsets):
        out[i] = padded[i, dy : dy + FRAME_SHAPE[0], dx : dx + FRAME_SHAPE[1]]
    return out


class UavStream:
    """One UAV's view of a learner: frames, rewards and episode ends in, actions out.

    ``step`` is the only call an agent needs. Its fixed order (record the outcome, act, store the frame with
    its action, run the updates due) is what makes an agent process and the in-process trainer produce the
    same actions.
    """

    def __init__(self, learner: Learner, index: int) -> None:
        self.learner = learner
        self.index = index
        self.in_episode = False
        self.episode_step = 0
        """Actions this stream has taken since its episode's first frame (the time of ``guide_steps``)."""

    def step(
        self,
        frame: np.ndarray,
        reward: float,
        terminated: bool,
        truncated: bool,
        first: bool,
        env_step: int,
        *,
        applied: int | None = None,
        origin: tuple[int, int, int] | None = None,
        defer_updates: bool = False,
    ) -> int | None:
        """Take the UAV's latest observation and return its next action, or None once its episode is over.

        ``first`` marks the first frame of an episode (its reward and flags are ignored). Otherwise ``reward``,
        ``terminated`` and ``truncated`` are what the UAV's last action led to, and ``frame`` is what it
        sees now (the real last frame when the episode just ended). ``env_step`` is the number of world
        steps taken in the run before this observation (the action returned is for world step ``env_step``).
        ``applied`` is the action the world applied at the last step where it says so (it replaces the one
        this stream chose, in the replay); ``origin`` tags the stored frame with (world stream, episode, step).
        A step both terminated and truncated counts as terminated.

        ``defer_updates``: the updates due after this action (their replay samples, drawn with the learner's
        generator) are left for ``Learner.run_due``, which the caller runs once the action is out; the next
        ``step`` of any of the learner's streams runs them first if the caller did not, so the draws come in
        the same order either way.
        """
        learner, replay, stream = self.learner, self.learner.replay, self.index
        learner.run_due()
        if terminated:
            truncated = False
        if first:
            replay.begin_episode(stream)
            self.in_episode = True
            self.episode_step = 0
        else:
            if not self.in_episode:
                raise ValueError(f"stream {stream}: an outcome arrived outside an episode (first frame missing)")
            scaled = (float(reward) - learner.config.step_cost) * learner.config.reward_scale
            replay.record_outcome(stream, scaled, bool(terminated), bool(truncated), applied=applied)
            if truncated and not terminated:
                replay.add_final_frame(stream, pack_frames(frame))
            if terminated or truncated:
                self.in_episode = False
                return None
        action = learner.explore_or_exploit(frame, env_step, self.episode_step, replay.before(stream))
        self.episode_step += 1
        replay.add(stream, pack_frames(frame), action, origin=origin)
        learner.transitions += 1
        if defer_updates:
            learner._due = max(learner._due, env_step + 1)
        else:
            learner.advance_clock(env_step + 1)
        return action

    def cut(self) -> None:
        """The outcome of this stream's last action is lost (a gap in the steps, a rejoin): end its chain there.

        The next ``step`` must then be a ``first`` one: it starts a new chain, within the same episode.
        """
        self.learner.replay.cut(self.index)
        self.in_episode = False

    def state_dict(self) -> dict:
        return {"in_episode": self.in_episode, "episode_step": self.episode_step}

    def load_state_dict(self, state: dict) -> None:
        self.in_episode = bool(state["in_episode"])
        self.episode_step = int(state.get("episode_step", 0))
