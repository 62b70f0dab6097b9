"""What a ``SessionRecorder`` writes, logged on foxglove-sdk channels instead of an MCAP file.

``LiveChannels`` has the writer side of ``McapFileWriter`` that the recorder uses (``channel``, ``write``,
``metadata``, ``tick``, ``finish``), so the live view's messages are built by the recorder's code: the cameras
(foxglove.RawImage), the transforms, the city (foxglove.SceneUpdate), rewards, actions and presence, with the same
schemas as in a recording. All are JSON: the live view's cameras are the recorder's 'raw-json' image format, where
a recording's are protobuf (``swarm replay --view`` serves those as recorded). Served topics differ from the file's
in three ways:

    swarm/<run>/uav/<i>/obs, .../action     not served (codec bytes that Foxglove cannot decode; /uav_<i>/camera
                                            and /uav_<i>/action carry them)
    swarm/<run>/world/<topic>               served as /world/<topic> (so a layout does not depend on the run name)
    swarm/<run>/uav/<i>/telemetry           served as /uav_<i>/telemetry
    /trails                                 added: a foxglove.SceneUpdate with each UAV's path this episode,
                                            from the world's poses, at most every TRAILS_EVERY_NS of log time
                                            (and at each new episode): a path's cost grows with its length

The city and the trails are sent again to a client that subscribes to them, since it would otherwise wait for the
next episode to see the city.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import foxglove as fox
from foxglove.websocket import ServerListener

from swarm.fabric import codec
from swarm.recording import foxglove
from swarm.recording.mcap_io import SchemaSpec
from swarm.recording.schemas import CITY_TOPIC, CODEC_ENCODING, SCENE_SCHEMA, parse_key

TRAILS_TOPIC = "/trails"
TRAILS_EVERY_NS = 200_000_000
"""Shortest log time between two trail updates."""
LATCHED_TOPICS = (CITY_TOPIC, TRAILS_TOPIC)
"""Topics whose last message a newly subscribed client is sent at once."""


def served_topic(topic: str, run: str) -> str | None:
    """The topic under which the view serves a recorder channel; None for a channel it does not serve."""
    parsed = parse_key(topic, run) if topic.startswith("swarm/") else None
    if parsed is None:
        return None if topic.startswith("swarm/") else topic
    area, uav, name = parsed
    if area == "world":
        return f"/world/{name}"
    return f"/uav_{uav}/telemetry" if name == "telemetry" else None


class LiveChannels:
    """A recorder's writer whose messages go to foxglove-sdk channels of one ``foxglove.Context``."""

    def __init__(self, context: fox.Context, run: str, *, on_sent: Callable[[str, int], None] | None = None) -> None:
        self.context = context
        self.run = run
        self.path = "live"
        self.finished = False
        self.bytes_written = 0
        self.counts: dict[str, int] = {}
        """Messages logged per served topic."""
        self.on_sent = on_sent
        """Called with (served topic, log time) after each message is handed to the server."""
        self._channels: dict[str, fox.Channel | None] = {}
        self._latest: dict[str, tuple[bytes, int]] = {}
        self._resend: set[str] = set()
        self._resend_lock = threading.Lock()
        self._poses_key = f"swarm/{run}/world/poses"
        self._paths: dict[int, list[tuple[float, float, float]]] = {}
        self._trail_episode: Any = None
        self._trails_logged_ns: int | None = None

    # --- the McapFileWriter side that SessionRecorder uses ---

    def channel(
        self, topic: str, schema: SchemaSpec | None, message_encoding: str, metadata: dict[str, str] | None = None
    ) -> int:
        if topic in self._channels:
            found = self._channels[topic]
            return 0 if found is None else found.id()
        served = served_topic(topic, self.run)
        if served is None or message_encoding == CODEC_ENCODING:
            self._channels[topic] = None
            return 0
        sdk_schema = None
        if schema is not None:
            sdk_schema = fox.Schema(name=schema.name, encoding=schema.encoding, data=schema.data)
        made = fox.Channel(
            served, schema=sdk_schema, message_encoding=message_encoding, context=self.context, metadata=metadata
        )
        self._channels[topic] = made
        self.counts[served] = 0
        return made.id()

    def write(
        self, topic: str, log_time_ns: int, data: bytes, *, sequence: int = 0, publish_time_ns: int | None = None
    ) -> None:
        made = self._channels.get(topic)
        if made is not None:
            self._log(made, data, log_time_ns)
        if topic == self._poses_key:
            self._extend_trails(data, log_time_ns)

    def metadata(self, name: str, values: dict[str, str]) -> None:
        """Metadata has no place in the live protocol: dropped."""

    def tick(self) -> None:
        """Send the latched messages that newly subscribed clients asked for."""
        with self._resend_lock:
            topics, self._resend = self._resend, set()
        for served in topics:
            latest = self._latest.get(served)
            made = next((c for c in self._channels.values() if c is not None and c.topic() == served), None)
            if latest is not None and made is not None:
                made.log(latest[0], log_time=latest[1])

    def finish(self) -> None:
        self.finished = True

    # --- the view's own ---

    def resend(self, served: str) -> None:
        """Ask for the last message of a latched topic to be sent again at the next ``tick`` (any thread)."""
        if served in LATCHED_TOPICS:
            with self._resend_lock:
                self._resend.add(served)

    def reset_trails(self, log_time_ns: int) -> None:
        """Forget the paths flown (a seek in a recording); the trails start again from the next poses."""
        if any(self._paths.values()):
            self._paths = {uav: [] for uav in self._paths}
            self._log_trails(log_time_ns)
        self._paths = {}
        self._trail_episode = None
        self._trails_logged_ns = None

    def _log(self, made: fox.Channel, data: bytes, log_time_ns: int) -> None:
        made.log(data, log_time=log_time_ns)
        served = made.topic()
        self.counts[served] += 1
        self.bytes_written += len(data)
        if served in LATCHED_TOPICS:
            self._latest[served] = (data, log_time_ns)
        if self.on_sent is not None:
            self.on_sent(served, log_time_ns)

    def _extend_trails(self, data: bytes, log_time_ns: int) -> None:
        try:
            body = codec.decode_json_message(data, run=self.run).body
            episode, uavs = body.get("episode"), body["uavs"]
            points = {int(name.removeprefix("uav_")): tuple(float(v) for v in xyz) for name, xyz in uavs.items()}
        except (codec.DecodeError, KeyError, TypeError, ValueError, AttributeError):
            return  # the recorder notes a poses message it cannot use; the trails skip it
        new_episode = episode != self._trail_episode
        if new_episode:
            self._paths = {uav: [] for uav in self._paths}  # emptied, so that the old trails are deleted once
            self._trail_episode = episode
        for uav, xyz in points.items():
            if len(xyz) == 3:
                self._paths.setdefault(uav, []).append(xyz)
        last = self._trails_logged_ns
        if not (new_episode or last is None or log_time_ns - last >= TRAILS_EVERY_NS or log_time_ns < last):
            return
        self._trails_logged_ns = log_time_ns
        self._log_trails(log_time_ns)
        self._paths = {uav: path for uav, path in self._paths.items() if path}

    def _log_trails(self, log_time_ns: int) -> None:
        if TRAILS_TOPIC not in self._channels:
            self.channel(TRAILS_TOPIC, SCENE_SCHEMA, "json")
        made = self._channels[TRAILS_TOPIC]
        self._log(made, foxglove.encode(foxglove.trail_scene(self._paths, log_time_ns)), log_time_ns)


class ResendOnSubscribe(ServerListener):
    """foxglove-sdk server listener: a client that subscribes to the city or the trails is sent the last one."""

    def __init__(self, channels: LiveChannels) -> None:
        self.channels = channels

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.channels.resend(channel.topic)
