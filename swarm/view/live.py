"""The viewer process: a running session served live to Foxglove, as the read-only ``recorder`` role.

Zenoh callbacks only copy a sample into a bounded queue that drops its oldest item when full; one thread turns
the queue into messages with a ``SessionRecorder`` over ``LiveChannels`` and hands them to foxglove-sdk's
WebSocket server, which keeps at most ``backlog`` messages per client and drops the oldest for a slow one. So a
slow or absent client, or a slow viewer, loses frames here, never in the world: nothing the viewer does makes the
router wait. A message's log time is the router's timestamp of it (when the world's publication reached the
router), or its arrival here when it has none.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm.fabric import DEFAULT_ENDPOINT, keyspace
from swarm.recording.schemas import camera_topic
from swarm.view import DEFAULT_LISTEN

CAMERA_SUFFIX = camera_topic(0).removeprefix("/uav_0")
"""How every camera topic ends (/uav_<i>/camera)."""



def parse_listen(text: str) -> tuple[str, int]:
    """(host, port) of 'HOST:PORT' (port 0: any free port); ValueError otherwise."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdecimal() or not 0 <= int(port) <= 65535:
        raise ValueError(f"listen address {text!r} is not HOST:PORT with a port in 0..65535, e.g. {DEFAULT_LISTEN}")
    return host.strip("[]"), int(port)


def check_free(listen: str) -> None:
    """OSError (one line) if nothing can listen on ``listen`` now: a port in use, an address not of this host."""
    import socket

    host, port = parse_listen(listen)
    try:
        with socket.create_server((host, port)):
            pass
    except OSError as exc:
        raise OSError(f"cannot serve Foxglove on {host}:{port}: {exc.strerror or exc}") from None


@dataclass(frozen=True)
class ViewerConfig:
    """The viewer process: which run, where it meets the router, where Foxglove connects."""

    run: str
    """Run name: the viewer subscribes to swarm/<run>/**."""
    creds_dir: Path
    """Folder of the run's credentials (the recorder role's file: the viewer only reads)."""
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    """Router endpoints."""
    listen: str = DEFAULT_LISTEN
    """HOST:PORT of the Foxglove WebSocket server (port 0: a free one, said in the ready line)."""
    scenario: str | None = None
    """Scenario name or TOML path: the city and UAV count known before the world's world_start event."""
    agents: int | None = None
    """UAVs to subscribe to from the start (their actions); others are found as they appear."""
    queue_size: int = 256
    """Samples waiting for the viewer's thread; beyond it the oldest is dropped (about 25 steps of 3 UAVs)."""
    backlog: int = 64
    """Messages foxglove-sdk buffers per client; beyond it the oldest is dropped for that client."""

    def __post_init__(self) -> None:
        keyspace.validate_run_name(self.run)
        parse_listen(self.listen)
        for name in ("queue_size", "backlog"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} is out of range: an integer >= 1 is allowed")
        if self.agents is not None and (isinstance(self.agents, bool) or self.agents < 1):
            raise ValueError(f"agents={self.agents!r} is out of range: None or an integer >= 1 is allowed")

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["creds_dir"] = str(self.creds_dir)
        return out


class DropOldest:
    """A bounded FIFO for Zenoh callbacks: ``put`` never waits; when full, the oldest item is dropped."""

    def __init__(self, size: int) -> None:
        self._items: collections.deque = collections.deque(maxlen=size)
        self._ready = threading.Condition()
        self.received = 0
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._ready:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(item)
            self.received += 1
            self._ready.notify()

    def get(self, timeout_s: float) -> Any | None:
        """The oldest item, or None after ``timeout_s`` without one."""
        with self._ready:
            if not self._items:
                self._ready.wait(timeout_s)
            return self._items.popleft() if self._items else None


def start_foxglove_server(listen: str, context: Any, *, name: str, backlog: int, **options: Any) -> Any:
    """foxglove-sdk's WebSocket server on ``listen``; OSError (one line) if it cannot listen there."""
    import foxglove as fox

    host, port = parse_listen(listen)
    try:
        return fox.start_server(
            name=name, host=host, port=port, context=context, message_backlog_size=backlog, **options
        )
    except RuntimeError as exc:
        reason = str(exc).removeprefix("FoxgloveError: ")
        raise OSError(f"cannot serve Foxglove on {host}:{port}: {reason}") from None


def sample_time_ns(sample: Any) -> int:
    """When the router stamped the sample (its arrival there from the world), else now."""
    stamp = sample.timestamp
    if stamp is None:
        return time.time_ns()
    return int(stamp.get_time().timestamp() * 1e9)


@dataclass
class ViewerReport:
    received: int = 0
    """Samples the Zenoh callbacks got."""
    dropped: int = 0
    """Samples dropped from the full queue before the viewer's thread took them."""
    sent: dict[str, int] = dataclasses.field(default_factory=dict)
    """Messages handed to the server per served topic."""
    send_latency_ms: tuple[float, float] | None = None
    """(p50, p95) of camera frames from the router's timestamp to their hand-over to the server."""

    def line(self) -> str:
        latency = ""
        if self.send_latency_ms is not None:
            latency = f"; publish to send p50 {self.send_latency_ms[0]:.2f} ms, p95 {self.send_latency_ms[1]:.2f} ms"
        return (
            f"viewer: {self.received} samples received, {self.dropped} dropped at the viewer, "
            f"{sum(self.sent.values())} messages served on {len(self.sent)} topics{latency}"
        )


class Viewer:
    """Serves one run live until ``stop()``; ``run()`` returns what it received, dropped and served."""

    def __init__(self, cfg: ViewerConfig, announce: Callable[[str], None] = print) -> None:
        self.cfg = cfg
        self.announce = announce
        self._stop = threading.Event()
        self.inbox = DropOldest(cfg.queue_size)
        self.port: int | None = None
        self.latencies_ns: collections.deque = collections.deque(maxlen=100_000)
        """Router stamp -> handed to the server, of each camera message."""

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> ViewerReport:
        import foxglove as fox

        from swarm.fabric import open_session
        from swarm.recording.recorder import SessionRecorder
        from swarm.view.channels import LiveChannels, ResendOnSubscribe

        cfg = self.cfg

        def on_sent(topic: str, log_time_ns: int) -> None:
            if topic.endswith(CAMERA_SUFFIX):
                self.latencies_ns.append(time.time_ns() - log_time_ns)

        with open_session("recorder", cfg.run, list(cfg.connect), cfg.creds_dir) as session:
            context = fox.Context()
            channels = LiveChannels(context, cfg.run, on_sent=on_sent)
            listener = ResendOnSubscribe(channels)
            server = start_foxglove_server(
                cfg.listen, context, name=f"uav-swarm {cfg.run}", backlog=cfg.backlog, server_listener=listener
            )
            self.port = server.port
            try:
                recorder = SessionRecorder(channels, cfg.run, image_format="raw-json", config=cfg.to_dict())
                self._serve(session, recorder, channels, server)
            finally:
                server.stop()
        latencies = sorted(self.latencies_ns)
        quantiles = None
        if latencies:
            quantiles = tuple(latencies[min(len(latencies) - 1, int(q * len(latencies)))] / 1e6 for q in (0.5, 0.95))
        return ViewerReport(self.inbox.received, self.inbox.dropped, dict(channels.counts), quantiles)

    def _serve(self, session: Any, recorder: Any, channels: Any, server: Any) -> None:
        from swarm.recording.process import RunTap, prime

        cfg = self.cfg
        inbox = self.inbox
        prime(recorder, cfg.scenario, cfg.agents)
        tap = RunTap(session, cfg.run, recorder, inbox.put, sample_time_ns)
        self.announce(f"ready: viewer run={cfg.run} ws://{parse_listen(cfg.listen)[0]}:{server.port}")
        try:
            while not self._stop.is_set():
                item = inbox.get(0.1)
                channels.tick()
                if item is not None:
                    tap.handle(item)
        finally:
            tap.close()

