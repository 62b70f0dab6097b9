"""Samples to channels: a run's Zenoh messages, as they come, written to one MCAP file (``SessionRecorder``).

Channels (topic, schema, message encoding); ``<key>`` is the Zenoh key the message came on:

    <key> of uav/<i>/obs        swarm.Observation       swarm-codec  the codec bytes as received (lossless)
    <key> of uav/<i>/action     swarm.Action            swarm-codec  the codec bytes as received (lossless)
    <key> of uav/<i>/telemetry  swarm.Telemetry         json         the gateway's JSON message as received
    <key> of world/<topic>      swarm.World<Topic>      json         the world's JSON message as received
    /uav_<i>/camera             foxglove.RawImage (rgb8) or   protobuf     frame uav_<i>; the image format 'raw-json'
                                foxglove.CompressedImage (png)             writes RawImage in json (the live view's)
    /uav_<i>/reward             swarm.Reward            json         episode, step, seq, reward, flags
    /uav_<i>/action             swarm.ActionChoice      json         episode, step, seq, action and its name
    /uav_<i>/presence           swarm.Presence          json         the agent's liveliness token came or went
    /tf/uav_<i>, /tf/target     foxglove.FrameTransform json         world -> uav_<i> (poses), world -> target
    /city                       foxglove.SceneUpdate    json         buildings, target zone, beacon, UAV markers
    /malformed                  swarm.Malformed         json         a message that did not decode or was too
                                                                     large: its length and its first bytes, base64

Every message carries its sender's sequence number in the MCAP ``sequence`` field (observations and actions:
the codec's; world topics: the body's ``seq``; telemetry, which has none: the count on its channel; derived
channels: their source's). Gaps in a sender's sequence (per key and sender stream id) are counted as
``dropped``. The city is written when the world's ``world_start`` event comes (or at start from a given
scenario) and again at each new episode, so a viewer that seeks finds it.

No message stops the recorder. A message longer than its key's cap (``size_cap``: an observation of the
world's frame size with room to spare, an action, a JSON message) is not decoded: its length and first
``MALFORMED_KEEP_BYTES`` bytes go to /malformed. A message that decodes but whose derived channels cannot be
written (a frame that is not RGB, a failing conversion) is still recorded byte for byte on its key channel and
counted as ``undrawn``.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from swarm import __version__
from swarm.fabric import codec, keyspace
from swarm.recording import foxglove
from swarm.recording.mcap_io import McapFileWriter, SchemaSpec
from swarm.recording.schemas import (
    ACTION_CHOICE_SCHEMA,
    ACTION_SCHEMA,
    CITY_TOPIC,
    CODEC_ENCODING,
    FORMAT_VERSION,
    IMAGE_SCHEMAS,
    MALFORMED_SCHEMA,
    MALFORMED_TOPIC,
    OBSERVATION_SCHEMA,
    OTHER_WORLD_SCHEMA,
    PRESENCE_SCHEMA,
    RECORDING_FORMAT,
    REWARD_SCHEMA,
    SCENE_SCHEMA,
    TARGET_POSE_TOPIC,
    TELEMETRY_SCHEMA,
    TRANSFORM_SCHEMA,
    WORLD_SCHEMAS,
    action_topic,
    camera_topic,
    parse_key,
    pose_topic,
    presence_topic,
    reward_topic,
)

MALFORMED_KEEP_BYTES = 4096
"""Bytes of a malformed or oversized message kept under /malformed (with its full length)."""
ACTION_CAP_BYTES = 1024
"""Longest action message recorded (an action is about 50 bytes with the run name)."""
JSON_CAP_BYTES = 1 << 20
"""Longest JSON message (world topics, telemetry) recorded; world_start carries the whole world config."""
OBSERVATION_MARGIN_BYTES = 4096
"""Room in an observation's cap above its frame (headers, run name, fields a later codec version adds)."""


def observation_cap(image_size: int) -> int:
    """Longest observation recorded for a world of ``image_size`` x ``image_size`` RGB frames."""
    return OBSERVATION_MARGIN_BYTES + 3 * image_size * image_size


# --- sequence accounting -----------------------------------------------------------------------------------


@dataclass
class _StreamState:
    last: int
    gaps: list[tuple[int, int]] = field(default_factory=list)
    """Ranges (first, last) of sequence numbers skipped so far, so that a late message can fill its gap."""


@dataclass
class SequenceTracker:
    """Per key and sender stream: which sequence numbers were never seen."""

    dropped: dict[str, int] = field(default_factory=dict)
    """Sequence numbers skipped between two messages of one sender and never seen later, by key."""
    before_start: dict[str, int] = field(default_factory=dict)
    """Sequence numbers a sender used before its first message seen here (seq starts at 1), by key."""
    out_of_order: dict[str, int] = field(default_factory=dict)
    """Messages whose sequence number was not above the last one seen (late or duplicate), by key."""
    _streams: dict[tuple[str, int], _StreamState] = field(default_factory=dict, repr=False)

    def see(self, key: str, stream: int, seq: int) -> None:
        state = self._streams.get((key, stream))
        if state is None:
            self._streams[(key, stream)] = _StreamState(seq)
            self.before_start[key] = self.before_start.get(key, 0) + max(seq - 1, 0)
            self.dropped.setdefault(key, 0)
        elif seq > state.last:
            if seq > state.last + 1:
                state.gaps.append((state.last + 1, seq - 1))
                self.dropped[key] += seq - state.last - 1
            state.last = seq
        else:
            self.out_of_order[key] = self.out_of_order.get(key, 0) + 1
            self._fill(key, state, seq)

    def _fill(self, key: str, state: _StreamState, seq: int) -> None:
        for index, (low, high) in enumerate(state.gaps):
            if low <= seq <= high:
                state.gaps[index : index + 1] = [r for r in ((low, seq - 1), (seq + 1, high)) if r[0] <= r[1]]
                self.dropped[key] -= 1
                return


@dataclass
class RecordingReport:
    """What a recording holds and what it never saw."""

    path: str
    finished: bool
    bytes: int
    counts: dict[str, int]
    dropped: dict[str, int]
    before_start: dict[str, int]
    out_of_order: dict[str, int]
    malformed: dict[str, int]
    undrawn: dict[str, int] = field(default_factory=dict)
    """Messages recorded on their key whose derived channels (camera, reward, ...) could not be written, by key."""

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["messages"] = sum(self.counts.values())
        out["total_dropped"] = self.total_dropped
        return out

    def lines(self) -> list[str]:
        width = max((len(topic) for topic in self.counts), default=5)
        state = "finished" if self.finished else "NOT finished"
        lines = [
            f"recording {self.path}: {state}, {sum(self.counts.values())} messages in {len(self.counts)} "
            f"channels, {self.bytes} bytes"
        ]
        lines += [f"  {topic:<{width}}  {count:>8}" for topic, count in sorted(self.counts.items())]
        lines.append(
            f"dropped {self.total_dropped} (sequence numbers never seen), before start "
            f"{sum(self.before_start.values())}, out of order {sum(self.out_of_order.values())}, "
            f"malformed {sum(self.malformed.values())}, not drawn {sum(self.undrawn.values())}"
        )
        lines += [f"  dropped on {key}: {n}" for key, n in sorted(self.dropped.items()) if n]
        return lines


# --- samples to channels -----------------------------------------------------------------------------------


class SessionRecorder:
    """Turns one run's samples into MCAP channels. No Zenoh here: the Recorder (or a test) feeds it."""

    def __init__(
        self,
        writer: McapFileWriter,
        run: str,
        *,
        image_format: str = "raw-json",
        config: Mapping[str, Any] | None = None,
    ) -> None:
        """``image_format``: one of ``foxglove.IMAGE_FORMATS``; by default 'raw-json', what the live view serves (the
        recorder process passes its own, protobuf 'raw' unless told otherwise)."""
        if image_format not in foxglove.IMAGE_FORMATS:
            raise ValueError(
                f"image_format={image_format!r} is unknown: one of {', '.join(foxglove.IMAGE_FORMATS)} is allowed"
            )
        self.writer = writer
        self.run = keyspace.validate_run_name(run)
        self.image_format = image_format
        self._image = foxglove.IMAGE_BUILDERS[image_format]
        self._image_schema = IMAGE_SCHEMAS[image_format]
        self._image_encoding = foxglove.IMAGE_ENCODINGS[image_format]
        self.sequences = SequenceTracker()
        self.malformed: dict[str, int] = {}
        self.undrawn: dict[str, int] = {}
        self._observation_cap = observation_cap(84)
        self.uavs: set[int] = set()
        """Every UAV index seen so far (keys, presence tokens, the world's config)."""
        self._channel_counts: dict[str, int] = {}
        self._world_config: dict[str, Any] | None = None
        self._episode = 0
        """Episode of the last observation."""
        self._city_seed: int | None = None
        """City of the latest poses, for worlds that draw a city per episode (None: the config's own)."""
        self._city_episode: int | None = None
        """Episode during which the city was last written."""
        from swarm.fabric.actions import ACTION_NAMES

        self._action_names = ACTION_NAMES
        self._uav_handlers = {"obs": self._on_observation, "action": self._on_action, "telemetry": self._on_telemetry}
        writer.metadata(
            "swarm",
            {
                "format": RECORDING_FORMAT,
                "format_version": str(FORMAT_VERSION),
                "software": "uav-swarm",
                "version": __version__,
                "run": self.run,
                "image_format": image_format,
                "codec_version": str(codec.VERSION),
                "recorder_config": json.dumps(dict(config or {}), sort_keys=True, default=str),
                "started_unix_ns": str(time.time_ns()),
            },
        )

    # --- entry points ---

    def size_cap(self, key: str) -> int:
        """Longest message of ``key`` that is decoded and recorded; a longer one is kept clipped under /malformed."""
        if key.endswith("/obs"):
            return self._observation_cap
        if key.endswith("/action"):
            return ACTION_CAP_BYTES
        return JSON_CAP_BYTES

    def clip(self, key: str, payload: bytes) -> tuple[bytes, int]:
        """(what to keep of ``payload``, its length): a message above its key's cap is cut to what /malformed
        keeps, so that a flood of large messages queues no more than that."""
        size = len(payload)
        if size > self.size_cap(key):
            return payload[:MALFORMED_KEEP_BYTES], size
        return payload, size

    def on_sample(self, key: str, payload: bytes, log_time_ns: int, *, size: int | None = None) -> None:
        """Record one sample of ``key``; never raises on what a peer sent (bad input is kept under /malformed).

        ``size`` is the message's length when ``payload`` was already clipped (see ``clip``).
        """
        size = len(payload) if size is None else size
        try:
            self._on_sample(key, payload, log_time_ns, size)
        except Exception as exc:  # noqa: BLE001 - a message must never stop the recorder
            self.undrawn[key] = self.undrawn.get(key, 0) + 1
            with contextlib.suppress(Exception):  # counted above; the note is best effort
                self._note(key, f"not recorded: {exc!r}", log_time_ns)

    def _on_sample(self, key: str, payload: bytes, log_time_ns: int, size: int) -> None:
        parsed = parse_key(key, self.run)
        if parsed is None:
            self._malformed(key, "key", "not a key of this run's layout", payload, log_time_ns, size)
            return
        if size > self.size_cap(key):
            detail = f"{size} bytes, above the {self.size_cap(key)} bytes recorded on this key"
            self._malformed(key, "size", detail, payload, log_time_ns, size)
            return
        area, uav, name = parsed
        if area == "uav":
            self.uavs.add(uav)
            handler = self._uav_handlers.get(name)
            if handler is None:
                self._malformed(key, "key", f"unknown UAV channel {name!r}", payload, log_time_ns)
            else:
                handler(key, uav, payload, log_time_ns)
        else:
            self._on_world(key, name, payload, log_time_ns)

    def on_presence(self, uav: int, present: bool, log_time_ns: int) -> None:
        self.uavs.add(uav)
        body = {"uav": uav, "present": present}
        self._write(
            presence_topic(uav),
            PRESENCE_SCHEMA,
            "json",
            log_time_ns,
            foxglove.encode(body),
            self._next_count(presence_topic(uav)),
        )

    def use_world_config(self, world_config: Mapping[str, Any], log_time_ns: int, *, source: str) -> None:
        """Know the world's config (from world_start or a scenario): metadata, UAV count, the city."""
        self._world_config = dict(world_config)
        image_size = self._world_config.get("image_size")
        if isinstance(image_size, int) and not isinstance(image_size, bool) and 0 < image_size <= 4096:
            self._observation_cap = observation_cap(image_size)
        self.writer.metadata(f"world_config.{source}", {"world_config": json.dumps(self._world_config)})
        starts = self._world_config.get("starts")
        if isinstance(starts, list | tuple):
            self.uavs.update(range(len(starts)))
        self._write_city(log_time_ns)

    def finish(self) -> RecordingReport:
        """Close the file (safe twice) and say what it holds."""
        self.writer.finish()
        return self.report()

    def report(self) -> RecordingReport:
        return RecordingReport(
            path=str(self.writer.path),
            finished=self.writer.finished,
            bytes=self.writer.bytes_written,
            counts=dict(self.writer.counts),
            dropped=dict(self.sequences.dropped),
            before_start=dict(self.sequences.before_start),
            out_of_order=dict(self.sequences.out_of_order),
            malformed=dict(self.malformed),
            undrawn=dict(self.undrawn),
        )

    # --- per channel ---

    def _on_observation(self, key: str, uav: int, payload: bytes, t: int) -> None:
        try:
            msg = codec.decode_observation(payload, run=self.run)
        except codec.DecodeError as exc:
            self._malformed(key, exc.fault.value, str(exc), payload, t)
            return
        self._write(key, OBSERVATION_SCHEMA, CODEC_ENCODING, t, payload, msg.seq, {"uav": str(uav)})
        self.sequences.see(key, msg.stream, msg.seq)
        reward = {
            "episode": msg.episode,
            "step": msg.step,
            "seq": msg.seq,
            "stream": msg.stream,
            "reward": msg.reward,
            "terminated": msg.terminated,
            "truncated": msg.truncated,
            "run_step": msg.run_step,
        }
        self._write(reward_topic(uav), REWARD_SCHEMA, "json", t, foxglove.encode(reward), msg.seq)
        self._episode = msg.episode
        if self._world_config is not None and msg.episode != self._city_episode:
            self._write_city(t)
        try:
            image = self._image(msg.frame, foxglove.uav_frame(uav), t)
        except Exception as exc:  # noqa: BLE001 - the message is recorded above; only its picture is missing
            self.undrawn[key] = self.undrawn.get(key, 0) + 1
            self._note(key, f"frame not drawn: {exc}", t)
            return
        self._write(camera_topic(uav), self._image_schema, self._image_encoding, t, image, msg.seq)

    def _on_action(self, key: str, uav: int, payload: bytes, t: int) -> None:
        try:
            msg = codec.decode_action(payload, run=self.run)
        except codec.DecodeError as exc:
            self._malformed(key, exc.fault.value, str(exc), payload, t)
            return
        self._write(key, ACTION_SCHEMA, CODEC_ENCODING, t, payload, msg.seq, {"uav": str(uav)})
        self.sequences.see(key, msg.stream, msg.seq)
        choice = {
            "episode": msg.episode,
            "step": msg.step,
            "seq": msg.seq,
            "stream": msg.stream,
            "action": msg.action,
            "name": self._action_names[msg.action],
        }
        self._write(action_topic(uav), ACTION_CHOICE_SCHEMA, "json", t, foxglove.encode(choice), msg.seq)

    def _on_telemetry(self, key: str, uav: int, payload: bytes, t: int) -> None:
        try:
            codec.decode_json_message(payload, run=self.run)
        except codec.DecodeError as exc:
            self._malformed(key, exc.fault.value, str(exc), payload, t)
            return
        self._write(key, TELEMETRY_SCHEMA, "json", t, payload, self._next_count(key), {"uav": str(uav)})

    def _on_world(self, key: str, topic: str, payload: bytes, t: int) -> None:
        try:
            msg = codec.decode_json_message(payload, run=self.run)
        except codec.DecodeError as exc:
            self._malformed(key, exc.fault.value, str(exc), payload, t)
            return
        body = msg.body
        seq, stream = body.get("seq"), body.get("stream")
        counted = isinstance(seq, int) and isinstance(stream, int) and not isinstance(seq, bool)
        self._write(
            key,
            WORLD_SCHEMAS.get(topic, OTHER_WORLD_SCHEMA),
            "json",
            t,
            payload,
            seq if counted else self._next_count(key),
        )
        if counted:
            self.sequences.see(key, stream, seq)
        try:
            if topic == "poses":
                city_seed = body.get("city_seed")
                if isinstance(city_seed, int) and not isinstance(city_seed, bool) and city_seed != self._city_seed:
                    # a world that draws its city per episode (a pool): the scene follows the city flown
                    self._city_seed = city_seed
                    self._write_city(t)
                for name, position in body["uavs"].items():
                    uav = int(name.removeprefix("uav_"))
                    transform = foxglove.frame_transform(foxglove.uav_frame(uav), position, t)
                    self._write(
                        pose_topic(uav),
                        TRANSFORM_SCHEMA,
                        "json",
                        t,
                        foxglove.encode(transform),
                        seq if counted else 0,
                    )
            elif topic == "target":
                x, y = body["xy"]
                transform = foxglove.frame_transform(foxglove.TARGET_FRAME, (x, y, 0.0), t)
                self._write(
                    TARGET_POSE_TOPIC,
                    TRANSFORM_SCHEMA,
                    "json",
                    t,
                    foxglove.encode(transform),
                    seq if counted else 0,
                )
            elif topic == "events" and body.get("event") == "world_start":
                self.writer.metadata(
                    "world_start",
                    {
                        "scenario": str(body.get("scenario", "")),
                        "server_config": json.dumps(body.get("server_config", {})),
                        "stream": str(stream),
                    },
                )
                self.use_world_config(body["world_config"], t, source="world_start")
        except Exception as exc:  # noqa: BLE001 - the message is recorded above; only what derives from it is missing
            self.undrawn[key] = self.undrawn.get(key, 0) + 1
            self._note(key, f"{topic} body not usable: {exc!r}", t)

    # --- helpers ---

    def _write_city(self, t: int) -> None:
        if self._world_config is None:
            return
        from world import WorldConfig, generate_city

        try:
            config = WorldConfig().replace(**self._world_config)
            if self._city_seed is not None:
                config = config.replace(city_seed=self._city_seed)
        except (TypeError, ValueError) as exc:
            self._note(CITY_TOPIC, f"world config not usable for the city: {exc}", t)
            return
        scene = foxglove.city_scene(generate_city(config), config.n_uavs, config.target_height_m, t)
        self._write(CITY_TOPIC, SCENE_SCHEMA, "json", t, foxglove.encode(scene), self._next_count(CITY_TOPIC))
        self._city_episode = self._episode

    def _malformed(
        self, key: str, fault: str, detail: str, payload: bytes, t: int, size: int | None = None, count: bool = True
    ) -> None:
        if count:
            self.malformed[key] = self.malformed.get(key, 0) + 1
        kept = payload[:MALFORMED_KEEP_BYTES]
        body = {
            "key": key,
            "fault": fault,
            "detail": detail,
            "length": len(payload) if size is None else size,
            "data": base64.b64encode(kept).decode("ascii"),
        }
        self._write(
            MALFORMED_TOPIC, MALFORMED_SCHEMA, "json", t, foxglove.encode(body), self._next_count(MALFORMED_TOPIC)
        )

    def _note(self, key: str, detail: str, t: int) -> None:
        """A note under /malformed about a message recorded on its key (counted by the caller, not as malformed)."""
        self._malformed(key, "derived", detail, b"", t, count=False)

    def _next_count(self, topic: str) -> int:
        self._channel_counts[topic] = self._channel_counts.get(topic, 0) + 1
        return self._channel_counts[topic]

    def _write(
        self,
        topic: str,
        schema: SchemaSpec,
        encoding: str,
        t: int,
        data: bytes,
        sequence: int,
        metadata: dict[str, str] | None = None,
    ) -> None:
        self.writer.channel(topic, schema, encoding, metadata)
        self.writer.write(topic, t, data, sequence=sequence)
