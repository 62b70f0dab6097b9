"""The world server: owns the city, publishes each UAV's camera on its own key, steps on their actions.

Lockstep (default): the server publishes step t to every live UAV, each frame as soon as it is rendered
(so agent 0 decides while the camera of UAV 1 renders), then waits for each present agent's action for
step t, up to ``lockstep_timeout_s``. A UAV whose action did not come hovers and ``missed_actions``
counts it; a UAV whose agent is absent (no liveliness token) hovers at once. Real time (``rate_hz``):
the world steps at a fixed rate with each UAV's latest action, hovering those that sent none.

Each observation says which action the world applied to the UAV at the previous step (``applied``), so a
learner stores that one. The frame re-sent to an agent that rejoined is flagged ``resent``. The world
keeps at most the current and the next step's action per UAV: any other (a flood of future steps) is
dropped and counted (``future_actions_dropped``).

Where the world meets the agents: with ``listen`` the world's own session is the run's Zenoh router (the
same authentication and access control as `swarm router`), so a frame goes from the world's process to its
agent's in one hop; without, the world is one more client of a separate router (two hops, for a router on
another host).

The episodes are those of `UavCityEnv` with ``reset(seed=seed)`` first and ``reset()`` after, the
same sequence as the in-process trainer, so the same seeds give the same run.

A world that comes back: with ``state`` the world keeps its checkpoint in one small file (`WorldJournal`), the
counters at the start of the current episode and every step's applied actions since, one line per step written
before that step's frames go out, and with early release one line per early frame (its UAV's action) before it
goes out. Restarted with ``resume='step'`` (training), it resets the episode from its
seed, replays the journal to the step where it died (the same city, starts, target and random state: the env is
deterministic given its reset seed and actions) and sends every UAV of that step its frame again, flagged
``resent``; an agent that already acted on it sends the same action again and stores nothing, one that never got
it stores it as the step that follows its last. A UAV whose early frame of the next step may be out
(the journal holds its action) gets that frame again instead, and its action is taken from the journal.
With ``resume='episode'`` (fly) it starts the next episode. Either
way it says so on its events key (``world_restart``), which a recording keeps.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm.fabric import DEFAULT_ENDPOINT
from world.env import UavCityEnv, episode_seed, make_env
from world.motion import HOVER


@dataclass(frozen=True)
class ServerConfig:
    """What the world server runs, and how it meets the agents."""

    run: str = "default"
    """Run name: the second chunk of every key."""
    scenario: str = "s1"
    """Scenario name or TOML path."""
    seed: int = 0
    """Run seed: episode k is reset with ``episode_seed(seed, k)``, as the in-process trainer does."""
    steps: int | None = None
    """World steps to run before stopping; None runs until stopped."""
    episodes: int | None = None
    """Episodes to run before stopping; None runs until stopped."""
    lockstep_timeout_s: float = 5.0
    """Longest wait for a present agent's action before its UAV hovers for that step."""
    rate_hz: float | None = None
    """Real-time stepping at this rate with the latest actions; None means lockstep."""
    wait_agents_s: float = 30.0
    """Longest wait at start for every agent to be present; then it starts with those present."""
    return_timeout_s: float = 900.0
    """Telemetry mode: longest wait between two episodes for every vehicle to fly back to its start."""
    status_every_s: float = 0.5
    """Period of the status message on swarm/<run>/world/status."""
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    """Endpoints of the separate router the world joins as a client; unused when ``listen`` is set."""
    listen: tuple[str, ...] = ()
    """If set, the world runs the run's router itself in its own session, listening there: its frames reach
    each agent in one hop, and every other role connects to it as an authenticated client under the same
    access control as `swarm router`'s. Empty: the world is a client of the router at ``connect``."""
    gateways: bool = False
    """With ``listen``: the router admits a gateway<i> role per UAV (hardware in the loop)."""
    central: bool = False
    """With ``listen``: the router admits the central role of the shared-policy baseline."""
    linger_s: float = 2.0
    """With ``listen``: how long the router keeps serving once the run is over, so that its clients get the last
    messages (the final status); stopping the world then ends it at once."""
    creds_dir: Path = Path("runs/default/creds")
    """Folder of the run's credentials (the world role's file)."""
    world_overrides: dict[str, Any] = field(default_factory=dict)
    """World config fields to change from the scenario's."""
    trace: Path | None = None
    """If set, a JSON-lines file with every step's actions, rewards and episode ends (for checks and debugging)."""
    pose_source: str = "world"
    """'world': the world moves the UAVs by their actions; 'telemetry': each UAV is where its MAVLink gateway
    says its autopilot flew it (hardware in the loop; needs rate_hz), and cameras render there."""
    render_workers: int = 0
    """Processes that hold a replica of the env and render some of each step's cameras while the server renders
    the others (`world.render_workers`); 0: the server renders every camera. Needs pose_source 'world'."""
    state: Path | None = None
    """If set, the world's checkpoint (`WorldJournal`, JSON lines): rewritten at each episode's start, one line
    appended per step."""
    resume: str | None = None
    """Resume from ``state`` (a world that died): 'step' replays the journal to the step it died at and goes on
    from there (training); 'episode' starts the episode after it (fly). None: a new run (``state`` is replaced)."""
    early_release: bool = True
    """Lockstep: publish a UAV's next frame as soon as its own action is in, where no other UAV can reach its
    camera's view or its contact distance within the step (`world.release`); the frames and outcomes are those of
    strict lockstep; with render workers, UAV i's such frame is drawn by renderer ``i % (render_workers + 1)``.
    False, or with real time or telemetry: every frame waits for the whole step."""

    def __post_init__(self) -> None:
        if self.resume is not None and self.resume not in RESUME_MODES:
            raise ValueError(f"resume={self.resume!r} is unknown: one of {', '.join(RESUME_MODES)} is allowed")
        if self.resume is not None and self.state is None:
            raise ValueError("resume needs state: the world's checkpoint file it resumes from")
        if self.resume == "step" and self.pose_source != "world":
            raise ValueError("resume='step' replays the world's own moves: it needs pose_source='world'")
        if not self.linger_s >= 0:
            raise ValueError(f"linger_s={self.linger_s!r} is out of range: >= 0 is allowed")
        if self.lockstep_timeout_s <= 0:
            raise ValueError(f"lockstep_timeout_s={self.lockstep_timeout_s!r} is out of range: > 0 is allowed")
        if self.rate_hz is not None and not 0 < self.rate_hz <= 1000:
            raise ValueError(f"rate_hz={self.rate_hz!r} is out of range: 0 < rate <= 1000 is allowed")
        if self.pose_source not in ("world", "telemetry"):
            raise ValueError(f"pose_source={self.pose_source!r} is unknown: 'world' or 'telemetry' is allowed")
        if self.pose_source == "telemetry" and self.rate_hz is None:
            raise ValueError("pose_source='telemetry' needs rate_hz: the vehicles fly in real time")
        if isinstance(self.render_workers, bool) or not isinstance(self.render_workers, int) or not (
            0 <= self.render_workers <= 16
        ):
            raise ValueError(f"render_workers={self.render_workers!r} is out of range: an integer in 0..16 is allowed")
        if self.render_workers and self.pose_source != "world":
            raise ValueError("render_workers replicate the world's own moves: they need pose_source='world'")
        for name in ("steps", "episodes"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"{name}={value!r} is out of range: None or an integer >= 1 is allowed")

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["creds_dir"] = str(self.creds_dir)
        out["trace"] = None if self.trace is None else str(self.trace)
        out["state"] = None if self.state is None else str(self.state)
        return out


RESUME_MODES = ("step", "episode")
CARRIED = ("total_steps", "episodes_done", "successes", "missed_actions", "world_restarts")
"""The counters a world's checkpoint carries over a restart."""
TALLIED = ("late_actions", "dropped", "future_actions_dropped", "actions_received")
"""The message counters it carries too, as they were at its episode's start."""


class WorldJournal:
    """The world's checkpoint: one JSON-lines file holding the current episode only.

    Its first line is the episode's start (its index and the run's counters then); each later line one step's
    applied actions and the misses counted at it, and, once the episode is over, its end (before the world
    announces it, so that a restarted world does not announce it twice). A new episode, or a restarted world
    going on with the same one, replaces the file atomically; a step's line is written (one write, to the OS)
    before that step's frames are published, so a world killed at any point left a journal that reaches at least
    every step whose frames it may have sent. A last line cut short is ignored.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._file = None

    def begin(self, episode: int, counters: dict[str, int], steps: list[dict[str, Any]] = ()) -> None:
        """A new journal: the episode's start and, for a world going on with it, the ``steps`` it already took (with
        the ``early`` records of the step it goes on at)."""
        self.close()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        staged = self.path.with_name(f".{self.path.name}.tmp")
        lines = [{"kind": "episode", "episode": episode, **counters}, *steps]
        staged.write_text("".join(json.dumps(line) + "\n" for line in lines))
        os.replace(staged, self.path)
        self._file = open(self.path, "a", buffering=1)  # noqa: SIM115 - closed by close()

    def step(self, episode: int, step: int, actions: dict[str, int], missed: int) -> None:
        self._file.write(json.dumps({"kind": "step", "episode": episode, "step": step, "actions": actions,
                                     "missed": missed}) + "\n")

    def early(self, episode: int, step: int, agent: str, action: int) -> None:
        """UAV ``agent``'s action of a step not yet complete, written before its early frame of the next step goes
        out: a world restarted before the step was complete takes that action again, without asking for it."""
        self._file.write(json.dumps({"kind": "early", "episode": episode, "step": step, "agent": agent,
                                     "action": action}) + "\n")

    def end(self, episode: int, success: bool) -> None:
        self._file.write(json.dumps({"kind": "end", "episode": episode, "success": success}) + "\n")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    @staticmethod
    def read(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any] | None]:
        """(the episode's start, its steps in order, its end or None); ValueError where the file holds no episode
        start."""
        return WorldJournal.load(path)[:3]

    @staticmethod
    def load(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any] | None, list[dict[str, Any]]]:
        """`read`'s three, and the ``early`` records of the step after the last whole one (the actions whose early
        frames may be out), in the order they were written; those of whole steps are part of their step's line."""
        try:
            lines = Path(path).read_text().splitlines()
        except OSError as exc:
            raise ValueError(f"cannot resume the world: its checkpoint {path} is unreadable ({exc})") from None
        records = []
        for line in lines:
            try:
                records.append(json.loads(line))
            except ValueError:
                break  # the last line of a world killed while writing it
        if not records or records[0].get("kind") != "episode":
            raise ValueError(f"cannot resume the world: {path} holds no episode start")
        start = records[0]
        mine = [r for r in records[1:] if r.get("episode") == start["episode"]]
        steps = [r for r in mine if r.get("kind") == "step"]
        for k, record in enumerate(steps):
            if record["step"] != k:
                raise ValueError(f"cannot resume the world: {path} skips from step {k - 1} to {record['step']}")
        ends = [r for r in mine if r.get("kind") == "end"]
        early = [r for r in mine if r.get("kind") == "early" and r.get("step") == len(steps)]
        return start, steps, ends[0] if ends else None, early


@dataclass
class ServerStats:
    """Counters of a world server, published in its status."""

    episode: int = 0
    step: int = 0
    total_steps: int = 0
    episodes_done: int = 0
    successes: int = 0
    missed_actions: int = 0
    late_actions: int = 0
    """Actions that came for another step than the one being waited for (dropped)."""
    dropped: int = 0
    """Action messages that did not decode, or came stale from their sender (dropped)."""
    future_actions_dropped: int = 0
    """Actions for a step beyond the next one (dropped: the world keeps the current and the next step's only)."""
    actions_received: int = 0
    """Action messages that reached the world, taken or dropped (a flood the router drops is not among them)."""
    steps_per_s: float = 0.0
    """Steps per second over the last status period."""
    elapsed_s: float = 0.0
    """Time since the first observation was published."""
    present: list[int] = field(default_factory=list)
    world_restarts: int = 0
    """Times this run's world was restarted from its checkpoint."""
    early_frames: int = 0
    """Frames published before every action of their step had arrived (early release)."""
    lockstep_frames: int = 0
    """Frames of a step published once its every action was in (strict lockstep's way), resets excluded."""
    action_wait_s: float = 0.0
    """Time the world spent blocked waiting for actions (early frames rendered meanwhile not included)."""

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["success_rate"] = self.successes / self.episodes_done if self.episodes_done else None
        frames = self.early_frames + self.lockstep_frames
        out["early_fraction"] = self.early_frames / frames if frames else None
        return out


class ActionBox:
    """Actions received from the agents, keyed by (episode, step) and UAV.

    An action may arrive before the world starts waiting for its step (an agent answers as soon as its
    frame is published), so actions are kept by the step they answer, not only for the awaited one. But
    only for the current step (the one ``open`` names: the world opens a step before publishing its
    frames) and the next one, (episode, step + 1) or (episode + 1, 0): at most three entries per UAV,
    whatever a peer sends. Actions for any later step are dropped and counted in ``future_dropped``.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._by_step: dict[tuple[int, int], dict[int, int]] = {}
        self._done: tuple[int, int] | None = None
        self._current: tuple[int, int] | None = None
        self._latest: dict[int, int] = {}
        self._awaited: tuple[int, int] | None = None
        self.blocked_s = 0.0
        """Time `wait` spent blocked, with no action to hand on (lockstep's idle wait)."""
        self.late = 0
        self.future_dropped = 0

    def open(self, key: tuple[int, int]) -> None:
        """The world is about to publish the frames of step ``key``: it is the current step from now on."""
        with self._cond:
            self._current = key
            for old in [k for k in self._by_step if k < key]:
                del self._by_step[old]

    def _admits(self, key: tuple[int, int]) -> bool:
        current = self._current
        if current is None:
            return key[1] <= 1
        episode, step = current
        return key in (current, (episode, step + 1), (episode + 1, 0))

    def offer(self, uav: int, episode: int, step: int, action: int) -> None:
        with self._cond:
            key = (episode, step)
            if self._done is not None and key <= self._done:
                self._latest[uav] = action
                self.late += 1
                return
            if self._current is not None and key < self._current:
                self._latest[uav] = action  # real time: an answer to a step already ticked is still the latest
                return
            if not self._admits(key):
                self.future_dropped += 1
                return
            self._latest[uav] = action
            self._by_step.setdefault(key, {})[uav] = action
            if self._awaited is None or key == self._awaited:  # an action for a later step wakes no one
                self._cond.notify_all()

    def size(self) -> int:
        """Actions held now, over every step and UAV."""
        with self._cond:
            return sum(len(by_uav) for by_uav in self._by_step.values())

    def wait(
        self, key: tuple[int, int], uavs: Callable[[], set[int]], timeout_s: float,
        arrived: Callable[[dict[int, int]], None] | None = None,
    ) -> dict[int, int]:
        """Actions for step ``key`` from every UAV in ``uavs()`` (re-read on each wake), or what came in time.

        ``arrived``, if given, is called (with the box unlocked) with each action as soon as it is in, and that
        action is the one returned for its UAV, whatever else it sends for the step meanwhile.
        """
        deadline = time.monotonic() + timeout_s
        handed: dict[int, int] = {}
        with self._cond:
            self._awaited = key
            while True:
                got = self._by_step.get(key, {})
                new = {uav: action for uav, action in got.items() if uav not in handed}
                if arrived is not None and new:
                    handed.update(new)
                    self._cond.release()
                    try:
                        arrived(new)
                    finally:
                        self._cond.acquire()
                    continue
                if uavs() <= set(got):
                    break
                now = time.monotonic()
                left = deadline - now
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.05))
                self.blocked_s += time.monotonic() - now
            self._awaited = None
            self._finish(key)
            return {**got, **handed}

    def _finish(self, key: tuple[int, int]) -> None:
        """Forget this step and every earlier one: an action for them from now on is late."""
        self._done = key if self._done is None else max(self._done, key)
        for old in [k for k in self._by_step if k <= self._done]:
            del self._by_step[old]

    def take_latest(self) -> dict[int, int]:
        with self._cond:
            latest, self._latest = self._latest, {}
            return latest

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()


class WorldServer:
    """Runs a `UavCityEnv` for agents on a Zenoh router; `run()` returns when the run ends or `stop()` is called."""

    def __init__(self, config: ServerConfig, announce: Callable[[str], None] = print) -> None:
        self.config = config
        self.announce = announce
        overrides = dict(config.world_overrides)
        if config.pose_source == "telemetry":
            overrides["start_jitter_m"] = 0.0  # the vehicles start where they stand
        self.env: UavCityEnv = make_env(config.scenario, **overrides)
        self._overrides = overrides
        if config.pose_source == "telemetry" and self.env.config.start_region:
            self.env.close()
            raise ValueError("pose_source='telemetry' needs fixed starts: the vehicles fly back to them between "
                             f"episodes, but scenario {self.env.config.scenario!r} draws them from start_region")
        self.stats = ServerStats()
        self.box = ActionBox()
        self._stop = threading.Event()
        self._over = threading.Event()
        """The run is over (its final status is out); with its own router the world may still be serving."""
        self._close = threading.Event()
        self._present: set[int] = set()
        self._present_lock = threading.Lock()
        self._last_obs: dict[int, Any] = {}
        self._obs_seq: dict[int, int] = {}
        self._json_seq: dict[str, int] = {}
        self._republish: set[int] = set()
        self._trace = None
        self._obs_pubs: list[Any] = []
        self._matching: list[bool | None] = []
        """Whether each UAV's observation key has a subscriber, as its publisher's matching listener last said."""
        self._matching_listeners: list[Any] = []
        self._telemetry: dict[int, dict[str, Any]] = {}
        self._telemetry_lock = threading.Lock()
        self._workers = None
        self._ahead: dict[str, tuple] = {}
        """Frames of the coming step a render worker is drawing: how each is to be published."""
        self._journal = WorldJournal(config.state) if config.state is not None else None
        self._tallied = dict.fromkeys(TALLIED, 0)
        """The message counters of the worlds before this one (`_tally`)."""
        self._max_message: int | None = None
        """With the low-latency transport on its router's links: the longest message they carry."""

    def stop(self) -> None:
        """End the run; once it is over (a router world serving its clients a while longer), end that too."""
        if self._stop.is_set() or self._over.is_set():
            self._close.set()
        self._stop.set()
        self.box.wake()

    # --- presence ----------------------------------------------------------------------------------

    def present(self) -> set[int]:
        """UAVs whose agent holds its presence token and whose observation key it is subscribed to.

        The token alone is not enough: the router may pass it on before the agent's subscription, and a
        publisher with no known subscriber drops what it puts.
        """
        with self._present_lock:
            return {i for i in self._present if i < len(self._matching) and self._matching[i]}

    def _watch_matching(self, pubs: list[Any]) -> None:
        """Keep `_matching` up to date from each observation publisher's matching listener (called on every
        change), rather than asking the publisher at every `present`; a change wakes the lockstep wait."""
        with self._present_lock:
            self._matching = [None] * len(pubs)

        def changed(i: int, status: Any) -> None:
            with self._present_lock:
                self._matching[i] = bool(status.matching)
            self.box.wake()

        self._matching_listeners = [pub.declare_matching_listener(lambda status, i=i: changed(i, status))
                                    for i, pub in enumerate(pubs)]
        for i, pub in enumerate(pubs):
            now = bool(pub.matching_status.matching)
            with self._present_lock:
                if self._matching[i] is None:  # else the listener has said since, and said it later than this
                    self._matching[i] = now

    def _on_presence(self, uav: int, alive: bool) -> None:
        with self._present_lock:
            if alive:
                if uav not in self._present:
                    self._republish.add(uav)
                self._present.add(uav)
            else:
                self._present.discard(uav)
        self.box.wake()

    # --- the run -------------------------------------------------------------------------------------

    def _open(self, n: int):
        """The world's session: the run's router itself (``listen``), or a client of a separate one."""
        from swarm.fabric import open_session
        from swarm.fabric.router import RouterConfig, open_router, ready_line
        from swarm.fabric.session import LOWLATENCY_MAX_BYTES, lowlatency_fits

        cfg = self.config
        if not cfg.listen:
            return open_session("world", cfg.run, list(cfg.connect), cfg.creds_dir)
        # Its longest messages are its frames (its JSON messages are a few KB, checked as they go out).
        size = self.env.config.image_size
        self._max_message = LOWLATENCY_MAX_BYTES if lowlatency_fits((size, size, 3)) else None
        router = RouterConfig(run=cfg.run, agents=n, creds_dir=cfg.creds_dir, listen=tuple(cfg.listen),
                              gateways=cfg.gateways, central=cfg.central, lowlatency=self._max_message is not None)
        session, roles = open_router(router)
        self.announce(ready_line("world", router, roles))
        return session

    def _linger(self) -> None:
        """A router world serves its clients up to ``linger_s`` more, or until stopped again."""
        deadline = time.monotonic() + self.config.linger_s
        # Short waits: a stop signal's Python handler runs only when this thread runs again.
        while not self._close.is_set() and time.monotonic() < deadline:
            self._close.wait(min(0.1, max(0.0, deadline - time.monotonic())))

    def run(self, finished: Callable[[ServerStats], None] | None = None) -> ServerStats:
        """Serve the run until it ends or `stop()`; ``finished`` gets the stats once the final status is out."""
        import zenoh

        from swarm.fabric import codec, keyspace

        cfg = self.config
        n = self.env.config.n_uavs
        stream = codec.new_stream_id()
        if cfg.render_workers:
            from world.render_workers import RenderWorkers

            # Started first: they build their replicas while the world waits for its agents.
            self._workers = RenderWorkers(cfg.scenario, self._overrides, cfg.render_workers, self._on_ahead)
        try:
            return self._serve(zenoh, codec, keyspace, n, stream, finished)
        finally:
            if self._workers is not None:
                self._workers.close()
            self.env.close()

    def _serve(self, zenoh, codec, keyspace, n: int, stream: int, finished) -> ServerStats:
        cfg = self.config
        with self._open(n) as session:
            reliable = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
            obs_pubs = [session.declare_publisher(keyspace.obs_key(cfg.run, i), **reliable) for i in range(n)]
            self._obs_pubs = obs_pubs
            self._watch_matching(obs_pubs)
            world_pubs = {
                t: session.declare_publisher(keyspace.world_key(cfg.run, t), **reliable) for t in keyspace.WORLD_TOPICS
            }
            intakes = [codec.action_intake(cfg.run) for _ in range(n)]
            subscribers = []
            for i in range(n):
                deliver = lambda msg, i=i: self.box.offer(i, msg.episode, msg.step, msg.action)  # noqa: E731
                subscribers.append(
                    session.declare_subscriber(keyspace.action_key(cfg.run, i), intakes[i].callback(deliver))
                )
            liveliness = session.liveliness().declare_subscriber(
                keyspace.presence_keyexpr(cfg.run), self._presence_callback(keyspace), history=True
            )
            if cfg.pose_source == "telemetry":
                subscribers += [
                    session.declare_subscriber(keyspace.telemetry_key(cfg.run, i), self._telemetry_callback(i, codec))
                    for i in range(n)
                ]

            def publish_obs(
                i: int, episode: int, step: int, reward: float, term: bool, trunc: bool, frame,
                applied: int | None = None, resent: bool = False, run_step: int | None = None,
            ) -> None:
                # One sequence per key, so that a recorder can count what it never saw on each channel.
                seq = self._obs_seq[i] = self._obs_seq.get(i, 0) + 1
                msg = codec.Observation(
                    cfg.run, stream, episode, step, seq, reward, term, trunc, frame,
                    run_step=self.stats.total_steps if run_step is None else run_step,
                    applied=applied if step > 0 else None, resent=resent,
                )
                self._last_obs[i] = msg
                obs_pubs[i].put(codec.encode_observation(msg))

            def publish_json(topic: str, body: dict[str, Any]) -> None:
                seq = self._json_seq[topic] = self._json_seq.get(topic, 0) + 1
                data = codec.encode_json_message(cfg.run, topic, {**body, "seq": seq, "stream": stream})
                if self._max_message is not None and len(data) > self._max_message:
                    raise RuntimeError(f"a {topic} message of {len(data)} bytes is longer than the router's "
                                       f"low-latency links carry ({self._max_message})")
                world_pubs[topic].put(data)

            # A resumed world goes on with its trace (a step it had written but not journaled comes twice, alike).
            mode = "a" if cfg.resume else "w"
            trace = open(cfg.trace, mode, buffering=1) if cfg.trace is not None else None  # noqa: SIM115
            self._trace = trace
            try:
                self._wait_for_agents(n)
                publish_json("events", {"event": "world_start", "scenario": self.env.config.scenario,
                                        "world_config": self.env.config.to_dict(), "server_config": cfg.to_dict()})
                self._loop(publish_obs, publish_json, intakes)
            finally:
                if self._journal is not None:
                    self._journal.close()
                if trace is not None:
                    trace.close()
                self._tally(intakes)
                publish_json("status", {**self.stats.to_dict(), "state": "stopped"})
                liveliness.undeclare()
                for sub in subscribers:
                    sub.undeclare()
            self._over.set()
            if finished is not None:
                finished(self.stats)
            if cfg.listen:
                self._linger()
        return self.stats

    def _presence_callback(self, keyspace) -> Callable[[Any], None]:
        import zenoh

        def on_token(sample: Any) -> None:
            uav = keyspace.parse_presence_key(str(sample.key_expr), self.config.run)
            if uav is not None and uav < self.env.config.n_uavs:
                self._on_presence(uav, sample.kind == zenoh.SampleKind.PUT)

        return on_token

    def _telemetry_callback(self, uav: int, codec) -> Callable[[Any], None]:
        def on_telemetry(sample: Any) -> None:
            try:
                body = codec.decode_json_message(sample.payload.to_bytes(), run=self.config.run).body
            except codec.DecodeError:
                self.stats.dropped += 1
                return
            with self._telemetry_lock:
                self._telemetry[uav] = body

        return on_telemetry

    def returned(self, episode: int) -> set[int]:
        """UAVs whose gateway reports its vehicle back at its start after ``episode`` (telemetry mode)."""
        with self._telemetry_lock:
            return {i for i, body in self._telemetry.items()
                    if body.get("status") == "returned" and body.get("returned_episode") == episode}

    def _await_return(self, publish_json, episode: int) -> bool:
        """Between two HITL episodes: each gateway, told by the episode_end just published, retraces its vehicle's
        path back to its start; meanwhile the world publishes where the vehicles are at its rate (so that no
        rendered pose jumps), and it resets once every one is back. False if stopped; RuntimeError if a vehicle
        cannot come back (its gateway landed, lost its link or stopped) or ``return_timeout_s`` runs out."""
        cfg, env = self.config, self.env
        n = env.config.n_uavs
        self.announce(f"episode {episode} over: waiting for the {n} vehicles to fly back to their starts")
        start = time.monotonic()
        period = 1.0 / cfg.rate_hz
        next_tick, last_status = start, 0.0
        while not self._stop.is_set():
            publish_json("poses", {**_poses(env, []), "uavs": self._flown_positions(env.possible_agents)})
            if len(self.returned(episode)) == n:
                return True
            with self._telemetry_lock:
                stuck = {i: body.get("status") for i, body in self._telemetry.items()
                         if body.get("status") in ("autopilot_hold", "landing", "landed", "link_lost", "failed",
                                                   "stopped")}
            now = time.monotonic()
            if stuck or now - start > cfg.return_timeout_s:
                back = sorted(self.returned(episode))
                why = f"vehicles {stuck}" if stuck else f"after {cfg.return_timeout_s:g} s only {back} are back"
                raise RuntimeError(f"the vehicles did not all come back to their starts for the next episode: {why}")
            if now - last_status >= cfg.status_every_s:
                publish_json("status", {**self.stats.to_dict(), "state": "returning"})
                last_status = now
            next_tick += period
            self._stop.wait(max(0.0, next_tick - time.monotonic()))
        return False

    def flying(self) -> set[int]:
        """UAVs whose gateway reports its vehicle in the air, following setpoints (telemetry mode)."""
        with self._telemetry_lock:
            return {i for i, body in self._telemetry.items() if body.get("status") in ("flying", "hold")}

    def _flown_positions(self, live: list[str]) -> dict[str, list[float]]:
        """Where each live UAV's autopilot has flown it: its start plus the gateway's offset (world axes)."""
        starts = self.env.config.starts
        out = {}
        with self._telemetry_lock:
            for agent in live:
                i = self.env.possible_agents.index(agent)
                offset = self._telemetry.get(i, {}).get("offset_world_m")
                if offset is not None:
                    out[agent] = [starts[i][0] + offset[0], starts[i][1] + offset[1], offset[2]]
        return out

    def _wait_for_agents(self, n: int) -> None:
        deadline = time.monotonic() + self.config.wait_agents_s

        def waiting() -> bool:
            if len(self.present()) < n:
                return True
            return self.config.pose_source == "telemetry" and len(self.flying()) < n

        while not self._stop.is_set() and waiting() and time.monotonic() < deadline:
            time.sleep(0.01)
        extra = f", vehicles flying={sorted(self.flying())}" if self.config.pose_source == "telemetry" else ""
        self.announce(f"ready: world run={self.config.run} agents present={sorted(self.present())} of {n}{extra}")

    def _loop(self, publish_obs, publish_json, intakes) -> None:
        cfg, env, stats = self.config, self.env, self.stats
        names = env.possible_agents
        index = {a: i for i, a in enumerate(names)}
        episode_rewards = dict.fromkeys(names, 0.0)
        outcomes: dict[str, str] = {}

        def begin(episode: int, first: bool = False) -> None:
            """Reset for ``episode``, checkpoint its start, publish its first frames."""
            env.episode = episode - 1  # reset() counts it up
            observations = self._reset(episode_seed(cfg.seed, episode))
            if first:
                self._republish.clear()  # every agent present now gets these frames
            if self._journal is not None:
                self._tally(intakes)
                self._journal.begin(env.episode, {k: getattr(stats, k) for k in (*CARRIED, *TALLIED)})
            self.box.open((env.episode, 0))
            stats.episode, stats.step = env.episode, 0
            episode_rewards.update(dict.fromkeys(names, 0.0))
            outcomes.clear()
            for agent, frame in observations.items():
                publish_obs(index[agent], env.episode, 0, 0.0, False, False, frame)
            self._publish_ground_truth(publish_json)

        def end_episode() -> bool:
            """The episode is over: count and announce it; whether the run is over too."""
            success = all(outcomes.get(a) == "arrived" for a in names)
            stats.episodes_done += 1
            stats.successes += int(success)
            if self._journal is not None:
                self._journal.end(env.episode, success)
            publish_json("events", {"event": "episode_end", "episode": env.episode, "steps": env.step_count,
                                    "success": success, "outcomes": dict(outcomes),
                                    "reward": float(sum(episode_rewards.values())),
                                    "city_seed": int(env.city_seed)})
            return self._done()

        release = self._early_release()
        resumed = (self._resume(publish_obs, publish_json, index, episode_rewards, outcomes, release)
                   if cfg.resume else None)
        if resumed is None:
            begin(0, first=True)
        elif resumed == "episode_over":
            if end_episode():
                return
            begin(env.episode + 1)
        elif resumed == "next":
            if self._done():
                return
            begin(env.episode + 1, first=True)
        last_status = 0.0
        rate_start, rate_steps = time.monotonic(), 0
        run_start = rate_start
        period = 1.0 / cfg.rate_hz if cfg.rate_hz else None
        next_tick = time.monotonic()
        while not self._stop.is_set():
            live = [index[a] for a in env.agents]
            self._republish_rejoined(publish_obs, live)
            if period is None:
                got = self.box.wait(
                    (env.episode, env.step_count), lambda live=live: self.present() & set(live), cfg.lockstep_timeout_s,
                    None if release is None else functools.partial(self._release_early, release, publish_obs),
                )
            else:
                next_tick += period
                self._stop.wait(max(0.0, next_tick - time.monotonic()))
                got = self.box.take_latest()
            if self._stop.is_set():
                break
            actions = {}
            missed = 0
            for i in live:
                if i in got:
                    actions[names[i]] = got[i]
                else:
                    actions[names[i]] = HOVER
                    missed += 1
            stats.missed_actions += missed
            episode, step = env.episode, env.step_count
            if cfg.pose_source == "telemetry":
                acted, rewards, terms, truncs, infos = env.advance_to(self._flown_positions(env.agents))
            else:
                if self._workers is not None:  # the replicas step (and render) meanwhile
                    self._workers.advance(actions, () if release is None else release.released_at((episode, step)))
                acted, rewards, terms, truncs, infos = env.advance(actions)
            stats.total_steps += 1
            self.box.open((env.episode, env.step_count))
            if self._trace is not None:
                self._trace.write(json.dumps({"episode": episode, "step": step, "actions": actions, "rewards": rewards,
                                              "terminated": terms, "truncated": truncs}) + "\n")
            if self._journal is not None:
                self._journal.step(episode, step, actions, missed)  # before any frame of the step goes out
            pending = acted if release is None else release.check((episode, step), acted, rewards, terms, truncs)
            # Each frame goes out as soon as it is rendered, so that its agent decides while the next renders.
            stats.lockstep_frames += len(pending)
            for agent, frame in self._frames(pending):
                # With poses from telemetry the world applies no action itself: it says none.
                applied = actions[agent] if cfg.pose_source == "world" else None
                publish_obs(index[agent], env.episode, env.step_count, rewards[agent], terms[agent], truncs[agent],
                            frame, applied)
            for agent in acted:
                i = index[agent]
                episode_rewards[agent] += rewards[agent]
                if terms[agent] or truncs[agent]:
                    outcomes[agent] = infos[agent]["outcome"]
                    publish_json("events", {"event": "uav_done", "episode": env.episode, "step": env.step_count,
                                            "uav": i, **_outcome(infos[agent]), "reward": episode_rewards[agent]})
            self._publish_ground_truth(publish_json, acted)
            rate_steps += 1
            stats.step = env.step_count
            if not env.agents:
                if end_episode():
                    break
                if cfg.pose_source == "telemetry":
                    if not self._await_return(publish_json, env.episode):
                        break
                    next_tick = time.monotonic()  # the return took its own time: no burst of steps to catch up
                begin(env.episode + 1)
            elif cfg.steps is not None and stats.total_steps >= cfg.steps:
                break
            now = time.monotonic()
            stats.elapsed_s = now - run_start
            if now - last_status >= cfg.status_every_s:
                stats.steps_per_s = rate_steps / max(now - rate_start, 1e-9)
                rate_start, rate_steps = now, 0
                self._tally(intakes)
                stats.present = sorted(self.present())
                self._count_release(release)
                stats.action_wait_s = self.box.blocked_s
                publish_json("status", {**stats.to_dict(), "state": "running"})
                last_status = now
        if self._workers is not None:
            self._workers.drain()  # the frames the workers still draw go out before the session closes
        self._tally(intakes)
        stats.action_wait_s = self.box.blocked_s
        self._count_release(release)

    def _tally(self, intakes) -> None:
        """The message counters: this process's, on top of what the worlds before it counted (a restarted world's
        checkpoint has them as of its episode's start)."""
        base, stats = self._tallied, self.stats
        stats.late_actions = base["late_actions"] + self.box.late
        stats.future_actions_dropped = base["future_actions_dropped"] + self.box.future_dropped
        stats.dropped = base["dropped"] + sum(intake.counts.dropped for intake in intakes)
        stats.actions_received = base["actions_received"] + sum(intake.counts.received for intake in intakes)

    def _resume(self, publish_obs, publish_json, index, episode_rewards, outcomes, release=None) -> str:
        """Come back from the checkpoint: the counters, then (``resume='step'``) the episode replayed to the step
        where the last world died and that step's frames sent again. Returns 'step' (resumed there), 'episode_over'
        (the replayed episode had ended, its end not yet counted) or 'next' (the next episode is to begin).

        With early release, a UAV whose action of that step the journal holds (its early frame of the next step
        may be out) is not asked again: its action is taken from the journal, and its frame of the next step is
        sent again instead, decided and rendered as before (the decision depends on its own action only)."""
        cfg, env, stats = self.config, self.env, self.stats
        start, steps, ended, early = WorldJournal.load(cfg.state)
        if ended is not None or cfg.resume != "step":
            early = []
        for name in CARRIED:
            setattr(stats, name, int(start.get(name, 0)))
        self._tallied = {name: int(start.get(name, 0)) for name in TALLIED}
        stats.world_restarts += 1
        at_start = {k: getattr(stats, k) for k in CARRIED} | self._tallied
        stats.total_steps += len(steps)
        stats.missed_actions += sum(int(r.get("missed", 0)) for r in steps)
        episode = int(start["episode"])
        if ended is not None:  # over and announced: counted, and the next one begins
            stats.episodes_done += 1
            stats.successes += int(bool(ended.get("success")))
        where = {"event": "world_restart", "restarts": stats.world_restarts, "resume": cfg.resume,
                 "interrupted_episode": episode, "interrupted_step": len(steps)}
        if cfg.resume == "episode" or ended is not None:
            env.episode = episode  # the next one begins
            how = "had ended" if ended is not None else f"was cut at step {len(steps)}"
            self.announce(f"world restart {stats.world_restarts}: episode {episode} {how}; starting episode "
                          f"{episode + 1}")
            publish_json("events", {**where, "episode": episode + 1, "step": 0})
            return "next"
        env.episode = episode - 1
        observations = self._reset(episode_seed(cfg.seed, episode))
        frames = {agent: (0.0, False, False, None, observations[agent]) for agent in observations}
        infos: dict[str, Any] = {}
        for record in steps:
            actions = {agent: int(a) for agent, a in record["actions"].items()}
            if self._workers is not None:
                self._workers.advance(actions)
            acted, rewards, terms, truncs, infos = env.advance(actions)
            if self._workers is not None:
                self._workers.settle(env)
            for agent in acted:
                episode_rewards[agent] += rewards[agent]
                if terms[agent] or truncs[agent]:
                    outcomes[agent] = infos[agent]["outcome"]
            frames = {agent: (rewards[agent], terms[agent], truncs[agent], actions[agent], None) for agent in acted}
        self._journal.begin(env.episode, at_start, [*steps, *early])  # as it was, this restart counted
        stats.episode, stats.step = env.episode, env.step_count
        self.box.open((env.episode, env.step_count))
        self._republish.clear()  # every agent present now gets the frames below
        self.announce(f"world restart {stats.world_restarts}: resumed episode {env.episode} at step "
                      f"{env.step_count}")
        publish_json("events", {**where, "episode": env.episode, "step": env.step_count})
        # The step's frames again, to every UAV that acted at it (those whose episode ended at it too), but the
        # next step's frame to a UAV that already had it early.
        taken = {r["agent"]: int(r["action"]) for r in early if r["agent"] in env.agents}
        if taken and release is None:
            raise RuntimeError(f"cannot resume the world: {cfg.state} holds early frames, and this world releases "
                               "none (run it with early release)")
        key = (env.episode, env.step_count)
        for agent, (reward, term, trunc, applied, frame) in frames.items():
            if agent in taken:
                said = release.decide(key, agent, taken[agent])
                if said is None:
                    raise RuntimeError(f"cannot resume the world: {agent}'s early frame of step {key} is not "
                                       "released again from the same state and action")
                ended_now = said.terminated or said.truncated
                picture = env.observe_ahead(agent, said.position, ended_now)
                publish_obs(index[agent], env.episode, env.step_count + 1, said.reward, said.terminated,
                            said.truncated, picture, taken[agent], resent=True, run_step=stats.total_steps + 1)
                self.box.offer(index[agent], *key, taken[agent])
                continue
            picture = frame if frame is not None else env.observe(agent)
            publish_obs(index[agent], env.episode, env.step_count, reward, term, trunc, picture, applied, resent=True)
        if taken:
            self.announce(f"after world restart {stats.world_restarts}: {len(taken)} early frame(s) of step "
                          f"{env.step_count + 1} sent again, their actions taken from the checkpoint")
        self._publish_ground_truth(publish_json, list(frames) if steps else None)
        return "step" if env.agents else "episode_over"

    def _early_release(self):
        """The early release of this world's lockstep (`world.release`), or None where frames wait for the step."""
        cfg = self.config
        if not cfg.early_release or cfg.rate_hz is not None or cfg.pose_source != "world":
            return None
        from world.release import EarlyRelease

        return EarlyRelease(self.env)

    def _release_early(self, release, publish_obs, arrived: dict[int, int]) -> None:
        """Actions of the awaited step came in: publish the next frame of each UAV that can have it now."""
        env = self.env
        key = (env.episode, env.step_count)
        mine = []
        for i, action in sorted(arrived.items()):
            agent = env.possible_agents[i]
            try:
                early = release.decide(key, agent, action)
            except ValueError:
                early = None  # not an action the env takes: the step itself says so
            if early is None:
                continue
            if self._journal is not None:  # a world restarted before the step is whole takes this action again
                self._journal.early(key[0], key[1], agent, action)
            ended = early.terminated or early.truncated
            said = (i, key[0], key[1] + 1, early.reward, early.terminated, early.truncated)
            if self._workers is not None and self._workers.renderer(i):
                # A render worker draws it meanwhile; `_on_ahead` publishes it as it comes in.
                self._ahead[agent] = (publish_obs, said, action, self.stats.total_steps + 1)
                self._workers.ahead(i, agent, early.position, ended)
            else:
                mine.append((agent, early.position, ended, said, action))
        # The workers' frames were asked for first, so that they render while this thread renders its own.
        for agent, position, ended, said, action in mine:
            frame = env.observe_ahead(agent, position, ended)
            publish_obs(*said, frame, action, run_step=self.stats.total_steps + 1)

    def _on_ahead(self, agent: str, frame) -> None:
        """A render worker's frame of the coming step for ``agent`` (asked for by `_release_early`): out it goes.
        Called from the worker's reader thread. The worker's report of the step comes after it, and the world
        awaits every report at a reset and at the end, so each such frame is out before the next episode's."""
        publish_obs, said, action, run_step = self._ahead.pop(agent)
        publish_obs(*said, frame, action, run_step=run_step)

    def _count_release(self, release) -> None:
        if release is not None:
            self.stats.early_frames = release.early

    def _reset(self, seed: int) -> dict[str, Any]:
        """Reset the env (and its replicas, at the same time) for the next episode; its first frames."""
        if self._workers is not None:
            self._workers.reset(seed, self.env.episode + 1)
        observations, _ = self.env.reset(seed=seed)
        if self._workers is not None:
            self._workers.settle(self.env)
        return observations

    def _frames(self, acted: list[str]):
        """(agent, frame) of every UAV that acted, each as soon as it is rendered (here or by a render worker)."""
        if self._workers is not None:
            yield from self._workers.frames(self.env, acted)
            return
        for agent in acted:
            yield agent, self.env.observe(agent)

    def _publish_ground_truth(self, publish_json, acted: list[str] | None = None) -> None:
        """Poses of the UAVs that flew (all of them at a reset) and the target, on the world's own keys."""
        env = self.env
        publish_json("poses", _poses(env, env.possible_agents if acted is None else acted))
        target = [float(v) for v in env.target_xy]
        publish_json("target", {"episode": env.episode, "step": env.step_count, "xy": target})

    def _done(self) -> bool:
        cfg, stats = self.config, self.stats
        if cfg.episodes is not None and stats.episodes_done >= cfg.episodes:
            return True
        return cfg.steps is not None and stats.total_steps >= cfg.steps

    def _republish_rejoined(self, publish_obs, live: list[int]) -> None:
        """An agent that (re)joined mid-episode gets its UAV's current frame again, so it can act at once."""
        present = self.present()
        with self._present_lock:
            rejoined = self._republish & set(live) & present
            self._republish -= rejoined
        for i in rejoined:
            last = self._last_obs.get(i)
            if last is not None:
                publish_obs(i, last.episode, last.step, last.reward, last.terminated, last.truncated, last.frame,
                            last.applied, resent=True)


def _outcome(info: dict[str, Any]) -> dict[str, Any]:
    return {k: info[k] for k in ("outcome", "collided_with", "collided_detail", "path_length_m") if k in info}


def _poses(env: UavCityEnv, acted: list[str]) -> dict[str, Any]:
    """Positions of the UAVs that flew this step (their last one for those that just ended)."""
    return {
        "episode": env.episode,
        "step": env.step_count,
        "city_seed": int(env.city_seed),
        "uavs": {agent: [float(v) for v in env.positions[i]] for i, agent in enumerate(env.possible_agents)
                 if agent in acted},
    }
