"""Start the run's router on a free loopback port; open sessions as its roles; listen and wait.

Two routers, built from the same settings: a real `swarm router` subprocess (`launch_router`), or the
world's own router session (`open_world_router`), opened here exactly as the world server opens it with
``--listen``. With the latter, the "world" role is that router session itself, as in a one-hop run: its
publications and subscriptions are local to the router, and every other role is a client of it."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from swarm.fabric import open_session
from swarm.fabric.limits import DEFAULT_ACTION_RATE_HZ
from swarm.fabric.router import READY_PREFIX, RouterConfig, open_router, ready_line

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 30.0
"""Longest wait for anything that should happen; a passing test waits far less (a loaded 2-core machine
has taken more than 10 s to pass 20 observations through an agent)."""
OUTBOUND = {"congestion_control": zenoh.CongestionControl.BLOCK, "allowed_destination": zenoh.Locality.REMOTE}
"""Test samples go to other sessions only (so a publisher's matching status is about the router, not the
sender's own probes) and are never dropped under load: a missing sample was refused by the router."""
PROBE_CAPACITY = 64
"""More than any test sends to one probe: a full FIFO channel would block Zenoh's network thread."""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Router:
    run: str
    endpoint: str
    creds_dir: Path
    process: subprocess.Popen
    ready_line: str
    lines: queue.Queue = field(repr=False)

    def session(self, role: str) -> zenoh.Session:
        return open_session(role, self.run, [self.endpoint], self.creds_dir)

    def stop(self, signum: int = signal.SIGTERM) -> int:
        """Signal the router and return its exit status (killed after WAIT_S if it does not stop)."""
        if self.process.poll() is None:
            self.process.send_signal(signum)
            try:
                self.process.wait(timeout=WAIT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode


def _pump(stream, lines: queue.Queue) -> None:
    for line in stream:
        lines.put(line.rstrip("\n"))
    lines.put(None)


def launch_router(run: str, creds_dir: Path, agents: int = 2, *extra: str, port: int | None = None,
                  protocol: str = "tcp", host: str = "127.0.0.1") -> Router:
    """Start `swarm router` and return once it has printed its ready line (``protocol`` tls: a TLS endpoint)."""
    endpoint = f"{protocol}/{host}:{port or free_port()}"
    command = [sys.executable, "-m", "swarm.cli", "router", "--run", run, "--agents", str(agents)]
    command += ["--listen", endpoint, "--creds-dir", str(creds_dir), *extra]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    process = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_pump, args=(process.stdout, lines), daemon=True).start()
    router = Router(run, endpoint, creds_dir, process, "", lines)
    try:
        line = lines.get(timeout=WAIT_S)
    except queue.Empty:
        line = None
    if line is None or not line.startswith(READY_PREFIX):
        router.stop(signal.SIGKILL)
        raise RuntimeError(f"router did not get ready (first line {line!r}): {process.stderr.read()}")
    router.ready_line = line
    return router


class _Lent:
    """The world-router's own session lent to a test: leaving a ``with`` block does not close it."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session

    def __getattr__(self, name: str):
        return getattr(self._session, name)

    def __enter__(self) -> _Lent:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


@dataclass
class WorldRouter:
    """The router run by the world's own session (one hop); ``session("world")`` is that session."""

    run: str
    endpoint: str
    creds_dir: Path
    router: zenoh.Session = field(repr=False)
    ready_line: str

    def session(self, role: str) -> zenoh.Session:
        if role == "world":
            return _Lent(self.router)
        return open_session(role, self.run, [self.endpoint], self.creds_dir)

    def stop(self, signum: int = signal.SIGTERM) -> int:
        """Close the router session (``signum`` is for the same call as `Router.stop`); 0 once closed."""
        if not self.router.is_closed():
            self.router.close()
        return 0


def open_world_router(run: str, creds_dir: Path, agents: int = 2, *extra: str, port: int | None = None,
                      protocol: str = "tcp", host: str = "127.0.0.1") -> WorldRouter:
    """Open the world's router session in this process, as `swarm world serve --listen` does (flags as for
    `swarm router`: --gateways, --central; ``protocol`` tls: a TLS endpoint)."""
    unknown = set(extra) - {"--gateways", "--central"}
    if unknown:
        raise ValueError(f"unknown router flags {sorted(unknown)}")
    endpoint = f"{protocol}/{host}:{port or free_port()}"
    cfg = RouterConfig(run=run, agents=agents, creds_dir=creds_dir, listen=(endpoint,),
                       gateways="--gateways" in extra, central="--central" in extra)
    session, roles = open_router(cfg)
    return WorldRouter(run, endpoint, creds_dir, session, ready_line("world", cfg, roles))


class Listener:
    """Collects (key, payload) of every sample a subscriber gets, (key, None) for a delete; for waiting."""

    def __init__(self) -> None:
        self.samples: queue.Queue[tuple[str, bytes | None]] = queue.Queue()

    def __call__(self, sample: zenoh.Sample) -> None:
        deleted = sample.kind == zenoh.SampleKind.DELETE
        self.samples.put((str(sample.key_expr), None if deleted else sample.payload.to_bytes()))

    def next(self) -> tuple[str, bytes | None]:
        return self.samples.get(timeout=WAIT_S)

    def drained(self) -> list[tuple[str, bytes | None]]:
        items = []
        while not self.samples.empty():
            items.append(self.samples.get_nowait())
        return items


def outbound_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(key, **OUTBOUND)


def wait_matched(publisher: zenoh.Publisher) -> None:
    """Wait until the publisher knows of a subscriber, so that its next put is sent (not filtered)."""
    matched = threading.Event()
    listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        if publisher.matching_status.matching:
            matched.set()
        assert matched.wait(WAIT_S), f"no subscriber ever matched {publisher.key_expr}"
    finally:
        listener.undeclare()


def subscribe(session: zenoh.Session, key_expr: str) -> Listener:
    """A Listener on a new subscriber (with a callback it stays declared until the session closes)."""
    listener = Listener()
    session.declare_subscriber(key_expr, listener)
    return listener


def watch(session: zenoh.Session, key_expr: str) -> Listener:
    """A Listener on liveliness tokens (existing ones too): (key, b"") when one appears, (key, None) when it goes."""
    listener = Listener()
    session.liveliness().declare_subscriber(key_expr, listener, history=True)
    return listener


def flush(sender: zenoh.Publisher | zenoh.Session, key: str, listener: Listener) -> None:
    """Put two markers on ``key`` and wait for both: everything sent before them has been dispatched.

    The second goes a few ms after the first: the router takes no more than `DEFAULT_ACTION_RATE_HZ` messages a
    second from one client on an action key (`swarm.fabric.limits`), and drops one that follows sooner."""
    for k, marker in enumerate((b"marker-1", b"marker-2")):
        if k:
            time.sleep(3.0 / DEFAULT_ACTION_RATE_HZ)
        if isinstance(sender, zenoh.Publisher):
            sender.put(marker)
        else:
            sender.put(key, marker, **OUTBOUND)
        assert listener.next() == (key, marker)


class Probe:
    """A subscriber on a FIFO channel, for proving what did not arrive.

    Zenoh's network thread pushes a sample into every matching channel of the session before it
    handles the next message, whereas Python callbacks run later on their own threads. So once a
    Listener has got a marker, every sample the session received before that marker is in the probe.
    """

    def __init__(self, subscriber: zenoh.Subscriber) -> None:
        self.subscriber = subscriber

    def keys(self) -> set[str]:
        """Keys of the samples received so far."""
        found = set()
        while (sample := self.subscriber.try_recv()) is not None:
            found.add(str(sample.key_expr))
        return found


def probe(session: zenoh.Session, key_expr: str) -> Probe:
    return Probe(session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(PROBE_CAPACITY)))


def probe_tokens(session: zenoh.Session, key_expr: str) -> Probe:
    """A Probe on liveliness tokens, existing ones included."""
    handler = zenoh.handlers.FifoChannel(PROBE_CAPACITY)
    return Probe(session.liveliness().declare_subscriber(key_expr, handler, history=True))


def received_keys(probes: dict[str, Probe]) -> dict[str, set[str]]:
    """For each probe, the keys of the samples it has got so far."""
    return {name: found.keys() for name, found in probes.items()}


def router_factory(tmp_path: Path, opener) -> Iterator:
    """Body of a fixture: yields start(agents=2, *flags, creds_dir=None, run='t1', port=None, protocol='tcp',
    host='127.0.0.1'), which opens a router with ``opener`` (``launch_router`` or ``open_world_router``);
    afterwards stops every one it started, each of which must exit 0."""
    started = []

    def start(agents: int = 2, *extra: str, creds_dir: Path | None = None, run: str = "t1", port=None, **where):
        router = opener(run, creds_dir or tmp_path / "creds", agents, *extra, port=port, **where)
        started.append(router)
        return router

    yield start
    statuses = [router.stop() for router in started]
    assert statuses == [0] * len(started), "a router did not exit 0 on SIGTERM"
