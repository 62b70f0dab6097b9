"""Wire format of the messages on a run's keys, and a receiver that drops and counts bad ones.

Binary messages (observations, actions), all little-endian::

    envelope  magic "SWRM" (4s) | version (B) | message type (B) | body length (I)     10 bytes
    crc32     CRC-32 of the envelope and the body (I)                                   4 bytes
    body      observation: stream (I) episode (I) step (I) sequence (Q) reward (d) flags (B)
                           applied (B) height (H) width (H) channels (B) run length (B) run step (Q)
                           | run | frame (uint8, HWC)
              action:      stream (I) episode (I) step (I) sequence (Q) action (B) run length (B) | run

``stream`` is picked at random by a sender when it starts, so a receiver can tell a restarted sender,
whose sequence numbers start again from zero, from a stale message of the current one.

An observation's flags are terminated (0x01), truncated (0x02) and resent (0x04: the world sent this
(episode, step) again, to an agent that rejoined; not a new step). ``applied`` is the action the world
applied to the UAV at the previous step (hover when the agent's action did not come in time), or 255 where
there is none: the first step of an episode, or a world that does not apply actions itself.

Small messages (world status, events, poses, target, telemetry) are JSON objects
``{"schema": 1, "kind": ..., "run": ..., "body": {...}}``.
"""

from __future__ import annotations

import enum
import json
import math
import secrets
import struct
import threading
import zlib
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, NoReturn, Protocol, TypeVar

import numpy as np

from swarm.fabric.actions import N_ACTIONS
from swarm.fabric.keyspace import validate_run_name

MAGIC = b"SWRM"
VERSION = 3
JSON_SCHEMA = 1
OBSERVATION_SHAPE = (84, 84, 3)

_ENVELOPE = struct.Struct("<4sBBI")
_CRC = struct.Struct("<I")
_HEADER_SIZE = _ENVELOPE.size + _CRC.size
_OBSERVATION = struct.Struct("<IIIQdBBHHBBQ")
_ACTION = struct.Struct("<IIIQBB")
_TERMINATED = 0x01
_TRUNCATED = 0x02
_RESENT = 0x04
NO_ACTION = 255
"""``applied`` on the wire when no action was applied at the previous step."""
_U32 = 2**32
_U64 = 2**64

Buffer = bytes | bytearray | memoryview


class MessageType(enum.IntEnum):
    OBSERVATION = 1
    ACTION = 2


class Fault(enum.StrEnum):
    """Why a message was refused; the receiver counts drops under these names."""

    TRUNCATED = "truncated"
    MAGIC = "magic"
    VERSION = "version"
    TYPE = "type"
    LENGTH = "length"
    CRC = "crc"
    RUN = "run"
    RANGE = "range"
    SHAPE = "shape"
    SCHEMA = "schema"


class DecodeError(ValueError):
    """A message that does not decode; ``fault`` says which check failed."""

    def __init__(self, fault: Fault, detail: str) -> None:
        super().__init__(f"{fault.value}: {detail}")
        self.fault = fault


@dataclass(frozen=True, slots=True, eq=False)
class Observation:
    """What the world sends agent i after a step: its camera frame and the outcome of the last step."""

    run: str
    stream: int
    episode: int
    step: int
    seq: int
    reward: float
    terminated: bool
    truncated: bool
    frame: np.ndarray
    """uint8 array, height x width x channels; a decoded frame is a view of the message's buffer (no copy)."""
    run_step: int = 0
    """World steps taken in the run before this observation: the clock of the learners' schedules."""
    applied: int | None = None
    """The action the world applied to this UAV at the previous step; None at an episode's first step, or
    where the world does not apply actions (its poses come from telemetry)."""
    resent: bool = False
    """A repeat of an (episode, step) already published, for an agent that rejoined: a resume, not a step."""


@dataclass(frozen=True, slots=True)
class Action:
    """What agent i answers to the observation of (episode, step)."""

    run: str
    stream: int
    episode: int
    step: int
    seq: int
    action: int


@dataclass(frozen=True, slots=True)
class JsonMessage:
    run: str
    kind: str
    body: dict[str, Any]


def new_stream_id() -> int:
    """A random stream id for a sender that is starting (not seeded: it must differ across restarts)."""
    return secrets.randbits(32)


def _check_uint(name: str, value: int, bound: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < bound:
        raise ValueError(f"{name} must be an integer in [0, {bound}), got {value!r}")


def _check_counters(stream: int, episode: int, step: int, seq: int) -> None:
    _check_uint("stream", stream, _U32)
    _check_uint("episode", episode, _U32)
    _check_uint("step", step, _U32)
    _check_uint("seq", seq, _U64)


def _seal(kind: MessageType, parts: tuple[Buffer, ...]) -> bytes:
    """Prefix the body parts with envelope and CRC, joined into one bytes object (a single copy)."""
    envelope = _ENVELOPE.pack(MAGIC, VERSION, kind, sum(len(part) for part in parts))
    crc = zlib.crc32(envelope)
    for part in parts:
        crc = zlib.crc32(part, crc)
    return b"".join((envelope, _CRC.pack(crc), *parts))


def encode_observation(msg: Observation) -> bytes:
    """Serialise an observation; raises ValueError for a value the format cannot carry."""
    run = validate_run_name(msg.run).encode("utf-8")
    _check_counters(msg.stream, msg.episode, msg.step, msg.seq)
    if not math.isfinite(msg.reward):
        raise ValueError(f"reward must be finite, got {msg.reward!r}")
    frame = msg.frame
    if frame.dtype != np.uint8 or frame.ndim != 3 or 0 in frame.shape:
        raise ValueError(f"frame must be a non-empty uint8 array H x W x C, got {frame.dtype} {frame.shape}")
    height, width, channels = frame.shape
    if height >= 2**16 or width >= 2**16 or channels >= 2**8:
        raise ValueError(f"frame shape {frame.shape} is too large for the format")
    flags = (
        (_TERMINATED if msg.terminated else 0) | (_TRUNCATED if msg.truncated else 0) | (_RESENT if msg.resent else 0)
    )
    _check_uint("run_step", msg.run_step, _U64)
    if msg.applied is None:
        applied = NO_ACTION
    else:
        _check_uint("applied", msg.applied, N_ACTIONS)
        if msg.step == 0:
            raise ValueError("applied must be None at step 0: no action came before an episode's first frame")
        applied = msg.applied
    fixed = _OBSERVATION.pack(
        msg.stream, msg.episode, msg.step, msg.seq, msg.reward, flags, applied, height, width, channels, len(run),
        msg.run_step,
    )
    # A contiguous frame is handed to the join as a buffer, so its pixels are copied exactly once.
    pixels = memoryview(np.ascontiguousarray(frame)).cast("B")
    return _seal(MessageType.OBSERVATION, (fixed, run, pixels))


def encode_action(msg: Action) -> bytes:
    """Serialise an action; raises ValueError for a value the format cannot carry."""
    run = validate_run_name(msg.run).encode("utf-8")
    _check_counters(msg.stream, msg.episode, msg.step, msg.seq)
    _check_uint("action", msg.action, N_ACTIONS)
    return _seal(
        MessageType.ACTION, (_ACTION.pack(msg.stream, msg.episode, msg.step, msg.seq, msg.action, len(run)), run)
    )


def _open(data: Buffer, expected: MessageType) -> memoryview:
    """Check envelope and CRC; return the body."""
    view = memoryview(data).cast("B")
    if len(view) < _HEADER_SIZE:
        raise DecodeError(Fault.TRUNCATED, f"{len(view)} bytes is shorter than the {_HEADER_SIZE}-byte header")
    magic, version, kind, body_length = _ENVELOPE.unpack_from(view)
    if magic != MAGIC:
        raise DecodeError(Fault.MAGIC, f"magic {bytes(magic)!r} is not {MAGIC!r}")
    if version != VERSION:
        raise DecodeError(Fault.VERSION, f"version {version} is not {VERSION}")
    if kind != expected:
        raise DecodeError(Fault.TYPE, f"message type {kind} is not {expected.name.lower()} ({int(expected)})")
    actual = len(view) - _HEADER_SIZE
    if actual < body_length:
        raise DecodeError(Fault.TRUNCATED, f"body has {actual} of {body_length} bytes")
    if actual > body_length:
        raise DecodeError(Fault.LENGTH, f"body has {actual} bytes, the envelope says {body_length}")
    (crc,) = _CRC.unpack_from(view, _ENVELOPE.size)
    body = view[_HEADER_SIZE:]
    if zlib.crc32(body, zlib.crc32(view[: _ENVELOPE.size])) != crc:
        raise DecodeError(Fault.CRC, "CRC-32 does not match")
    return body


def _read_run(body: memoryview, offset: int, length: int, expected: str | None) -> str:
    try:
        run = validate_run_name(bytes(body[offset : offset + length]).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise DecodeError(Fault.RUN, f"bad run name: {exc}") from None
    if expected is not None and run != expected:
        raise DecodeError(Fault.RUN, f"message of run {run!r}, expected {expected!r}")
    return run


def decode_observation(
    data: Buffer, *, run: str | None = None, frame_shape: tuple[int, int, int] | None = None
) -> Observation:
    """Decode and check an observation (of ``run`` and with ``frame_shape`` when given); raises DecodeError."""
    body = _open(data, MessageType.OBSERVATION)
    if len(body) < _OBSERVATION.size:
        raise DecodeError(Fault.LENGTH, f"observation body of {len(body)} bytes is too short")
    stream, episode, step, seq, reward, flags, applied, height, width, channels, run_length, run_step = (
        _OBSERVATION.unpack_from(body)
    )
    pixels = height * width * channels
    if len(body) != _OBSERVATION.size + run_length + pixels:
        raise DecodeError(Fault.LENGTH, f"body of {len(body)} bytes does not hold a {height}x{width}x{channels} frame")
    if flags & ~(_TERMINATED | _TRUNCATED | _RESENT):
        raise DecodeError(Fault.RANGE, f"unknown flags 0x{flags:02x}")
    if applied != NO_ACTION and (applied >= N_ACTIONS or step == 0):
        detail = f"applied action {applied} at step {step}: none, or [0, {N_ACTIONS}) after step 0"
        raise DecodeError(Fault.RANGE, detail)
    if not math.isfinite(reward):
        raise DecodeError(Fault.RANGE, f"reward {reward} is not finite")
    if pixels == 0:
        raise DecodeError(Fault.SHAPE, f"empty frame {height}x{width}x{channels}")
    if frame_shape is not None and (height, width, channels) != tuple(frame_shape):
        raise DecodeError(Fault.SHAPE, f"frame {height}x{width}x{channels}, expected {'x'.join(map(str, frame_shape))}")
    name = _read_run(body, _OBSERVATION.size, run_length, run)
    frame = np.frombuffer(body, dtype=np.uint8, count=pixels, offset=_OBSERVATION.size + run_length)
    return Observation(
        run=name,
        stream=stream,
        episode=episode,
        step=step,
        seq=seq,
        reward=reward,
        terminated=bool(flags & _TERMINATED),
        truncated=bool(flags & _TRUNCATED),
        frame=frame.reshape(height, width, channels),
        run_step=run_step,
        applied=None if applied == NO_ACTION else applied,
        resent=bool(flags & _RESENT),
    )


def decode_action(data: Buffer, *, run: str | None = None, action_count: int = N_ACTIONS) -> Action:
    """Decode and check an action (of ``run`` when given, in [0, action_count)); raises DecodeError."""
    body = _open(data, MessageType.ACTION)
    if len(body) < _ACTION.size:
        raise DecodeError(Fault.LENGTH, f"action body of {len(body)} bytes is too short")
    stream, episode, step, seq, action, run_length = _ACTION.unpack_from(body)
    if len(body) != _ACTION.size + run_length:
        raise DecodeError(Fault.LENGTH, f"action body of {len(body)} bytes, expected {_ACTION.size + run_length}")
    if action >= action_count:
        raise DecodeError(Fault.RANGE, f"action {action} is not in [0, {action_count})")
    name = _read_run(body, _ACTION.size, run_length, run)
    return Action(run=name, stream=stream, episode=episode, step=step, seq=seq, action=action)


def encode_json_message(run: str, kind: str, body: Mapping[str, Any]) -> bytes:
    """Serialise a small message as strict JSON (no NaN or infinity); raises ValueError."""
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"kind must be a non-empty string, got {kind!r}")
    document = {"schema": JSON_SCHEMA, "kind": kind, "run": validate_run_name(run), "body": dict(body)}
    return json.dumps(document, allow_nan=False, separators=(",", ":")).encode("utf-8")


def _refuse_constant(name: str) -> NoReturn:
    raise ValueError(f"{name} is not JSON")


def decode_json_message(data: Buffer, *, run: str | None = None, kind: str | None = None) -> JsonMessage:
    """Decode and check a small JSON message (of ``run`` and ``kind`` when given); raises DecodeError."""
    try:
        document = json.loads(bytes(data).decode("utf-8"), parse_constant=_refuse_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DecodeError(Fault.SCHEMA, f"not a JSON document: {exc}") from None
    if not isinstance(document, dict) or set(document) != {"schema", "kind", "run", "body"}:
        raise DecodeError(Fault.SCHEMA, "expected an object with exactly schema, kind, run and body")
    if document["schema"] != JSON_SCHEMA or isinstance(document["schema"], bool):
        raise DecodeError(Fault.VERSION, f"schema {document['schema']!r} is not {JSON_SCHEMA}")
    if not isinstance(document["kind"], str) or (kind is not None and document["kind"] != kind):
        raise DecodeError(Fault.TYPE, f"kind {document['kind']!r}, expected {kind!r}")
    if not isinstance(document["body"], dict):
        raise DecodeError(Fault.SCHEMA, "body must be an object")
    if not isinstance(document["run"], str):
        raise DecodeError(Fault.RUN, "run must be a string")
    try:
        name = validate_run_name(document["run"])
    except ValueError as exc:
        raise DecodeError(Fault.RUN, str(exc)) from None
    if run is not None and name != run:
        raise DecodeError(Fault.RUN, f"message of run {name!r}, expected {run!r}")
    return JsonMessage(run=name, kind=document["kind"], body=document["body"])


class Sequenced(Protocol):
    @property
    def stream(self) -> int: ...
    @property
    def episode(self) -> int: ...
    @property
    def step(self) -> int: ...
    @property
    def seq(self) -> int: ...


M = TypeVar("M", bound=Sequenced)


OVERSIZE = "oversize"
"""The malformed count of messages longer than an intake takes."""
MESSAGE_SLACK_BYTES = 1024
"""Room for a message's envelope, header and run name: an action is at most this long, an observation this
plus its frame (21,168 bytes at 84x84x3)."""


@dataclass
class IntakeCounts:
    """What a receiver did with the messages it was given."""

    accepted: int = 0
    stale: int = 0
    """Same stream, and a sequence number not above the last accepted one, or an earlier (episode, step)."""
    malformed: Counter[str] = field(default_factory=Counter)
    """Messages that did not decode, by Fault name."""
    restarts: int = 0
    """Times the sender's stream id changed after the first message: the sender was restarted."""
    repeats: int = 0
    """Messages for the (episode, step) of the last accepted one, dropped by an intake that takes each step once."""

    @property
    def dropped(self) -> int:
        return self.stale + self.repeats + sum(self.malformed.values())

    @property
    def received(self) -> int:
        """Every message given to the receiver, taken or dropped: what reached it."""
        return self.accepted + self.dropped


class Intake(Generic[M]):
    """Receives one sender's stream (one key): decodes, drops and counts malformed or stale messages.

    ``accept`` never raises on bad input, so it can run inside a Zenoh subscriber callback; it is
    thread-safe because Zenoh may call back from more than one thread.

    With ``once_per_step``, a message for the same (episode, step) as the last accepted one is a repeat and
    is dropped (counted under ``repeats``), whatever its stream: a world re-sending a frame, or a restarted
    agent answering a step its previous process already answered, is acted on once. The one exception is a
    frame flagged ``resent`` by a new stream: a restarted world sending again the step it resumed at, which its
    receiver must answer again (the receiver's own check keeps it from being stored twice).
    """

    def __init__(
        self, decode: Callable[[Buffer], M], *, once_per_step: bool = False, max_bytes: int | None = None
    ) -> None:
        self._decode = decode
        self._once = once_per_step
        self.max_bytes = max_bytes
        """Longest message taken; a longer one is dropped unread (counted as malformed ``oversize``)."""
        self._lock = threading.Lock()
        self._last: M | None = None
        self._counts = IntakeCounts()

    def accept(self, data: Buffer) -> M | None:
        """The decoded message, or None when it was dropped (and counted)."""
        if self.max_bytes is not None and len(data) > self.max_bytes:
            with self._lock:
                self._counts.malformed[OVERSIZE] += 1
            return None
        try:
            msg = self._decode(data)
        except DecodeError as exc:
            with self._lock:
                self._counts.malformed[exc.fault.value] += 1
            return None
        with self._lock:
            last = self._last
            same_stream = last is not None and msg.stream == last.stream
            if same_stream and (msg.seq <= last.seq or (msg.episode, msg.step) < (last.episode, last.step)):
                self._counts.stale += 1
                return None
            if self._once and last is not None and (msg.episode, msg.step) == (last.episode, last.step) and not (
                getattr(msg, "resent", False) and not same_stream
            ):
                self._counts.repeats += 1
                return None
            if last is not None and msg.stream != last.stream:
                self._counts.restarts += 1
            self._last = msg
            self._counts.accepted += 1
        return msg

    def callback(self, deliver: Callable[[M], None]) -> Callable[[Any], None]:
        """A Zenoh subscriber callback that passes each accepted sample's message to ``deliver``."""

        def on_sample(sample: Any) -> None:
            size = len(sample.payload) if hasattr(sample.payload, "__len__") else None
            if self.max_bytes is not None and size is not None and size > self.max_bytes:
                with self._lock:  # dropped before its bytes are copied out of Zenoh
                    self._counts.malformed[OVERSIZE] += 1
                return
            msg = self.accept(sample.payload.to_bytes())
            if msg is not None:
                deliver(msg)

        return on_sample

    @property
    def counts(self) -> IntakeCounts:
        """A snapshot of the counters."""
        with self._lock:
            return IntakeCounts(
                accepted=self._counts.accepted,
                stale=self._counts.stale,
                malformed=Counter(self._counts.malformed),
                restarts=self._counts.restarts,
                repeats=self._counts.repeats,
            )


def observation_intake(
    run: str, frame_shape: tuple[int, int, int] | None = OBSERVATION_SHAPE, *, once_per_step: bool = False
) -> Intake[Observation]:
    """An Intake for observations of ``run`` whose frames have ``frame_shape`` (and no longer than one can be)."""
    validate_run_name(run)
    shape = frame_shape or (1024, 1024, 3)
    cap = MESSAGE_SLACK_BYTES + shape[0] * shape[1] * shape[2]
    return Intake(lambda data: decode_observation(data, run=run, frame_shape=frame_shape), once_per_step=once_per_step,
                  max_bytes=cap)


def action_intake(run: str, action_count: int = N_ACTIONS, *, once_per_step: bool = False) -> Intake[Action]:
    """An Intake for actions of ``run`` in [0, action_count), each at most ``MESSAGE_SLACK_BYTES`` long."""
    validate_run_name(run)
    return Intake(lambda data: decode_action(data, run=run, action_count=action_count), once_per_step=once_per_step,
                  max_bytes=MESSAGE_SLACK_BYTES)
