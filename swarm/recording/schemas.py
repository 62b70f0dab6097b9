"""What a recording holds: its format constants, its topics, and the schema of every channel.

The recorder writes these channels, inspection and playback read them back by these names; see
``swarm.recording.recorder`` for the table of channels.
"""

from __future__ import annotations

import functools
from typing import Any

import foxglove.messages as foxglove_sdk

from swarm import __version__
from swarm.fabric import codec, keyspace
from swarm.recording import foxglove
from swarm.recording.mcap_io import SchemaSpec

RECORDING_FORMAT = "uav-swarm-recording"
"""Value of ``format`` in the file's ``swarm`` metadata: how inspect and replay know a recording of theirs."""
FORMAT_VERSION = 2
"""Version of the layout written. 2: camera channels in protobuf (a channel's message encoding says which)."""
READ_VERSIONS = (1, 2)
"""Versions this software reads: version 1 wrote its camera channels in JSON, which the readers still decode."""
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


@functools.lru_cache(maxsize=4096)
def parse_key(key: str, run: str) -> tuple[str, int | None, str] | None:
    """``('uav', i, channel)`` or ``('world', None, topic)`` for a key of ``run``; None for any other key.

    Remembered for the last keys asked about: a run has a few keys, each parsed for every message on it."""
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
    return SchemaSpec(title, "jsonschema", foxglove.schema_bytes(schema))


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


def _protobuf(message: type) -> SchemaSpec:
    """The schema of a foxglove-sdk message type in protobuf: its name and its FileDescriptorSet."""
    schema = message.get_schema()
    return SchemaSpec(schema.name, schema.encoding, bytes(schema.data))


IMAGE_SCHEMAS = {
    "raw": _protobuf(foxglove_sdk.RawImage),
    "png": _protobuf(foxglove_sdk.CompressedImage),
    "raw-json": SchemaSpec("foxglove.RawImage", "jsonschema", foxglove.schema_bytes(foxglove.RAW_IMAGE_SCHEMA)),
}
"""Schema of the camera channels of each image format (``foxglove.IMAGE_FORMATS``)."""
TRANSFORM_SCHEMA = SchemaSpec(
    "foxglove.FrameTransform", "jsonschema", foxglove.schema_bytes(foxglove.FRAME_TRANSFORM_SCHEMA)
)
SCENE_SCHEMA = SchemaSpec(
    "foxglove.SceneUpdate", "jsonschema", foxglove.schema_bytes(foxglove.SCENE_UPDATE_SCHEMA)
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
    "A message that did not decode or was too large (its length and first bytes, base64), or a note about one",
    {
        "key": _STR,
        "fault": _STR,
        "detail": _STR,
        "length": _INT,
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
            "city_seed": _INT,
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
            "city_seed": _INT,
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
