from __future__ import annotations

import contextlib
import json
import struct
import types
import zlib

import numpy as np
import pytest

from swarm.fabric import codec
from swarm.fabric.codec import Action, DecodeError, Fault, Observation

RUN = "r1"


def frame(seed: int = 0, shape=codec.OBSERVATION_SHAPE) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)


def observation(**changes) -> Observation:
    fields = dict(
        run=RUN, stream=7, episode=3, step=41, seq=1000, reward=-0.25, terminated=False, truncated=True, frame=frame(),
        run_step=123_456,
    )
    return Observation(**{**fields, **changes})


def action(**changes) -> Action:
    return Action(**{**dict(run=RUN, stream=9, episode=3, step=41, seq=12, action=6), **changes})


def reseal(data: bytes | bytearray) -> bytes:
    """Recompute the CRC after tampering, so that a test reaches the check behind it."""
    data = bytearray(data)
    data[10:14] = struct.pack("<I", zlib.crc32(data[14:], zlib.crc32(data[:10])))
    return bytes(data)


def test_observation_round_trip():
    msg = observation()
    data = codec.encode_observation(msg)
    assert len(data) == 14 + 44 + len(RUN) + 84 * 84 * 3
    back = codec.decode_observation(data, run=RUN, frame_shape=(84, 84, 3))
    fields = ("run", "stream", "episode", "step", "seq", "reward", "terminated", "truncated", "run_step", "applied",
              "resent")
    for name in fields:
        assert getattr(back, name) == getattr(msg, name)
    assert back.frame.dtype == np.uint8 and back.frame.shape == (84, 84, 3)
    np.testing.assert_array_equal(back.frame, msg.frame)
    assert not back.frame.flags.writeable  # a view of the received bytes, not a copy
    assert back.applied is None and not back.resent


def test_applied_action_and_resent_flag_round_trip():
    back = codec.decode_observation(codec.encode_observation(observation(applied=6, resent=True)))
    assert back.applied == 6 and back.resent and back.truncated and not back.terminated
    back = codec.decode_observation(codec.encode_observation(observation(applied=0)))
    assert back.applied == 0 and not back.resent
    first = codec.decode_observation(codec.encode_observation(observation(step=0, applied=None, resent=True)))
    assert first.applied is None and first.resent


def test_applied_action_range_is_checked_both_ways():
    for bad in (7, -1, 255, True):
        with pytest.raises(ValueError):
            codec.encode_observation(observation(applied=bad))
    with pytest.raises(ValueError):
        codec.encode_observation(observation(step=0, applied=2))  # nothing was applied before a first frame
    data = codec.encode_observation(observation(applied=3))
    out_of_range = bytearray(data)
    out_of_range[14 + 29] = 7
    assert fault_of(codec.decode_observation, reseal(out_of_range)) is Fault.RANGE
    first = bytearray(codec.encode_observation(observation(step=0)))
    first[14 + 29] = 2
    assert fault_of(codec.decode_observation, reseal(first)) is Fault.RANGE


def test_non_contiguous_and_other_shapes_encode():
    wide = frame(1, (10, 20, 4))[:, ::2]
    back = codec.decode_observation(codec.encode_observation(observation(frame=wide, terminated=True)))
    np.testing.assert_array_equal(back.frame, wide)
    assert back.terminated and back.truncated


def test_action_round_trip():
    for value in range(codec.N_ACTIONS):
        assert codec.decode_action(codec.encode_action(action(action=value)), run=RUN) == action(action=value)


def test_json_message_round_trip():
    data = codec.encode_json_message(RUN, "status", {"episode": 2, "missed_actions": [0, 1], "steps_per_s": 21.5})
    assert codec.decode_json_message(data, run=RUN, kind="status") == codec.JsonMessage(
        run=RUN, kind="status", body={"episode": 2, "missed_actions": [0, 1], "steps_per_s": 21.5}
    )


@pytest.mark.parametrize(
    "bad",
    [
        dict(action=7),
        dict(action=-1),
        dict(step=-1),
        dict(episode=2**32),
        dict(seq=2**64),
        dict(stream=True),
        dict(run="a/b"),
    ],
)
def test_encode_refuses_what_the_format_cannot_carry(bad):
    with pytest.raises(ValueError):
        codec.encode_action(action(**bad))


@pytest.mark.parametrize(
    "bad",
    [
        dict(reward=float("nan")),
        dict(reward=float("inf")),
        dict(frame=frame().astype(np.float32)),
        dict(frame=frame()[:, :, 0]),
        dict(frame=np.zeros((0, 84, 3), np.uint8)),
    ],
)
def test_encode_refuses_bad_observations(bad):
    with pytest.raises(ValueError):
        codec.encode_observation(observation(**bad))


def test_json_encode_refuses_what_is_not_strict_json():
    with pytest.raises(ValueError):
        codec.encode_json_message(RUN, "status", {"reward": float("nan")})
    with pytest.raises(ValueError):
        codec.encode_json_message(RUN, "", {})


def fault_of(decode, data) -> Fault:
    with pytest.raises(DecodeError) as info:
        decode(data)
    return info.value.fault


def test_every_truncation_is_refused():
    for data, decode in [
        (codec.encode_observation(observation()), codec.decode_observation),
        (codec.encode_action(action()), codec.decode_action),
    ]:
        for cut in range(len(data)):
            assert fault_of(decode, data[:cut]) is Fault.TRUNCATED


def test_envelope_checks():
    data = codec.encode_action(action())
    assert fault_of(codec.decode_action, b"XXXX" + data[4:]) is Fault.MAGIC
    assert fault_of(codec.decode_action, data[:4] + bytes([codec.VERSION + 1]) + data[5:]) is Fault.VERSION
    assert fault_of(codec.decode_observation, data) is Fault.TYPE
    assert fault_of(codec.decode_action, codec.encode_observation(observation())) is Fault.TYPE
    assert fault_of(codec.decode_action, data + b"\0") is Fault.LENGTH


def test_crc_catches_a_flipped_bit_in_the_body():
    data = codec.encode_observation(observation())
    for position in [14, 30, 14 + 35, 100, len(data) - 1]:  # fixed fields, run name, pixels
        flipped = bytearray(data)
        flipped[position] ^= 0x01
        assert fault_of(codec.decode_observation, bytes(flipped)) is Fault.CRC


def test_out_of_range_action_with_a_valid_crc():
    data = bytearray(codec.encode_action(action()))
    data[14 + 20] = 7  # the action byte
    assert fault_of(codec.decode_action, reseal(data)) is Fault.RANGE
    assert codec.decode_action(reseal(data), action_count=8).action == 7


def test_body_checks_behind_a_valid_crc():
    data = codec.encode_observation(observation())
    flags = bytearray(data)
    flags[14 + 28] = 0x08
    assert fault_of(codec.decode_observation, reseal(flags)) is Fault.RANGE
    reward = bytearray(data)
    reward[14 + 20 : 14 + 28] = struct.pack("<d", float("nan"))
    assert fault_of(codec.decode_observation, reseal(reward)) is Fault.RANGE
    height = bytearray(data)
    height[14 + 30 : 14 + 32] = struct.pack("<H", 83)
    assert fault_of(codec.decode_observation, reseal(height)) is Fault.LENGTH
    run = bytearray(data)
    run[14 + 44] = 0xFF  # not UTF-8
    assert fault_of(codec.decode_observation, reseal(run)) is Fault.RUN
    slash = bytearray(data)
    slash[14 + 44] = ord("/")
    assert fault_of(codec.decode_observation, reseal(slash)) is Fault.RUN


def test_expected_run_and_shape():
    data = codec.encode_observation(observation(frame=frame(0, (42, 42, 3))))
    assert fault_of(lambda d: codec.decode_observation(d, run="r2"), data) is Fault.RUN
    assert fault_of(lambda d: codec.decode_observation(d, frame_shape=(84, 84, 3)), data) is Fault.SHAPE
    assert codec.decode_observation(data, run=RUN, frame_shape=(42, 42, 3)).frame.shape == (42, 42, 3)


def test_random_corruption_only_ever_raises_decode_error():
    rng = np.random.default_rng(0)
    samples = [codec.encode_observation(observation(frame=frame(0, (4, 4, 3)))), codec.encode_action(action())]
    for _ in range(3000):
        data = bytearray(samples[rng.integers(2)])
        for _ in range(rng.integers(1, 4)):
            data[rng.integers(len(data))] = rng.integers(256)
        if rng.random() < 0.5:
            data = reseal(data[: rng.integers(14, len(data) + 1)])
        for decode in (codec.decode_observation, codec.decode_action):
            with contextlib.suppress(DecodeError):
                decode(bytes(data))


@pytest.mark.parametrize(
    "document, fault",
    [
        (b"\xff", Fault.SCHEMA),
        (b"[1, 2]", Fault.SCHEMA),
        (b'{"schema": 1, "kind": "status", "run": "r1", "body": {"x": NaN}}', Fault.SCHEMA),
        (b'{"schema": 1, "kind": "status", "run": "r1", "body": {}, "extra": 0}', Fault.SCHEMA),
        (b'{"schema": 2, "kind": "status", "run": "r1", "body": {}}', Fault.VERSION),
        (b'{"schema": true, "kind": "status", "run": "r1", "body": {}}', Fault.VERSION),
        (b'{"schema": 1, "kind": "events", "run": "r1", "body": {}}', Fault.TYPE),
        (b'{"schema": 1, "kind": "status", "run": "r2", "body": {}}', Fault.RUN),
        (b'{"schema": 1, "kind": "status", "run": "a/b", "body": {}}', Fault.RUN),
        (b'{"schema": 1, "kind": "status", "run": "r1", "body": []}', Fault.SCHEMA),
    ],
)
def test_json_message_checks(document, fault):
    assert fault_of(lambda d: codec.decode_json_message(d, run=RUN, kind="status"), document) is fault


def test_intake_drops_and_counts_stale_and_malformed():
    intake = codec.action_intake(RUN)
    accept = lambda **changes: intake.accept(codec.encode_action(action(**changes)))
    assert accept(seq=10, step=5) is not None
    assert accept(seq=10, step=6) is None  # duplicate sequence number
    assert accept(seq=9, step=7) is None  # older sequence number
    assert accept(seq=11, step=4) is None  # newer number, earlier step
    assert accept(seq=11, step=5) is not None  # the same step again is a resend, not stale
    assert accept(seq=12, episode=2, step=99) is None  # earlier episode
    assert accept(seq=13, episode=4, step=0) is not None
    assert intake.accept(b"garbage") is None
    longer_run = bytearray(codec.encode_action(action(seq=14)))
    longer_run[14 + 21] += 1  # the run name's length byte
    assert intake.accept(reseal(longer_run)) is None
    assert intake.accept(codec.encode_action(action(seq=14))[:-1]) is None
    data = bytearray(codec.encode_action(action(seq=15)))
    data[-1] ^= 1
    assert intake.accept(bytes(data)) is None
    assert intake.accept(codec.encode_action(action(seq=16, run="r2"))) is None
    counts = intake.counts
    assert (counts.accepted, counts.stale, counts.restarts) == (3, 4, 0)
    assert counts.malformed == {"truncated": 2, "length": 1, "crc": 1, "run": 1}
    assert counts.dropped == 9


def test_intake_once_per_step_drops_repeats_of_the_last_step_from_any_stream():
    plain, once = codec.action_intake(RUN), codec.action_intake(RUN, once_per_step=True)
    for intake in (plain, once):
        assert intake.accept(codec.encode_action(action(seq=1, step=5))) is not None
        intake.accept(codec.encode_action(action(seq=2, step=5)))  # the same sender, the same step again
        intake.accept(codec.encode_action(action(stream=10, seq=0, step=5)))  # a restarted sender, the same step
        assert intake.accept(codec.encode_action(action(stream=10, seq=1, step=6))) is not None
    assert (plain.counts.accepted, plain.counts.repeats) == (4, 0)
    assert (once.counts.accepted, once.counts.repeats, once.counts.stale) == (2, 2, 0)
    assert once.counts.dropped == 2


def test_intake_accepts_a_restarted_sender():
    intake = codec.observation_intake(RUN, frame_shape=None)
    small = frame(0, (2, 2, 3))
    assert intake.accept(codec.encode_observation(observation(stream=1, seq=500, frame=small))) is not None
    restarted = intake.accept(codec.encode_observation(observation(stream=2, seq=0, episode=0, step=0, frame=small)))
    assert restarted is not None and restarted.stream == 2
    assert intake.accept(codec.encode_observation(observation(stream=2, seq=0, frame=small))) is None
    assert (intake.counts.accepted, intake.counts.stale, intake.counts.restarts) == (2, 1, 1)


def test_intake_callback_never_raises_into_the_subscriber():
    delivered = []
    intake = codec.observation_intake(RUN)
    callback = intake.callback(delivered.append)
    sample = lambda data: types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: data))
    for data in [b"", b"SWRM", json.dumps({}).encode(), codec.encode_action(action())]:
        callback(sample(data))
    callback(sample(codec.encode_observation(observation())))
    assert len(delivered) == 1 and delivered[0].seq == 1000
    assert intake.counts.malformed == {"truncated": 3, "type": 1}


def test_new_stream_ids_fit_the_field():
    ids = {codec.new_stream_id() for _ in range(100)}
    assert len(ids) > 90 and all(0 <= i < 2**32 for i in ids)


def test_intakes_drop_messages_longer_than_one_can_be_before_decoding():
    run = "r1"
    frame = np.zeros((84, 84, 3), dtype=np.uint8)
    good = codec.encode_observation(codec.Observation(run, 1, 0, 0, 1, 0.0, False, False, frame))
    intake = codec.observation_intake(run)
    assert intake.max_bytes is not None and len(good) <= intake.max_bytes < 2 * len(good)
    assert intake.accept(good) is not None
    assert intake.accept(good + bytes(50_000_000)) is None  # a 50 MB message is not decoded
    assert intake.counts.malformed[codec.OVERSIZE] == 1
    actions = codec.action_intake(run)
    action = codec.encode_action(codec.Action(run, 1, 0, 0, 1, 2))
    assert actions.accept(action) is not None
    assert actions.accept(bytes(actions.max_bytes + 1)) is None
    assert actions.counts.malformed[codec.OVERSIZE] == 1


def test_the_callback_checks_the_size_before_copying_the_payload():
    class Payload:
        def __init__(self, size):
            self.size = size

        def __len__(self):
            return self.size

        def to_bytes(self):
            raise AssertionError("an oversize payload was copied")

    class Sample:
        payload = Payload(10_000_000)

    delivered = []
    intake = codec.action_intake("r1")
    intake.callback(delivered.append)(Sample())
    assert delivered == [] and intake.counts.malformed[codec.OVERSIZE] == 1
