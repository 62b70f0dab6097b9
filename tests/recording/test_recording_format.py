"""The recording format (version 2): protobuf camera channels as foxglove-sdk encodes them, files that the `mcap`
package's readers accept, damaged chunks that fail to read, old (version 1) recordings still read, later versions
refused in one line; and the recorder's channel intake, which loses nothing when its reader falls behind."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import foxglove.messages as sdk
import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import StreamReader

from bench.foxglove_client import PLAY, Data, FoxgloveClient
from swarm.cli import main
from swarm.fabric import codec, keyspace
from swarm.recording import foxglove
from swarm.recording.inspection import inspect_recording, require_recording
from swarm.recording.mcap_io import McapFileWriter, ReadStatus, RecordedMessage, read_header, read_messages
from swarm.recording.process import RunTap, arrival_ns
from swarm.recording.recorder import SessionRecorder
from swarm.recording.schemas import FORMAT_VERSION, IMAGE_SCHEMAS, LIBRARY, camera_topic
from tests.fabric.router_harness import WAIT_S, wait_matched
from tests.recording.recording_support import (
    RELIABLE,
    by_topic,
    frame_for,
    recorded,
    synthetic_episodes,
    wait_until,
)

RUN = "r1"
T0 = 1_700_000_000_000_000_000
FIXTURE_V1 = Path(__file__).parent / "fixtures" / "format-v1.mcap"
"""A recording written by the version 1 recorder (camera channels in JSON, chunks by the mcap package's writer):
synthetic_episodes('r1', 2, steps=2), one message every millisecond from T0."""


def record(path, items, **options) -> SessionRecorder:
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY, **options.pop("writer", {})), RUN, **options)
    for t, (key, payload) in enumerate(items):
        recorder.on_sample(key, payload, T0 + t * 1_000_000)
    recorder.finish()
    return recorder


def sdk_stamp(time_ns: int) -> sdk.Timestamp:
    sec, nsec = divmod(time_ns, 1_000_000_000)
    return sdk.Timestamp(sec=sec, nsec=nsec)


@pytest.mark.parametrize("time_ns", [0, 7, 999_999_999, T0, T0 + 123_456_789])
@pytest.mark.parametrize("shape", [(84, 84, 3), (2, 5, 3)])
def test_camera_messages_are_the_bytes_foxglove_sdk_encodes(time_ns, shape):
    frame = np.random.default_rng(list(shape)).integers(0, 256, shape, dtype=np.uint8)
    height, width, _ = shape
    expected = sdk.RawImage(
        timestamp=sdk_stamp(time_ns), frame_id="uav_3", width=width, height=height, encoding="rgb8",
        step=width * 3, data=frame.tobytes(),
    ).encode()
    assert foxglove.raw_image_protobuf(frame, "uav_3", time_ns) == expected
    png = foxglove.png_bytes(frame)
    expected_png = sdk.CompressedImage(timestamp=sdk_stamp(time_ns), frame_id="uav_3", data=png, format="png").encode()
    assert foxglove.png_image_protobuf(frame, "uav_3", time_ns) == expected_png
    # The JSON image is the version 1 layout, byte for byte.
    version_1 = foxglove.encode(foxglove.raw_image(frame, "uav_3", time_ns))
    assert foxglove.raw_image_json(frame, "uav_3", time_ns) == version_1
    for schema, encoding, data in (
        ("foxglove.RawImage", "protobuf", expected),
        ("foxglove.CompressedImage", "protobuf", expected_png),
        ("foxglove.RawImage", "json", foxglove.raw_image_json(frame, "uav_3", time_ns)),
    ):
        image = foxglove.read_image(schema, encoding, data)
        assert (image.frame_id, image.time_ns, image.frame.tobytes()) == ("uav_3", time_ns, frame.tobytes())
    assert IMAGE_SCHEMAS["raw"].data == bytes(sdk.RawImage.get_schema().data)
    assert IMAGE_SCHEMAS["png"].data == bytes(sdk.CompressedImage.get_schema().data)


def test_a_cut_or_strange_image_message_is_a_value_error():
    frame = frame_for(0, 1, 0)
    data = foxglove.raw_image_protobuf(frame, "uav_0", T0)
    for bad in (data[:-9], data[:30], b"\x0f"):
        with pytest.raises(ValueError):
            foxglove.read_image("foxglove.RawImage", "protobuf", bad)
    with pytest.raises(ValueError, match="not an image message encoding"):
        foxglove.read_image("foxglove.RawImage", "cdr", data)
    with pytest.raises(ValueError, match="not an image schema"):
        foxglove.read_image("foxglove.Log", "protobuf", data)
    with pytest.raises(ValueError, match="expected an RGB uint8 frame"):
        foxglove.raw_image_protobuf(frame[..., 0], "uav_0", T0)


def test_a_recording_holds_each_frame_as_the_world_sent_it_and_reads_in_every_reader(tmp_path, capsys):
    path = tmp_path / "v2.mcap"
    items = list(synthetic_episodes(RUN, 2, steps=4, episodes=2))
    record(path, items, image_format="raw")
    assert read_header(path).metadata["swarm"]["format_version"] == str(FORMAT_VERSION) == "2"
    topics = by_topic(recorded(path)[0])
    for uav in range(2):
        sent = [payload for key, payload in items if key == keyspace.obs_key(RUN, uav)]
        images = topics[camera_topic(uav)]
        assert len(images) == len(sent) == 2 * 5
        for payload, image in zip(sent, images, strict=True):
            obs = codec.decode_observation(payload)
            decoded = foxglove.read_image(image.schema_name, image.message_encoding, image.data)
            assert decoded.frame.tobytes() == frame_for(obs.episode, obs.step, uav).tobytes()
            # The frame's pixels are in the message as they are in the observation's bytes.
            assert obs.frame.tobytes() in image.data
    found = inspect_recording(path)
    assert found.finished and sum(found.dropped.values()) == 0 and len(found.episodes) == 2
    assert (found.channels[camera_topic(0)]["schema"], found.channels[camera_topic(0)]["encoding"]) == (
        "foxglove.RawImage",
        "protobuf",
    )
    assert main(["inspect", str(path)]) == 0
    assert "foxglove.RawImage (protobuf)" in capsys.readouterr().out
    assert main(["replay", str(path), "--png", str(tmp_path / "map.png")]) == 0
    assert (tmp_path / "map.png").stat().st_size > 0


def test_a_version_1_recording_still_reads(tmp_path, capsys):
    assert require_recording(FIXTURE_V1)["format_version"] == "1"
    found = inspect_recording(FIXTURE_V1)
    assert found.finished and sum(found.dropped.values()) == 0 and [e["episode"] for e in found.episodes] == [0]
    topics = by_topic(recorded(FIXTURE_V1)[0])
    for uav in range(2):
        images = topics[camera_topic(uav)]
        assert {(m.schema_name, m.message_encoding) for m in images} == {("foxglove.RawImage", "json")}
        for raw, image in zip(topics[keyspace.obs_key(RUN, uav)], images, strict=True):
            obs = codec.decode_observation(raw.data)
            decoded = foxglove.read_image(image.schema_name, image.message_encoding, image.data)
            assert decoded.frame.tobytes() == frame_for(obs.episode, obs.step, uav).tobytes()
            assert np.array_equal(foxglove.decode_image(image.schema_name, image.data), decoded.frame)
    assert main(["inspect", str(FIXTURE_V1)]) == 0
    capsys.readouterr()
    assert main(["replay", str(FIXTURE_V1), "--png", str(tmp_path / "map.png")]) == 0
    assert (tmp_path / "map.png").stat().st_size > 0


def test_a_later_format_version_is_refused_in_one_line(tmp_path, capsys):
    path = tmp_path / "v9.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN, image_format="raw")
    recorder.writer.metadata("swarm", {**read_header(path).metadata["swarm"], "format_version": "9"})
    recorder.finish()
    for argv in (["inspect", str(path)], ["replay", str(path), "--png", str(tmp_path / "out.png")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "format version '9'" in err and "reads versions 1, 2" in err, err
    assert not (tmp_path / "out.png").exists()


def test_the_files_pass_the_mcap_package_readers_and_their_indexes_point_at_the_messages(tmp_path):
    path = tmp_path / "chunks.mcap"
    # Small chunks: many of them, most messages in a chunk of their own or with a few others.
    recorder = record(path, synthetic_episodes(RUN, 2, steps=6, episodes=2), image_format="raw",
                      writer={"chunk_size": 30_000})
    counts = recorder.writer.counts
    messages, status = recorded(path)
    assert status.finished and len(messages) == sum(counts.values())

    with open(path, "rb") as stream:
        records = list(StreamReader(stream, validate_crcs=True, emit_chunks=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert len(chunks) > 5 and {c.compression for c in chunks} == {"zstd"}
    for chunk in chunks:
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        assert len(data) == chunk.uncompressed_size
    # Each message index (after its chunk) gives a message record of its channel at the offset it says.
    by_offset = {}
    position = 0
    for record_ in records:
        if isinstance(record_, Chunk):
            data = zstandard.ZstdDecompressor().decompress(record_.data, max_output_size=record_.uncompressed_size)
            position += 1
            by_offset[position] = (record_, data)
        elif isinstance(record_, MessageIndex):
            chunk, data = by_offset[position]
            for log_time, offset in record_.records:
                opcode, length = data[offset], int.from_bytes(data[offset + 1 : offset + 9], "little")
                channel_id = int.from_bytes(data[offset + 9 : offset + 11], "little")
                stamp = int.from_bytes(data[offset + 15 : offset + 23], "little")
                assert (opcode, channel_id, stamp) == (0x05, record_.channel_id, log_time)
                assert chunk.message_start_time <= log_time <= chunk.message_end_time
                assert offset + 9 + length <= len(data)

    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary.statistics.message_count == sum(counts.values())
        assert summary.statistics.chunk_count == len(summary.chunk_indexes) == len(chunks)
        # The messages of one time (a sample and what derives from it) are never split between two chunks.
        spans = [(index.message_start_time, index.message_end_time) for index in summary.chunk_indexes]
        assert all(end < next_start for (_, end), (next_start, _) in zip(spans, spans[1:], strict=False))
        channel_counts = {summary.channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()}
        assert channel_counts == counts
        assert summary.statistics.message_start_time == min(m.log_time_ns for m in messages)
        assert summary.statistics.message_end_time == max(m.log_time_ns for m in messages)
        assert {m.name for m in reader.iter_metadata()} >= {"swarm", "world_start"}
        indexed = [(channel.topic, message.log_time, message.data) for _, channel, message in reader.iter_messages()]
        assert sorted(indexed) == sorted((m.topic, m.log_time_ns, m.data) for m in messages)
        middle = sorted(m.log_time_ns for m in messages)[len(messages) // 2]
        later = [message.log_time for _, _, message in reader.iter_messages(starting_at=middle)]
        assert sorted(later) == sorted(m.log_time_ns for m in messages if m.log_time_ns >= middle)


def test_a_damaged_chunk_stops_reading_where_it_lies(tmp_path):
    path = tmp_path / "damaged.mcap"
    record(path, synthetic_episodes(RUN, 2, steps=6), image_format="raw", writer={"chunk_size": 30_000})
    with open(path, "rb") as stream:
        indexes = make_reader(stream).get_summary().chunk_indexes
    second = indexes[1]
    intact, _ = recorded(path)
    data = bytearray(path.read_bytes())
    # A byte in the middle of the second chunk's compressed records.
    data[second.chunk_start_offset + second.chunk_length // 2] ^= 0x40
    path.write_bytes(bytes(data))
    status = ReadStatus()
    messages = [m for m in read_messages(path, status) if isinstance(m, RecordedMessage)]
    assert not status.finished and status.stopped_at == second.chunk_start_offset and status.reason
    # What lies before the damaged chunk reads as it was written.
    assert 0 < len(messages) < len(intact)
    assert [(m.topic, m.data) for m in messages] == [(m.topic, m.data) for m in intact[: len(messages)]]


def test_the_compression_level_is_checked_and_any_level_reads(tmp_path):
    with pytest.raises(ValueError, match="compression_level=23 is out of range"):
        McapFileWriter(tmp_path / "x.mcap", library=LIBRARY, compression_level=23)
    items = list(synthetic_episodes(RUN, 1, steps=3))
    for level in (-3, 1, 9):
        path = tmp_path / f"level{level}.mcap"
        record(path, items, image_format="raw", writer={"compression_level": level})
        messages, status = recorded(path)
        assert status.finished
        assert [m.data for m in by_topic(messages)[keyspace.obs_key(RUN, 0)]] == [
            p for k, p in items if k == keyspace.obs_key(RUN, 0)
        ]


def test_a_run_tap_takes_callbacks_or_channels(tmp_path):
    recorder = SessionRecorder(McapFileWriter(tmp_path / "x.mcap", library=LIBRARY), RUN)
    with pytest.raises(ValueError, match="either put"):
        RunTap(object(), RUN, recorder, None, arrival_ns)
    with pytest.raises(ValueError, match="either put"):
        RunTap(object(), RUN, recorder, print, arrival_ns, capacity=8)
    with pytest.raises(ValueError, match="capacity=0 is out of range"):
        RunTap(object(), RUN, recorder, None, arrival_ns, capacity=0)
    recorder.finish()


def test_a_reader_that_falls_behind_its_channels_loses_nothing(start_router, tmp_path):
    """The recorder's intake: FIFO channels far smaller than what is sent while nothing drains them. Zenoh waits
    for room; every observation and action is recorded once, in order."""
    router = start_router(1)
    run = router.run
    path = tmp_path / "behind.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), run, image_format="raw")
    recorder.uavs.add(0)  # known from the start: its actions are subscribed to by their exact key
    observations = [
        codec.encode_observation(codec.Observation(run, 5, 0, step, step + 1, 0.0, False, False, frame_for(0, step, 0)))
        for step in range(120)
    ]
    actions = [
        codec.encode_action(codec.Action(run, 6, 0, step, step + 1, step % codec.N_ACTIONS)) for step in range(120)
    ]
    started = time.time_ns()
    with router.session("recorder") as session, router.session("world") as world, router.session("uav0") as uav0:
        tap = RunTap(session, run, recorder, None, arrival_ns, capacity=4)
        obs_publisher = world.declare_publisher(keyspace.obs_key(run, 0), **RELIABLE)
        action_publisher = uav0.declare_publisher(keyspace.action_key(run, 0), **RELIABLE)
        wait_matched(obs_publisher)
        wait_matched(action_publisher)
        done = threading.Event()

        def publish() -> None:
            for observation, action in zip(observations, actions, strict=True):
                obs_publisher.put(observation)
                action_publisher.put(action)
            done.set()

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        time.sleep(0.5)  # nothing drains: the channels (4 samples) fill and Zenoh holds the rest back

        def all_taken() -> bool:
            tap.drain()
            counts = recorder.writer.counts
            return counts.get(keyspace.obs_key(run, 0)) == counts.get(keyspace.action_key(run, 0)) == 120

        wait_until(all_taken, "every observation and action taken")
        thread.join(WAIT_S)
        assert done.is_set()
        tap.close()
        assert tap.drain() == 0
        obs_publisher.undeclare()
        action_publisher.undeclare()
    report = recorder.finish()
    assert report.total_dropped == 0 and report.out_of_order == {}
    assert report.before_start == {keyspace.obs_key(run, 0): 0, keyspace.action_key(run, 0): 0}
    messages = recorded(path)[0]
    topics = by_topic(messages)
    assert [m.data for m in topics[keyspace.obs_key(run, 0)]] == observations
    assert [m.data for m in topics[keyspace.action_key(run, 0)]] == actions
    # Each channel in the order of its times (when the router stamps them: its arrival there), all of them taken
    # while the test ran.
    for key in (keyspace.obs_key(run, 0), keyspace.action_key(run, 0), camera_topic(0)):
        times = [m.log_time_ns for m in topics[key]]
        assert times == sorted(times), key
    assert started - 1_000_000_000 <= min(m.log_time_ns for m in messages) <= max(m.log_time_ns for m in messages)
    assert max(m.log_time_ns for m in messages) <= time.time_ns()
    assert [foxglove.read_image(m.schema_name, m.message_encoding, m.data).frame.tobytes()
            for m in topics[camera_topic(0)]] == [frame_for(0, step, 0).tobytes() for step in range(120)]


def test_replay_view_serves_protobuf_cameras_as_recorded(tmp_path):
    from swarm.view.served import RecordingServer, ServeConfig

    path = tmp_path / "served.mcap"
    record(path, synthetic_episodes(RUN, 1, steps=3), image_format="raw")
    lines: list[str] = []
    server = RecordingServer(ServeConfig(recording=path, listen="127.0.0.1:0", speed=4.0), announce=lines.append)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        wait_until(lambda: lines, "the server's ready line")
        port = int(re.search(r"ws://127\.0\.0\.1:(\d+)", lines[0]).group(1))
        with FoxgloveClient(f"ws://127.0.0.1:{port}") as client:
            client.subscribe(camera_topic(0))
            deadline = time.monotonic() + WAIT_S
            while camera_topic(0) not in client.channels and time.monotonic() < deadline:
                client.poll(0.2)
            channel = client.channels[camera_topic(0)]
            assert (channel["schemaName"], channel["encoding"]) == ("foxglove.RawImage", "protobuf")
            client.request(PLAY, speed=4.0, seek_ns=T0, request_id="play")
            got = None
            while got is None and time.monotonic() < deadline:
                frame = client.poll(0.5)
                if isinstance(frame, Data) and frame.topic == camera_topic(0):
                    got = frame
            assert got is not None, "no camera frame served"
            image = foxglove.read_image("foxglove.RawImage", "protobuf", got.payload)
            assert image.frame.tobytes() == frame_for(0, 0, 0).tobytes() and image.time_ns == got.log_time_ns
    finally:
        server.stop()
        thread.join(WAIT_S)


class _FakeSample:
    def __init__(self, key: str, payload: bytes, time_ns: int) -> None:
        self.key_expr, self.time_ns, self.kind = key, time_ns, None
        self.payload = type("Payload", (), {"to_bytes": lambda _: payload})()


class _FakeChannel:
    def __init__(self) -> None:
        self.samples: list[_FakeSample] = []

    def try_recv(self):
        return self.samples.pop(0) if self.samples else None


class _FakeSession:
    """Zenoh's side of a RunTap in channel mode: subscribers whose handlers are lists filled by the test."""

    def __init__(self) -> None:
        self.channels: dict[str, _FakeChannel] = {}

    def declare_subscriber(self, key, handler, **_):
        channel = self.channels[key] = _FakeChannel()
        return type("Subscriber", (), {"handler": channel, "undeclare": lambda _: None})()

    def liveliness(self):
        return self


def test_a_drained_batch_is_recorded_in_the_order_of_its_times(tmp_path):
    path = tmp_path / "order.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN, image_format="raw")
    recorder.uavs.add(0)
    session = _FakeSession()
    tap = RunTap(session, RUN, recorder, None, lambda sample: sample.time_ns, capacity=16)
    obs = [codec.encode_observation(codec.Observation(RUN, 5, 0, s, s + 1, 0.0, False, False, frame_for(0, s, 0)))
           for s in range(3)]
    action = codec.encode_action(codec.Action(RUN, 6, 0, 0, 1, 2))
    wildcard = session.channels[keyspace.run_keyexpr(RUN)]
    obs_key, action_key = keyspace.obs_key(RUN, 0), keyspace.action_key(RUN, 0)
    wildcard.samples = [
        _FakeSample(obs_key, obs[0], T0),
        _FakeSample(obs_key, obs[1], T0 + 20),
        _FakeSample(action_key, action, T0 + 10),  # the wildcard's copy: the exact subscription's is the one used
        _FakeSample(obs_key, obs[2], T0 + 30),
    ]
    session.channels[keyspace.action_key(RUN, 0)].samples = [_FakeSample(keyspace.action_key(RUN, 0), action, T0 + 10)]
    assert tap.drain() == 5
    tap.close()
    recorder.finish()
    keyed = [(m.topic, m.log_time_ns) for m in recorded(path)[0] if m.topic.startswith("swarm/")]
    assert keyed == [
        (keyspace.obs_key(RUN, 0), T0),
        (keyspace.action_key(RUN, 0), T0 + 10),
        (keyspace.obs_key(RUN, 0), T0 + 20),
        (keyspace.obs_key(RUN, 0), T0 + 30),
    ]
