"""The recorder: one run's Zenoh traffic in one MCAP file, written as the read-only ``recorder`` role.

Channels (topic, schema, message encoding); ``<key>`` is the Zenoh key the message came on:

    <key> of uav/<i>/obs        swarm.Observation       swarm-codec  the codec bytes as received (lossless)
    <key> of uav/<i>/action     swarm.Action            swarm-codec  the codec bytes as received (lossless)
    <key> of uav/<i>/telemetry  swarm.Telemetry         json         the gateway's JSON message as received
    <key> of world/<topic>      swarm.World<Topic>      json         the world's JSON message as received
    /uav_<i>/camera             foxglove.RawImage (rgb8) or foxglove.CompressedImage (png)   json, frame uav_<i>
    /uav_<i>/reward             swarm.Reward            json         episode, step, seq, reward, flags
    /uav_<i>/action             swarm.ActionChoice      json         episode, step, seq, action and its name
    /uav_<i>/presence           swarm.Presence          json         the agent's liveliness token came or went
    /tf/uav_<i>, /tf/target     foxglove.FrameTransform json         world -> uav_<i> (poses), world -> target
    /city                       foxglove.SceneUpdate    json         buildings, target zone, beacon, UAV markers
    /malformed                  swarm.Malformed         json         a message that did not decode, base64

Every message carries its sender's sequence number in the MCAP ``sequence`` field (observations and actions:
the codec's; world topics: the body's ``seq``; telemetry, which has none: the count on its channel; derived
channels: their source's). Gaps in a sender's sequence (per key and sender stream id) are counted as
``dropped``. The city is written when the world's ``world_start`` event comes (or at start from a given
scenario) and again at each new episode, so a viewer that seeks finds it.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm import __version__, codec, foxglove_json, keyspace
from swarm.fabric import DEFAULT_ENDPOINT
from swarm.mcap_io import DEFAULT_CHUNK_INTERVAL_S, DEFAULT_CHUNK_SIZE, McapFileWriter, SchemaSpec

RECORDING_FORMAT = "uav-swarm-recording"
"""Value of ``format`` in the file's ``swarm`` metadata: how inspect and replay know a recording of theirs."""
FORMAT_VERSION = 1
LIBRARY = f"swarm-recorder/{__version__}"
CODEC_ENCODING = "swarm-codec"
"""Message encoding of the lossless channels: the bytes of `swarm.codec` (described by the schema data)."""
CITY_TOPIC = "/city"
TARGET_POSE_TOPIC = "/tf/target"
MALFORMED_TOPIC = "/malformed"


def camera_topic(uav: int) -> str:
    return f"/uav_{uav}/camera"


def reward_topic(uav: int) -> str:
    return f"/uav_{uav}/reward"


def action_topic(uav: int) -> str:
    return f"/uav_{uav}/action"


def presence_topic(uav: int) -> str:
    return f"/uav_{uav}/presence"


def pose_topic(uav: int) -> str:
    return f"/tf/uav_{uav}"


def parse_key(key: str, run: str) -> tuple[str, int | None, str] | None:
    """``('uav', i, channel)`` or ``('world', None, topic)`` for a key of ``run``; None for any other key."""
    prefix = f"{keyspace.run_prefix(run)}/"
    if not key.startswith(prefix):
        return None
    parts = key[len(prefix) :].split("/")
    if len(parts) == 3 and parts[0] == "uav" and parts[1].isdecimal() and parts[1] == str(int(parts[1])):
        return ("uav", int(parts[1]), parts[2])
    if len(parts) == 2 and parts[0] == "world":
        return ("world", None, parts[1])
    return None


# --- schemas -----------------------------------------------------------------------------------------------


def _json(title: str, description: str, properties: dict[str, Any]) -> SchemaSpec:
    schema = {"title": title, "description": description, "type": "object", "properties": properties}
    return SchemaSpec(title, "jsonschema", foxglove_json.schema_bytes(schema))


def _envelope(title: str, description: str, kind: str | None, body: dict[str, Any]) -> SchemaSpec:
    """Schema of a `swarm.codec` JSON message: {schema, kind, run, body}."""
    kind_schema: dict[str, Any] = {"type": "string"} if kind is None else {"const": kind}
    return _json(
        title,
        description,
        {
            "schema": {"type": "integer", "description": "JSON message schema version"},
            "kind": kind_schema,
            "run": {"type": "string", "description": "run name"},
            "body": {"type": "object", "properties": body},
        },
    )


_INT = {"type": "integer"}
_NUM = {"type": "number"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}
_COUNTERS = {"seq": _INT, "stream": _INT}

OBSERVATION_SCHEMA = SchemaSpec("swarm.Observation", CODEC_ENCODING, (codec.__doc__ or "").encode("utf-8"))
ACTION_SCHEMA = SchemaSpec("swarm.Action", CODEC_ENCODING, (codec.__doc__ or "").encode("utf-8"))
IMAGE_SCHEMAS = {
    "raw": SchemaSpec("foxglove.RawImage", "jsonschema", foxglove_json.schema_bytes(foxglove_json.RAW_IMAGE_SCHEMA)),
    "png": SchemaSpec(
        "foxglove.CompressedImage", "jsonschema", foxglove_json.schema_bytes(foxglove_json.COMPRESSED_IMAGE_SCHEMA)
    ),
}
TRANSFORM_SCHEMA = SchemaSpec(
    "foxglove.FrameTransform", "jsonschema", foxglove_json.schema_bytes(foxglove_json.FRAME_TRANSFORM_SCHEMA)
)
SCENE_SCHEMA = SchemaSpec(
    "foxglove.SceneUpdate", "jsonschema", foxglove_json.schema_bytes(foxglove_json.SCENE_UPDATE_SCHEMA)
)
REWARD_SCHEMA = _json(
    "swarm.Reward",
    "Reward and end flags of one UAV's last step, from its observation",
    {
        "episode": _INT,
        "step": _INT,
        "seq": _INT,
        "stream": _INT,
        "reward": _NUM,
        "terminated": _BOOL,
        "truncated": _BOOL,
        "run_step": {"type": "integer", "description": "world steps of the run before this observation"},
    },
)
ACTION_CHOICE_SCHEMA = _json(
    "swarm.ActionChoice",
    "The action an agent chose for (episode, step)",
    {
        "episode": _INT,
        "step": _INT,
        "seq": _INT,
        "stream": _INT,
        "action": _INT,
        "name": _STR,
    },
)
PRESENCE_SCHEMA = _json(
    "swarm.Presence", "An agent's liveliness token appeared or went away", {"uav": _INT, "present": _BOOL}
)
MALFORMED_SCHEMA = _json(
    "swarm.Malformed",
    "A message that did not decode, kept as base64",
    {
        "key": _STR,
        "fault": _STR,
        "detail": _STR,
        "data": {"type": "string", "contentEncoding": "base64"},
    },
)
TELEMETRY_SCHEMA = _envelope(
    "swarm.Telemetry",
    "What a MAVLink gateway reports of its vehicle",
    None,
    {
        "uav": _INT,
        "status": _STR,
        "armed": _BOOL,
        "mode": _STR,
        "position_ned_m": {},
        "offset_world_m": {},
        "last_step": {},
        "counters": {"type": "object"},
        "error": {},
    },
)
WORLD_SCHEMAS = {
    "events": _envelope(
        "swarm.WorldEvents",
        "World events: world_start, uav_done, episode_end",
        "events",
        {
            "event": {"enum": ["world_start", "uav_done", "episode_end"]},
            "episode": _INT,
            "step": _INT,
            "steps": _INT,
            "uav": _INT,
            "outcome": _STR,
            "outcomes": {"type": "object"},
            "success": _BOOL,
            "reward": _NUM,
            "path_length_m": _NUM,
            "scenario": _STR,
            "world_config": {"type": "object"},
            "server_config": {"type": "object"},
            **_COUNTERS,
        },
    ),
    "poses": _envelope(
        "swarm.WorldPoses",
        "Positions (x east, y north, z up; m) of the UAVs that flew",
        "poses",
        {
            "episode": _INT,
            "step": _INT,
            "uavs": {"type": "object", "additionalProperties": {"type": "array"}},
            **_COUNTERS,
        },
    ),
    "target": _envelope(
        "swarm.WorldTarget",
        "Position of the moving target",
        "target",
        {
            "episode": _INT,
            "step": _INT,
            "xy": {"type": "array", "items": _NUM},
            **_COUNTERS,
        },
    ),
    "status": _envelope(
        "swarm.WorldStatus",
        "Counters of the world server",
        "status",
        {
            "episode": _INT,
            "step": _INT,
            "total_steps": _INT,
            "episodes_done": _INT,
            "successes": _INT,
            "success_rate": {},
            "missed_actions": _INT,
            "dropped": _INT,
            "steps_per_s": _NUM,
            "state": _STR,
            **_COUNTERS,
        },
    ),
}
OTHER_WORLD_SCHEMA = _envelope("swarm.WorldMessage", "A world JSON message of another kind", None, {})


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
            f"malformed {sum(self.malformed.values())}"
        )
        lines += [f"  dropped on {key}: {n}" for key, n in sorted(self.dropped.items()) if n]
        return lines


# --- samples to channels -----------------------------------------------------------------------------------


class SessionRecorder:
    """Turns one run's samples into MCAP channels. No Zenoh here: the Recorder (or a test) feeds it."""

    def __init__(
        self, writer: McapFileWriter, run: str, *, image_format: str = "raw", config: Mapping[str, Any] | None = None
    ) -> None:
        if image_format not in foxglove_json.IMAGE_FORMATS:
            raise ValueError(
                f"image_format={image_format!r} is unknown: one of {', '.join(foxglove_json.IMAGE_FORMATS)} is allowed"
            )
        self.writer = writer
        self.run = keyspace.validate_run_name(run)
        self.image_format = image_format
        self._image = foxglove_json.raw_image if image_format == "raw" else foxglove_json.png_image
        self.sequences = SequenceTracker()
        self.malformed: dict[str, int] = {}
        self.uavs: set[int] = set()
        """Every UAV index seen so far (keys, presence tokens, the world's config)."""
        self._channel_counts: dict[str, int] = {}
        self._world_config: dict[str, Any] | None = None
        self._episode = 0
        """Episode of the last observation."""
        self._city_episode: int | None = None
        """Episode during which the city was last written."""
        from world.motion import ACTION_NAMES

        self._action_names = ACTION_NAMES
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

    def on_sample(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Record one sample of ``key``; never raises on bad input (it is kept under /malformed)."""
        parsed = parse_key(key, self.run)
        if parsed is None:
            self._malformed(key, "key", "not a key of this run's layout", payload, log_time_ns)
            return
        area, uav, name = parsed
        if area == "uav":
            self.uavs.add(uav)
            handler = {"obs": self._on_observation, "action": self._on_action, "telemetry": self._on_telemetry}.get(
                name
            )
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
            foxglove_json.encode(body),
            self._next_count(presence_topic(uav)),
        )

    def use_world_config(self, world_config: Mapping[str, Any], log_time_ns: int, *, source: str) -> None:
        """Know the world's config (from world_start or a scenario): metadata, UAV count, the city."""
        self._world_config = dict(world_config)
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
        image = self._image(msg.frame, foxglove_json.uav_frame(uav), t)
        self._write(
            camera_topic(uav), IMAGE_SCHEMAS[self.image_format], "json", t, foxglove_json.encode(image), msg.seq
        )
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
        self._write(reward_topic(uav), REWARD_SCHEMA, "json", t, foxglove_json.encode(reward), msg.seq)
        self._episode = msg.episode
        if self._world_config is not None and msg.episode != self._city_episode:
            self._write_city(t)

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
        self._write(action_topic(uav), ACTION_CHOICE_SCHEMA, "json", t, foxglove_json.encode(choice), msg.seq)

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
                for name, position in body["uavs"].items():
                    uav = int(name.removeprefix("uav_"))
                    transform = foxglove_json.frame_transform(foxglove_json.uav_frame(uav), position, t)
                    self._write(
                        pose_topic(uav),
                        TRANSFORM_SCHEMA,
                        "json",
                        t,
                        foxglove_json.encode(transform),
                        seq if counted else 0,
                    )
            elif topic == "target":
                x, y = body["xy"]
                transform = foxglove_json.frame_transform(foxglove_json.TARGET_FRAME, (x, y, 0.0), t)
                self._write(
                    TARGET_POSE_TOPIC,
                    TRANSFORM_SCHEMA,
                    "json",
                    t,
                    foxglove_json.encode(transform),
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
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            # The message itself is recorded above; only what is derived from it is missing.
            self.malformed[key] = self.malformed.get(key, 0) + 1
            self._note(key, f"{topic} body not usable: {exc!r}", t)

    # --- helpers ---

    def _write_city(self, t: int) -> None:
        if self._world_config is None:
            return
        from world import WorldConfig, generate_city

        try:
            config = WorldConfig().replace(**self._world_config)
        except (TypeError, ValueError) as exc:
            self._note(CITY_TOPIC, f"world config not usable for the city: {exc}", t)
            return
        scene = foxglove_json.city_scene(generate_city(config), config.n_uavs, config.target_height_m, t)
        self._write(CITY_TOPIC, SCENE_SCHEMA, "json", t, foxglove_json.encode(scene), self._next_count(CITY_TOPIC))
        self._city_episode = self._episode

    def _malformed(self, key: str, fault: str, detail: str, payload: bytes, t: int) -> None:
        self.malformed[key] = self.malformed.get(key, 0) + 1
        body = {"key": key, "fault": fault, "detail": detail, "data": base64.b64encode(payload).decode("ascii")}
        self._write(
            MALFORMED_TOPIC, MALFORMED_SCHEMA, "json", t, foxglove_json.encode(body), self._next_count(MALFORMED_TOPIC)
        )

    def _note(self, key: str, detail: str, t: int) -> None:
        self._malformed(key, "derived", detail, b"", t)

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


# --- the process -------------------------------------------------------------------------------------------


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
        if self.image_format not in foxglove_json.IMAGE_FORMATS:
            raise ValueError(
                f"image_format={self.image_format!r} is unknown: one of "
                f"{', '.join(foxglove_json.IMAGE_FORMATS)} is allowed"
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
        import zenoh

        cfg = self.cfg
        inbox = self._inbox
        if cfg.scenario is not None:
            from world import load_scenario

            recorder.use_world_config(load_scenario(cfg.scenario).to_dict(), time.time_ns(), source="scenario")
        if cfg.agents is not None:
            recorder.uavs.update(range(cfg.agents))

        def on_run_sample(sample: Any) -> None:
            inbox.put(("run", str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        def on_exact_sample(sample: Any) -> None:
            inbox.put(("exact", str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        def on_token(sample: Any) -> None:
            inbox.put(("token", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time_ns()))

        subscribers = [session.declare_subscriber(keyspace.run_keyexpr(cfg.run), on_run_sample)]
        subscribers.append(
            session.liveliness().declare_subscriber(keyspace.presence_keyexpr(cfg.run), on_token, history=True)
        )
        exact: set[int] = set()

        def subscribe_new_uavs() -> None:
            for uav in sorted(recorder.uavs - exact):
                for key in (keyspace.action_key(cfg.run, uav), keyspace.telemetry_key(cfg.run, uav)):
                    subscribers.append(session.declare_subscriber(key, on_exact_sample))
                exact.add(uav)

        def handle(item: tuple[str, str, Any, int]) -> None:
            source, key, payload, t = item
            if source == "token":
                uav = keyspace.parse_presence_key(key, cfg.run)
                if uav is not None:
                    recorder.on_presence(uav, payload, t)
                return
            parsed = parse_key(key, cfg.run)
            # Actions and telemetry come through their exact subscriptions; the wildcard's copy is a duplicate.
            if source == "run" and parsed is not None and parsed[0] == "uav" and parsed[2] in ("action", "telemetry"):
                return
            recorder.on_sample(key, payload, t)

        subscribe_new_uavs()
        self.announce(f"ready: recorder run={cfg.run} out={cfg.out} image={cfg.image_format}")
        try:
            while not self._stop.is_set():
                try:
                    item = inbox.get(timeout=0.1)
                except queue.Empty:
                    recorder.writer.tick()
                    continue
                handle(item)
                if recorder.uavs - exact:
                    subscribe_new_uavs()
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
            # No callback runs after the undeclarations: what is queued is all there is.
            while True:
                try:
                    handle(inbox.get_nowait())
                except queue.Empty:
                    break
