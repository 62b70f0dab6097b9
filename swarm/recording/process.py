"""The recorder process: one run's Zenoh traffic, subscribed to as the read-only ``recorder`` role, into one MCAP
file through a ``SessionRecorder`` (see ``swarm.recording.recorder`` for the channels it writes).
"""

from __future__ import annotations

import dataclasses
import queue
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
    """Camera channels: 'raw' (foxglove.RawImage rgb8) or 'png' (foxglove.CompressedImage); both lossless."""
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

    Zenoh callbacks only queue (key, bytes, receive time); one thread writes, so a slow disk never
    blocks the router's delivery. The run's wildcard subscription gets the world's keys; the actions
    and telemetry of each UAV are subscribed to by their exact keys, because the access control shows a
    restricted publisher only exact subscriptions, and it sends nothing when it sees none.
    """

    def __init__(self, cfg: RecorderConfig, announce: Callable[[str], None] = print) -> None:
        self.cfg = cfg
        self.announce = announce
        self._stop = threading.Event()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()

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
        inbox = self._inbox
        prime(recorder, cfg.scenario, cfg.agents)
        tap = RunTap(session, cfg.run, recorder, inbox.put, lambda sample: time.time_ns())
        self.announce(f"ready: recorder run={cfg.run} out={cfg.out} image={cfg.image_format}")
        try:
            while not self._stop.is_set():
                try:
                    item = inbox.get(timeout=0.1)
                except queue.Empty:
                    recorder.writer.tick()
                    continue
                tap.handle(item)
        finally:
            tap.close()
            # No callback runs after the undeclarations: what is queued is all there is.
            while True:
                try:
                    tap.handle(inbox.get_nowait())
                except queue.Empty:
                    break


def prime(recorder: SessionRecorder, scenario: str | None, agents: int | None) -> None:
    """What a recorder can know before the world says: the scenario's config (city, UAVs), the UAV count."""
    if scenario is not None:
        from world import load_scenario

        recorder.use_world_config(load_scenario(scenario).to_dict(), time.time_ns(), source="scenario")
    if agents is not None:
        recorder.uavs.update(range(agents))


class RunTap:
    """A run's traffic as the read-only ``recorder`` role receives it, queued by Zenoh's threads, handed to a
    ``SessionRecorder`` by one thread (``handle``), for the recorder process and the live viewer alike.

    The run's wildcard subscription brings the world's keys; the actions and telemetry of each UAV the recorder
    knows of are subscribed to by their exact keys, because the access control shows a restricted publisher only
    exact subscriptions (and it sends nothing when it sees none). Their copies on the wildcard are dropped.
    Samples are clipped in Zenoh's thread (``SessionRecorder.clip``), so a flood of large messages queues no more
    than each key's cap. Queued items are ``(source, key, payload, time_ns)``; ``clock(sample)`` gives the time.
    """

    def __init__(self, session: Any, run: str, recorder: SessionRecorder, put: Callable[[Any], None],
                 clock: Callable[[Any], int]) -> None:
        import zenoh

        self.session, self.run, self.recorder = session, run, recorder
        self._put, self._clock = put, clock

        def on_token(sample: Any) -> None:
            put(("token", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time_ns()))

        self.subscribers = [session.declare_subscriber(keyspace.run_keyexpr(run), self._intake("run"))]
        self.subscribers.append(
            session.liveliness().declare_subscriber(keyspace.presence_keyexpr(run), on_token, history=True)
        )
        self.exact: set[int] = set()
        self.closed = False
        self.follow_new_uavs()

    def _intake(self, source: str) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            data, size = self.recorder.clip(key, sample.payload.to_bytes())
            self._put((source, key, (data, size), self._clock(sample)))

        return on_sample

    def follow_new_uavs(self) -> None:
        """Subscribe to the exact keys of every UAV the recorder learnt of since (none once closed)."""
        if self.closed:
            return
        for uav in sorted(self.recorder.uavs - self.exact):
            for key in (keyspace.action_key(self.run, uav), keyspace.telemetry_key(self.run, uav)):
                self.subscribers.append(self.session.declare_subscriber(key, self._intake("exact")))
            self.exact.add(uav)

    def handle(self, item: tuple[str, str, Any, int]) -> None:
        """Hand one queued item to the recorder (then subscribe to any UAV it brought)."""
        source, key, payload, t = item
        if source == "token":
            uav = keyspace.parse_presence_key(key, self.run)
            if uav is not None:
                self.recorder.on_presence(uav, payload, t)
        else:
            parsed = parse_key(key, self.run)
            exact_copy = parsed is not None and parsed[0] == "uav" and parsed[2] in ("action", "telemetry")
            if source == "run" and exact_copy:
                return  # the exact subscription's copy is the one used
            data, size = payload
            self.recorder.on_sample(key, data, t, size=size)
        if self.recorder.uavs - self.exact:
            self.follow_new_uavs()

    def close(self) -> None:
        """Undeclare every subscription: no callback runs after it returns."""
        self.closed = True
        for subscriber in self.subscribers:
            subscriber.undeclare()
