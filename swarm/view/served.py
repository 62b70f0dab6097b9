"""``swarm replay FILE --view``: a recording served to Foxglove with playback controls (play, pause, seek, speed).

foxglove-sdk's server is started with the recording's time range, which gives it the PlaybackControl capability:
Foxglove's player then sends play/pause/seek/speed requests, answered here with the playback state. Messages go
through the same ``LiveChannels`` as the live view (same topics, the trails rebuilt from the recorded poses), at
their recorded log times, paced by the wall clock divided by the speed; the server's time follows them.

A finished file is read through its chunk index, so a seek reads only the chunk that holds the new time; a file
whose recorder was killed (no index) is read from its start up to the time sought, and up to its last complete
chunk. On a seek the trails start again, and the last city scene before the new time is sent at once.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zstandard
from foxglove.websocket import ServerListener
from mcap.exceptions import McapError

from swarm.recording.mcap_io import SchemaSpec
from swarm.recording.schemas import CITY_TOPIC, SCENE_SCHEMA
from swarm.view.live import DEFAULT_LISTEN, parse_listen, start_foxglove_server

_READ_ERRORS = (McapError, EOFError, ValueError, struct.error, zstandard.ZstdError)
TIME_EVERY_S = 0.05
"""How often the server's time is broadcast while playing."""
LONGEST_SLEEP_S = 0.05
"""Longest sleep of the playback thread, so that a request is acted on at once."""


@dataclass(frozen=True)
class ServeConfig:
    recording: Path
    """The MCAP file (made by swarm record)."""
    listen: str = DEFAULT_LISTEN
    """HOST:PORT of the Foxglove WebSocket server (port 0: a free one, said in the ready line)."""
    backlog: int = 1024
    """Messages foxglove-sdk buffers per client before dropping the oldest."""
    speed: float = 1.0
    """Playback speed at start (Foxglove's player changes it)."""

    def __post_init__(self) -> None:
        parse_listen(self.listen)
        if not self.speed > 0:
            raise ValueError(f"speed={self.speed!r} is out of range: > 0 is allowed")


@dataclass(frozen=True)
class Recorded:
    topic: str
    schema: SchemaSpec | None
    encoding: str
    log_time_ns: int
    data: bytes


class RecordingSource:
    """The messages of one MCAP file from any time on, through its index when it has one."""

    def __init__(self, path: Path) -> None:
        from mcap.reader import make_reader

        from swarm.recording.inspection import require_recording

        self.path = Path(path)
        self.run = require_recording(self.path)["run"]
        self.indexed = False
        with open(self.path, "rb") as stream:
            try:
                summary = make_reader(stream).get_summary()
            except _READ_ERRORS:
                summary = None
        stats = summary.statistics if summary is not None else None
        if summary is not None and summary.chunk_indexes and stats is not None and stats.message_count:
            self.indexed = True
            self.start_ns, self.end_ns = stats.message_start_time, stats.message_end_time
        self.channels: dict[str, tuple[SchemaSpec | None, str]] = {}
        """Every channel of the file: topic -> (schema, message encoding)."""
        if self.indexed:
            for channel in summary.channels.values():
                schema = summary.schemas.get(channel.schema_id)
                spec = None if schema is None else SchemaSpec(schema.name, schema.encoding, schema.data)
                self.channels[channel.topic] = (spec, channel.message_encoding)
        self.cities: list[Recorded] = list(self._scan_cities())

    def _scan_cities(self) -> Iterator[Recorded]:
        """Every city scene, and (for a file without an index) the time range, in one pass."""
        first = last = None
        for message in self.messages(0, topics=None if not self.indexed else (CITY_TOPIC,)):
            if first is None:
                first = message.log_time_ns
            last = message.log_time_ns
            self.channels.setdefault(message.topic, (message.schema, message.encoding))
            if message.topic == CITY_TOPIC:
                yield message
        if not self.indexed:
            if first is None:
                raise ValueError(f"{self.path} holds no messages to serve")
            self.start_ns, self.end_ns = first, last

    def city_at(self, time_ns: int) -> Recorded | None:
        """The last city scene written at or before ``time_ns``."""
        before = [city for city in self.cities if city.log_time_ns <= time_ns]
        return before[-1] if before else (self.cities[0] if self.cities else None)

    def messages(self, start_ns: int, topics: tuple[str, ...] | None = None) -> Iterator[Recorded]:
        """Messages with a log time >= ``start_ns`` in log-time order (file order without an index), stopping quietly
        at the first damaged or cut-short record."""
        with open(self.path, "rb") as stream:
            try:
                yield from (self._indexed if self.indexed else self._linear)(stream, start_ns, topics)
            except _READ_ERRORS:
                return

    @staticmethod
    def _indexed(stream: Any, start_ns: int, topics: tuple[str, ...] | None) -> Iterator[Recorded]:
        from mcap.reader import make_reader

        specs: dict[int, SchemaSpec] = {}
        reader = make_reader(stream)
        for schema, channel, message in reader.iter_messages(
            topics=list(topics) if topics else None, starting_at=start_ns, log_time_order=True
        ):
            spec = None
            if schema is not None:
                spec = specs.get(schema.id) or specs.setdefault(
                    schema.id, SchemaSpec(schema.name, schema.encoding, schema.data)
                )
            yield Recorded(channel.topic, spec, channel.message_encoding, message.log_time, message.data)

    @staticmethod
    def _linear(stream: Any, start_ns: int, topics: tuple[str, ...] | None) -> Iterator[Recorded]:
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, SchemaSpec] = {}
        channels: dict[int, tuple[str, SchemaSpec | None, str]] = {}
        for record in StreamReader(stream, validate_crcs=True).records:
            if isinstance(record, Schema):
                schemas[record.id] = SchemaSpec(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id), record.message_encoding)
            elif isinstance(record, Message) and record.channel_id in channels and record.log_time >= start_ns:
                topic, spec, encoding = channels[record.channel_id]
                if topics is None or topic in topics:
                    yield Recorded(topic, spec, encoding, record.log_time, record.data)


class Playback:
    """The player's state, changed by Foxglove's requests (any thread) and advanced by ``run``'s thread."""

    def __init__(self, source: RecordingSource, channels: Any, speed: float) -> None:
        self.source = source
        self.channels = channels
        self.lock = threading.Lock()
        self.playing = False
        self.ended = False
        self.speed = speed
        self.current_ns = source.start_ns
        self._messages = source.messages(source.start_ns)
        self._pending: Recorded | None = None
        self._anchor = (source.start_ns, time.monotonic())
        self.seeks: list[float] = []
        """Wall seconds each seek took to reach its first message (the seek read included)."""
        self._seek_started: float | None = None

    def state(self, *, did_seek: bool = False, request_id: str | None = None) -> Any:
        from foxglove.websocket import PlaybackState, PlaybackStatus

        status = PlaybackStatus.Playing if self.playing else PlaybackStatus.Paused
        if self.ended:
            status = PlaybackStatus.Ended
        return PlaybackState(
            status=status, current_time=self.current_ns, playback_speed=self.speed, did_seek=did_seek,
            request_id=request_id,
        )

    def on_playback_control_request(self, request: Any) -> Any:
        from foxglove.websocket import PlaybackCommand

        with self.lock:
            did_seek = request.seek_time is not None
            if did_seek:
                self._seek(int(request.seek_time))
            if request.playback_speed > 0:
                self.speed = float(request.playback_speed)
            if request.playback_command == PlaybackCommand.Play:
                if self.ended and not did_seek:
                    self._seek(self.source.start_ns)
                self.playing = True
            elif request.playback_command == PlaybackCommand.Pause:
                self.playing = False
            self._anchor = (self.current_ns, time.monotonic())
            return self.state(did_seek=did_seek, request_id=request.request_id)

    def _seek(self, time_ns: int) -> None:
        self._seek_started = time.monotonic()
        time_ns = min(max(time_ns, self.source.start_ns), self.source.end_ns)
        self._messages.close()
        self._messages = self.source.messages(time_ns)
        self._pending = None
        self.current_ns = time_ns
        self.ended = False
        self.channels.reset_trails(time_ns)
        city = self.source.city_at(time_ns)
        if city is not None:
            self.channels.channel(city.topic, city.schema, city.encoding)
            self.channels.write(city.topic, time_ns, city.data)

    def step(self, server: Any) -> float:
        """Send what is due; the seconds to wait before the next call."""
        with self.lock:
            if not self.playing or self.ended:
                return LONGEST_SLEEP_S
            if self._pending is None:
                self._pending = next(self._messages, None)
                if self._pending is None:
                    self.ended, self.playing = True, False
                    self.current_ns = self.source.end_ns
                    server.broadcast_playback_state(self.state())
                    return LONGEST_SLEEP_S
            message = self._pending
            anchor_ns, anchor_wall = self._anchor
            wait = (message.log_time_ns - anchor_ns) / 1e9 / self.speed - (time.monotonic() - anchor_wall)
            if wait > 0 and self._seek_started is None:
                return min(wait, LONGEST_SLEEP_S)
            self.channels.channel(message.topic, message.schema, message.encoding)
            self.channels.write(message.topic, message.log_time_ns, message.data)
            self._pending = None
            self.current_ns = max(self.current_ns, message.log_time_ns)
            if self._seek_started is not None:
                self.seeks.append(time.monotonic() - self._seek_started)
                self._seek_started = None
                self._anchor = (self.current_ns, time.monotonic())
            self.channels.tick()
            return 0.0


class RecordingServer:
    """Serves one recording until ``stop()``."""

    def __init__(self, cfg: ServeConfig, announce: Callable[[str], None] = print) -> None:
        self.cfg = cfg
        self.announce = announce
        self._stop = threading.Event()
        self.playback: Playback | None = None

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> dict[str, Any]:
        import foxglove as fox
        from foxglove.websocket import Capability

        from swarm.view.channels import TRAILS_TOPIC, LiveChannels

        source = RecordingSource(self.cfg.recording)
        context = fox.Context()
        channels = LiveChannels(context, source.run)
        for topic, (schema, encoding) in source.channels.items():
            channels.channel(topic, schema, encoding)  # advertised before playing, so that a client can subscribe
        channels.channel(TRAILS_TOPIC, SCENE_SCHEMA, "json")
        playback = self.playback = Playback(source, channels, self.cfg.speed)
        server = start_foxglove_server(
            self.cfg.listen,
            context,
            name=f"uav-swarm replay {Path(self.cfg.recording).name}",
            backlog=self.cfg.backlog,
            server_listener=_Listener(playback),
            capabilities=[Capability.Time],
            playback_time_range=(source.start_ns, source.end_ns),
        )
        host = parse_listen(self.cfg.listen)[0]
        self.announce(
            f"ready: replay {self.cfg.recording} ws://{host}:{server.port} run={source.run} "
            f"{(source.end_ns - source.start_ns) / 1e9:.1f} s {'indexed' if source.indexed else 'not indexed'}"
        )
        last_time = 0.0
        try:
            while not self._stop.is_set():
                wait = playback.step(server)
                if playback.playing and time.monotonic() - last_time >= TIME_EVERY_S:
                    server.broadcast_time(playback.current_ns)
                    last_time = time.monotonic()
                if wait:
                    self._stop.wait(wait)
        finally:
            server.stop()
        return {"sent": dict(channels.counts), "seeks": list(playback.seeks)}


class _Listener(ServerListener):
    """foxglove-sdk server listener: playback requests to the player; city and trails sent again on subscribe."""

    def __init__(self, playback: Playback) -> None:
        self.playback = playback

    def on_playback_control_request(self, request: Any) -> Any:
        return self.playback.on_playback_control_request(request)

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.playback.channels.resend(channel.topic)
