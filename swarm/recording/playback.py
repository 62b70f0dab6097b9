"""`swarm replay --republish`: a recording back on Zenoh.

The recorded observations and world messages go back out on the keys of a run, as the ``world`` role, with
their recorded timing divided by ``speed``, so that agents (fly mode) can be run against a recording.
Observations are re-encoded only when the run name changes (the name is in the bytes).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm.fabric import DEFAULT_ENDPOINT, codec, keyspace
from swarm.recording.inspection import require_codec, require_recording
from swarm.recording.mcap_io import ReadStatus, RecordedMessage, read_messages
from swarm.recording.schemas import CODEC_ENCODING, parse_key


@dataclass(frozen=True)
class RepublishConfig:
    """Publishing a recording back on a run's keys, as the world role."""

    recording: Path
    """The MCAP file."""
    run: str
    """Run whose keys get the messages (the recorded run's name is replaced by it)."""
    creds_dir: Path
    """Folder of the run's credentials (the world role's file)."""
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    """Router endpoints."""
    speed: float = 1.0
    """Time scale: 2 plays twice as fast; inf sends everything as fast as it can."""
    wait_agents_s: float = 30.0
    """Longest wait at start for the agent of every recorded UAV to be present; then it goes on without."""
    linger_s: float = 1.0
    """Seconds the session stays open after the last message, so that the messages still queued in it go out
    (a session closed at once can drop the last ones it was given)."""

    def __post_init__(self) -> None:
        keyspace.validate_run_name(self.run)
        if not self.speed > 0 or math.isnan(self.speed):
            raise ValueError(f"speed={self.speed!r} is out of range: > 0 (or inf) is allowed")
        if self.wait_agents_s < 0:
            raise ValueError(f"wait_agents_s={self.wait_agents_s!r} is out of range: >= 0 is allowed")
        if not self.linger_s >= 0:
            raise ValueError(f"linger_s={self.linger_s!r} is out of range: >= 0 is allowed")


def republish(cfg: RepublishConfig, stop: threading.Event, announce: Callable[[str], None] = print) -> dict[str, Any]:
    """Publish the recorded observations and world messages with their timing; returns what was sent."""
    import zenoh

    from swarm.fabric import open_session

    meta = require_recording(cfg.recording)
    require_codec(meta, cfg.recording)
    recorded_run = meta["run"]
    uavs: set[int] = set()
    first_ns: int | None = None
    for item in read_messages(cfg.recording, ReadStatus()):
        if isinstance(item, RecordedMessage) and _republished(item, recorded_run) is not None:
            parsed = parse_key(item.topic, recorded_run)
            if parsed[0] == "uav":
                uavs.add(parsed[1])
            first_ns = item.log_time_ns if first_ns is None else min(first_ns, item.log_time_ns)
    if first_ns is None:
        raise ValueError(f"{cfg.recording} holds no observations or world messages to republish")
    sent = {"observations": 0, "world_messages": 0}
    with open_session("world", cfg.run, list(cfg.connect), cfg.creds_dir) as session:
        reliable = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
        publishers = {
            keyspace.obs_key(cfg.run, i): session.declare_publisher(keyspace.obs_key(cfg.run, i), **reliable)
            for i in sorted(uavs)
        }
        for topic in keyspace.WORLD_TOPICS:
            key = keyspace.world_key(cfg.run, topic)
            publishers[key] = session.declare_publisher(key, **reliable)
        present = _wait_for_agents(session, cfg, {i: publishers[keyspace.obs_key(cfg.run, i)] for i in uavs}, stop)
        announce(
            f"ready: replay run={cfg.run} from {cfg.recording} uavs={sorted(uavs)} present={sorted(present)} "
            f"speed={cfg.speed:g}"
        )
        started = time.monotonic()
        for item in read_messages(cfg.recording, ReadStatus()):
            if stop.is_set():
                break
            if not isinstance(item, RecordedMessage):
                continue
            kind = _republished(item, recorded_run)
            if kind is None:
                continue
            due = (item.log_time_ns - first_ns) / 1e9 / cfg.speed
            if stop.wait(max(0.0, due - (time.monotonic() - started))):
                break
            key, payload = _for_run(item, recorded_run, cfg.run, kind)
            if key is None:
                continue
            publishers[key].put(payload)
            sent["observations" if kind == "obs" else "world_messages"] += 1
        ended = time.monotonic()
        stop.wait(cfg.linger_s)
        for publisher in publishers.values():
            publisher.undeclare()
    sent.update(uavs=sorted(uavs), present=sorted(present), duration_s=round(ended - started, 3))
    return sent


def _republished(item: RecordedMessage, run: str) -> str | None:
    """'obs' or 'world' for a message that goes back out, else None."""
    parsed = parse_key(item.topic, run)
    if parsed is None:
        return None
    if parsed[0] == "uav" and parsed[2] == "obs" and item.message_encoding == CODEC_ENCODING:
        return "obs"
    if parsed[0] == "world" and parsed[2] in keyspace.WORLD_TOPICS and item.message_encoding == "json":
        return "world"
    return None


def _for_run(item: RecordedMessage, recorded_run: str, run: str, kind: str) -> tuple[str | None, bytes]:
    """The key and the bytes of a recorded message on ``run``."""
    key = keyspace.run_prefix(run) + item.topic.removeprefix(keyspace.run_prefix(recorded_run))
    if run == recorded_run:
        return key, item.data
    try:
        if kind == "obs":
            msg = codec.decode_observation(item.data)
            return key, codec.encode_observation(dataclasses.replace(msg, run=run))
        msg = codec.decode_json_message(item.data)
        return key, codec.encode_json_message(run, msg.kind, msg.body)
    except codec.DecodeError:
        return None, b""


def _wait_for_agents(session: Any, cfg: RepublishConfig, publishers: dict[int, Any], stop: threading.Event) -> set[int]:
    """Wait (up to wait_agents_s) for every UAV's agent token and for its observation key to have a subscriber.

    A publisher that knows of no subscriber sends nothing, so the first observations would be lost."""
    import zenoh

    present: set[int] = set()
    lock = threading.Lock()

    def on_token(sample: Any) -> None:
        uav = keyspace.parse_presence_key(str(sample.key_expr), cfg.run)
        if uav is not None:
            with lock:
                (present.add if sample.kind == zenoh.SampleKind.PUT else present.discard)(uav)

    watch = session.liveliness().declare_subscriber(keyspace.presence_keyexpr(cfg.run), on_token, history=True)
    deadline = time.monotonic() + cfg.wait_agents_s
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            with lock:
                ready = set(present)
            if set(publishers) <= ready and all(publishers[i].matching_status.matching for i in ready):
                break
            stop.wait(0.01)
    finally:
        watch.undeclare()
    return set(present)
