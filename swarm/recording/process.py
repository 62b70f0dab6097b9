"""The recorder process: one run's Zenoh traffic, subscribed to as the read-only ``recorder`` role, into one MCAP
file through a ``SessionRecorder`` (see ``swarm.recording.recorder`` for the channels it writes).
"""

from __future__ import annotations

import dataclasses
import gc
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm.fabric import DEFAULT_ENDPOINT, keyspace
from swarm.recording import foxglove
from swarm.recording.mcap_io import DEFAULT_CHUNK_INTERVAL_S, DEFAULT_CHUNK_SIZE, McapFileWriter
from swarm.recording.recorder import RecordingReport, SessionRecorder
from swarm.recording.schemas import LIBRARY, parse_key

INTAKE_CAPACITY = 4096
"""Samples each subscription's channel holds for the recorder's thread (some seconds of a run's traffic)."""
POLL_S = 0.02
"""How often the recorder's thread takes what the channels hold: a wake-up costs tens of microseconds of CPU,
about what recording a step costs, so the recorder wakes 50 times a second, not once per message."""


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder process: which run, where the file goes, how it meets the router."""

    run: str
    """Run name: the recorder subscribes to swarm/<run>/**."""
    out: Path
    """The MCAP file to write."""
    creds_dir: Path
    """Folder of the run's credentials (the recorder role's file)."""
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    """Router endpoints."""
    image_format: str = "raw"
    """Camera channels: 'raw' (foxglove.RawImage rgb8), 'png' (foxglove.CompressedImage), both in protobuf, or
    'raw-json' (RawImage in JSON); all lossless."""
    scenario: str | None = None
    """Scenario name or TOML path: the city and UAV count known before the world's world_start event."""
    agents: int | None = None
    """UAVs to subscribe to from the start (their actions and telemetry); others are found as they appear."""
    chunk_size: int = DEFAULT_CHUNK_SIZE
    """Bytes of messages per chunk (before compression)."""
    chunk_interval_s: float = DEFAULT_CHUNK_INTERVAL_S
    """Longest time a chunk stays open: at most this much is lost if the recorder is killed."""
    overwrite: bool = False
    """Replace an existing file at ``out``."""

    def __post_init__(self) -> None:
        keyspace.validate_run_name(self.run)
        if self.image_format not in foxglove.IMAGE_FORMATS:
            raise ValueError(
                f"image_format={self.image_format!r} is unknown: one of "
                f"{', '.join(foxglove.IMAGE_FORMATS)} is allowed"
            )
        if self.agents is not None and (isinstance(self.agents, bool) or self.agents < 1):
            raise ValueError(f"agents={self.agents!r} is out of range: None or an integer >= 1 is allowed")

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["out"], out["creds_dir"] = str(self.out), str(self.creds_dir)
        return out


class Recorder:
    """Subscribes to a whole run and writes it to one MCAP file until ``stop()``; ``run()`` returns the report.

    Zenoh queues each subscription's samples in a FIFO channel of ``INTAKE_CAPACITY``; one thread takes what they
    hold every ``POLL_S`` and writes it (see ``RunTap``). The recorder never loses a sample: one that falls
    ``INTAKE_CAPACITY`` samples behind (seconds of a run's traffic; a stalled disk) holds up its link, and with
    it the run's reliable publishers, rather than drop or grow without bound. A message's log time is the
    router's timestamp of it (its arrival there), or when the recorder took it where it has none.
    """

    def __init__(self, cfg: RecorderConfig, announce: Callable[[str], None] = print) -> None:
        self.cfg = cfg
        self.announce = announce
        self._stop = threading.Event()

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> RecordingReport:
        from swarm.fabric import open_session

        cfg = self.cfg
        out = Path(cfg.out)
        if out.exists() and not cfg.overwrite:
            raise ValueError(f"{out} already exists (pass --overwrite to replace it)")
        with open_session("recorder", cfg.run, list(cfg.connect), cfg.creds_dir) as session:
            out.parent.mkdir(parents=True, exist_ok=True)
            writer = McapFileWriter(
                out, library=LIBRARY, chunk_size=cfg.chunk_size, chunk_interval_s=cfg.chunk_interval_s
            )
            recorder = SessionRecorder(writer, cfg.run, image_format=cfg.image_format, config=cfg.to_dict())
            try:
                self._record(session, recorder)
            finally:
                report = recorder.finish()
        return report

    def _record(self, session: Any, recorder: SessionRecorder) -> None:
        cfg = self.cfg
        prime(recorder, cfg.scenario, cfg.agents)
        tap = RunTap(session, cfg.run, recorder, None, arrival_ns, capacity=INTAKE_CAPACITY)
        # What start-up made (modules, the city) lives as long as the process: the garbage collector skips it.
        gc.freeze()
        self.announce(f"ready: recorder run={cfg.run} out={cfg.out} image={cfg.image_format}")
        try:
            while not self._stop.is_set():
                # A batch per wake-up: what came in during the last POLL_S, not one wake-up per message.
                tap.drain()
                recorder.writer.tick()
                time.sleep(POLL_S)
        finally:
            tap.close()
            tap.drain()  # what the channels held when the subscriptions were undeclared


def prime(recorder: SessionRecorder, scenario: str | None, agents: int | None) -> None:
    """What a recorder can know before the world says: the scenario's config (city, UAVs), the UAV count."""
    if scenario is not None:
        from world import load_scenario

        recorder.use_world_config(load_scenario(scenario).to_dict(), time.time_ns(), source="scenario")
    if agents is not None:
        recorder.uavs.update(range(agents))


def arrival_ns(sample: Any) -> int:
    """When the router stamped ``sample`` (its arrival there), else now: a sample's time that does not depend on
    when a polling reader takes it."""
    stamp = sample.timestamp
    if stamp is None:
        return time.time_ns()
    return stamp.get_time_as_ntp64().as_nanos()


class RunTap:
    """A run's traffic as the read-only ``recorder`` role receives it, handed to a ``SessionRecorder`` by one
    thread, for the recorder process and the live viewer alike.

    The run's wildcard subscription brings the world's keys; the actions and telemetry of each UAV the recorder
    knows of are subscribed to by their exact keys, because the access control shows a restricted publisher only
    exact subscriptions (and it sends nothing when it sees none). Their copies on the wildcard are dropped.

    Two ways in:

    - ``put`` (the live viewer): Zenoh's callback threads queue ``(source, key, payload, time_ns)`` items with
      ``put`` and the reading thread hands each to ``handle``. Samples are clipped in the callback
      (``SessionRecorder.clip``), so a flood of large messages queues no more than each key's cap.
    - ``capacity`` (the recorder): each subscription has a Zenoh FIFO channel of ``capacity`` samples and the
      reading thread takes what they hold with ``drain``, a batch at a time. No Python runs in Zenoh's threads
      and no thread is woken per message; a reader that falls ``capacity`` samples behind holds up its own
      link (Zenoh waits), it never loses a sample.

    ``clock(sample)`` gives a sample's time.
    """

    def __init__(self, session: Any, run: str, recorder: SessionRecorder, put: Callable[[Any], None] | None,
                 clock: Callable[[Any], int], *, capacity: int | None = None) -> None:
        import zenoh

        if (put is None) == (capacity is None):
            raise ValueError("give a RunTap either put (callbacks) or capacity (channels drained by drain())")
        if capacity is not None and (isinstance(capacity, bool) or capacity < 1):
            raise ValueError(f"capacity={capacity!r} is out of range: an integer >= 1 is allowed")
        self.session, self.run, self.recorder = session, run, recorder
        self._put, self._clock, self._capacity = put, clock, capacity
        self._pulled: list[tuple[str, Any]] = []
        """(source, Zenoh handler) of each subscription, in channel mode."""
        self._put_kind = zenoh.SampleKind.PUT
        self.subscribers = [session.declare_subscriber(keyspace.run_keyexpr(run), self._handler("run"))]
        self.subscribers.append(
            session.liveliness().declare_subscriber(
                keyspace.presence_keyexpr(run), self._handler("token"), history=True
            )
        )
        if capacity is not None:
            self._pulled = [("run", self.subscribers[0].handler), ("token", self.subscribers[1].handler)]
        self.exact: set[int] = set()
        self.closed = False
        self.follow_new_uavs()

    def _handler(self, source: str) -> Any:
        """A FIFO channel in channel mode, else the callback that queues the source's samples with ``put``."""
        import zenoh

        if self._capacity is not None:
            return zenoh.handlers.FifoChannel(self._capacity)
        put, clock = self._put, self._clock
        if source == "token":

            def on_token(sample: Any) -> None:
                put(("token", str(sample.key_expr), sample.kind == self._put_kind, time.time_ns()))

            return on_token

        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            data, size = self.recorder.clip(key, sample.payload.to_bytes())
            put((source, key, (data, size), clock(sample)))

        return on_sample

    def follow_new_uavs(self) -> None:
        """Subscribe to the exact keys of every UAV the recorder learnt of since (none once closed)."""
        if self.closed:
            return
        for uav in sorted(self.recorder.uavs - self.exact):
            for key in (keyspace.action_key(self.run, uav), keyspace.telemetry_key(self.run, uav)):
                subscriber = self.session.declare_subscriber(key, self._handler("exact"))
                self.subscribers.append(subscriber)
                if self._capacity is not None:
                    self._pulled.append(("exact", subscriber.handler))
            self.exact.add(uav)

    def drain(self) -> int:
        """Hand what the channels hold (channel mode) to the recorder, up to ``capacity`` samples of each, in the
        order of their times (the channels' batches interleaved); the number handed. After ``close`` it takes what
        was left in them."""
        import zenoh

        batch: list[tuple[int, int, str, str, Any]] = []
        for source, handler in list(self._pulled):
            for _ in range(self._capacity or 0):
                try:
                    sample = handler.try_recv()
                except zenoh.ZError:
                    break  # closed (undeclared) and empty
                if sample is None:
                    break
                key = str(sample.key_expr)
                if source == "token":
                    batch.append((time.time_ns(), len(batch), source, key, sample.kind == self._put_kind))
                else:
                    # Clipped at once, so that a flood of large messages holds no more than each key's cap here.
                    clipped = self.recorder.clip(key, sample.payload.to_bytes())
                    batch.append((self._clock(sample), len(batch), source, key, clipped))
        batch.sort()
        for t, _, source, key, payload in batch:
            if source == "token":
                self._token(key, payload, t)
            else:
                data, size = payload
                self._sample(source, key, data, size, t)
        return len(batch)

    def handle(self, item: tuple[str, str, Any, int]) -> None:
        """Hand one queued item to the recorder (callback mode)."""
        source, key, payload, t = item
        if source == "token":
            self._token(key, payload, t)
        else:
            data, size = payload
            self._sample(source, key, data, size, t)

    def _token(self, key: str, present: bool, t: int) -> None:
        uav = keyspace.parse_presence_key(key, self.run)
        if uav is not None:
            self.recorder.on_presence(uav, present, t)
        if self.recorder.uavs - self.exact:
            self.follow_new_uavs()

    def _sample(self, source: str, key: str, data: bytes, size: int, t: int) -> None:
        if source == "run":
            parsed = parse_key(key, self.run)
            if parsed is not None and parsed[0] == "uav" and parsed[2] in ("action", "telemetry"):
                return  # the exact subscription's copy is the one used
        self.recorder.on_sample(key, data, t, size=size)
        if self.recorder.uavs - self.exact:
            self.follow_new_uavs()

    def close(self) -> None:
        """Undeclare every subscription: no callback runs after it returns, and a channel holds only what was
        received before (``drain`` takes it)."""
        self.closed = True
        for subscriber in self.subscribers:
            subscriber.undeclare()
