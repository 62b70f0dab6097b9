"""The Zenoh keyspace of a run: every key a process publishes or subscribes to is built here.

Layout, for a run named ``<run>``::

    swarm/<run>/uav/<i>/obs         world -> agent i: camera frame, reward and flags of the last step
    swarm/<run>/uav/<i>/action      agent i -> world (and gateway i): the chosen action
    swarm/<run>/uav/<i>/telemetry   gateway i -> world: what the real vehicle reports
    swarm/<run>/uav/<i>/presence    agent i's liveliness token: the world sees which agents are up
    swarm/<run>/world/<topic>       world -> observers: poses, target, events, status (ground truth)

The router's access control is written in terms of the same functions, so a key built here and a rule
that allows it cannot drift apart.
"""

from __future__ import annotations

ROOT = "swarm"
"""First chunk of every key of the project."""

MAX_RUN_NAME_BYTES = 64
"""Longest run name in UTF-8 bytes; the wire codec stores the name's length in one byte."""

UAV_CHANNELS = ("obs", "action", "telemetry", "presence")
"""Per-UAV channels under ``swarm/<run>/uav/<i>/``."""

WORLD_TOPICS = ("poses", "target", "events", "status")
"""World channels under ``swarm/<run>/world/``."""

_FORBIDDEN_RUN_CHARS = frozenset("*$?#/")


def validate_run_name(run: str) -> str:
    """Return ``run`` if it can be one key chunk and a folder name, else raise ValueError saying why."""
    if not isinstance(run, str) or not run:
        raise ValueError("run name must be a non-empty string")
    bad = sorted(_FORBIDDEN_RUN_CHARS.intersection(run))
    if bad:
        raise ValueError(f"run name {run!r} contains {' '.join(bad)} (not allowed in a Zenoh key chunk)")
    if run.startswith("@"):
        # A chunk starting with '@' is verbatim in Zenoh: wildcards such as swarm/** never match it.
        raise ValueError(f"run name {run!r} must not start with '@'")
    if any(ch.isspace() or not ch.isprintable() for ch in run):
        raise ValueError(f"run name {run!r} must not contain whitespace or control characters")
    if run in (".", ".."):
        raise ValueError(f"run name {run!r} cannot be used as a folder name")
    if len(run.encode("utf-8")) > MAX_RUN_NAME_BYTES:
        raise ValueError(f"run name {run!r} is longer than {MAX_RUN_NAME_BYTES} UTF-8 bytes")
    return run


def validate_uav_index(uav: int) -> int:
    """Return ``uav`` if it is a UAV index (an int >= 0), else raise ValueError."""
    if isinstance(uav, bool) or not isinstance(uav, int) or uav < 0:
        raise ValueError(f"UAV index must be an integer >= 0, got {uav!r}")
    return uav


def run_prefix(run: str) -> str:
    """``swarm/<run>``: the prefix of every key of a run."""
    return f"{ROOT}/{validate_run_name(run)}"


def run_keyexpr(run: str) -> str:
    """``swarm/<run>/**``: every key of a run (what the world and the recorder may see)."""
    return f"{run_prefix(run)}/**"


def uav_key(run: str, uav: int, channel: str) -> str:
    """``swarm/<run>/uav/<i>/<channel>`` for a channel in UAV_CHANNELS."""
    if channel not in UAV_CHANNELS:
        raise ValueError(f"unknown UAV channel {channel!r}; expected one of {', '.join(UAV_CHANNELS)}")
    return f"{run_prefix(run)}/uav/{validate_uav_index(uav)}/{channel}"


def obs_key(run: str, uav: int) -> str:
    """Key on which the world publishes UAV ``uav``'s observations."""
    return uav_key(run, uav, "obs")


def action_key(run: str, uav: int) -> str:
    """Key on which agent ``uav`` publishes its actions."""
    return uav_key(run, uav, "action")


def telemetry_key(run: str, uav: int) -> str:
    """Key on which gateway ``uav`` publishes the vehicle's telemetry."""
    return uav_key(run, uav, "telemetry")


def presence_key(run: str, uav: int) -> str:
    """Key of the liveliness token by which agent ``uav`` shows it is up."""
    return uav_key(run, uav, "presence")


def presence_keyexpr(run: str) -> str:
    """``swarm/<run>/uav/*/presence``: every agent's liveliness token."""
    return every_uav_keyexpr(run, "presence")


def parse_presence_key(key: str, run: str) -> int | None:
    """The UAV index of a presence key of ``run``, or None if ``key`` is not one."""
    head, _, tail = key.partition(f"{run_prefix(run)}/uav/")
    index, _, channel = tail.partition("/")
    if head or channel != "presence" or not index.isdecimal() or index != str(int(index)):
        return None
    return int(index)


def every_uav_keyexpr(run: str, channel: str) -> str:
    """``swarm/<run>/uav/*/<channel>``: one channel of every UAV (the shared-policy baseline's view)."""
    if channel not in UAV_CHANNELS:
        raise ValueError(f"unknown UAV channel {channel!r}; expected one of {', '.join(UAV_CHANNELS)}")
    return f"{run_prefix(run)}/uav/*/{channel}"


def world_key(run: str, topic: str) -> str:
    """``swarm/<run>/world/<topic>`` for a topic in WORLD_TOPICS."""
    if topic not in WORLD_TOPICS:
        raise ValueError(f"unknown world topic {topic!r}; expected one of {', '.join(WORLD_TOPICS)}")
    return f"{run_prefix(run)}/world/{topic}"
