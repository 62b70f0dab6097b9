"""The recorder's file and channels without Zenoh: samples fed to a SessionRecorder, the file read back."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from swarm.fabric import codec, keyspace
from swarm.recording.foxglove import decode_image, read_image
from swarm.recording.inspection import inspect_recording
from swarm.recording.mcap_io import McapFileWriter, SchemaSpec
from swarm.recording.recorder import SessionRecorder
from swarm.recording.schemas import CITY_TOPIC, LIBRARY, MALFORMED_TOPIC, camera_topic, pose_topic
from tests.recording.recording_support import (
    by_topic,
    frame_for,
    recorded,
    synthetic_episodes,
    two_uav_world_config,
    wait_until,
)

RUN = "r1"
T0 = 1_700_000_000_000_000_000


def record(path, items, **options) -> SessionRecorder:
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN, **options)
    for t, (key, payload) in enumerate(items):
        recorder.on_sample(key, payload, T0 + t * 1_000_000)
    return recorder


def test_finish_twice_and_a_topic_cannot_change_type(tmp_path):
    writer = McapFileWriter(tmp_path / "a.mcap", library=LIBRARY)
    writer.channel("/x", SchemaSpec("a.A", "jsonschema", b"{}"), "json")
    assert writer.channel("/x", SchemaSpec("a.A", "jsonschema", b"{}"), "json") == 1
    with pytest.raises(ValueError, match="is a.A/json, not b.B/json"):
        writer.channel("/x", SchemaSpec("b.B", "jsonschema", b"{}"), "json")
    writer.write("/x", T0, b"{}", sequence=3)
    writer.finish()
    writer.finish()
    messages, status = recorded(tmp_path / "a.mcap")
    assert status.finished and [(m.topic, m.sequence) for m in messages] == [("/x", 3)]


def test_an_open_chunk_reaches_the_disk_after_the_chunk_interval(tmp_path):
    path = tmp_path / "slow.mcap"
    writer = McapFileWriter(path, library=LIBRARY, chunk_interval_s=0.05)
    recorder = SessionRecorder(writer, RUN)
    payload = codec.encode_observation(codec.Observation(RUN, 1, 0, 0, 1, 0.0, False, False, frame_for(0, 0, 0)))
    recorder.on_sample(keyspace.obs_key(RUN, 0), payload, T0)
    # Far below the chunk size: only the interval closes the chunk (the recorder ticks when idle).
    wait_until(lambda: writer.tick() or recorded(path)[0], "the chunk on disk")
    messages, status = recorded(path)
    assert not status.finished and messages[0].data == payload
    recorder.finish()


@pytest.mark.parametrize(
    ("image_format", "schema", "encoding"),
    [
        ("raw", "foxglove.RawImage", "protobuf"),
        ("png", "foxglove.CompressedImage", "protobuf"),
        ("raw-json", "foxglove.RawImage", "json"),
    ],
)
def test_camera_channels_are_lossless_foxglove_images(tmp_path, image_format, schema, encoding):
    path = tmp_path / f"{image_format}.mcap"
    record(path, synthetic_episodes(RUN, 2, steps=3), image_format=image_format).finish()
    topics = by_topic(recorded(path)[0])
    images = topics[camera_topic(1)]
    assert {(m.schema_name, m.message_encoding) for m in images} == {(schema, encoding)}
    for image, raw in zip(images, topics[keyspace.obs_key(RUN, 1)], strict=True):
        decoded = read_image(image.schema_name, image.message_encoding, image.data)
        assert decoded.frame.tobytes() == codec.decode_observation(raw.data).frame.tobytes()
        assert (decoded.frame_id, decoded.time_ns) == ("uav_1", image.log_time_ns)
        assert np.array_equal(decode_image(image.schema_name, image.data, image.message_encoding), decoded.frame)


def test_city_poses_and_target_for_the_3d_panel(tmp_path):
    from world import WorldConfig, generate_city

    path = tmp_path / "scene.mcap"
    record(path, synthetic_episodes(RUN, 2, steps=4, episodes=2)).finish()
    topics = by_topic(recorded(path)[0])
    city = generate_city(WorldConfig().replace(**two_uav_world_config()))
    scenes = [json.loads(m.data) for m in topics[CITY_TOPIC]]
    assert len(scenes) == 2, "once at world_start, again when the second episode starts"
    entities = {e["id"]: e for e in scenes[0]["entities"]}
    assert len(entities["buildings"]["cubes"]) == city.n_buildings
    assert entities["target"]["frame_id"] == "target" and entities["target"]["frame_locked"]
    assert entities["uav_1"]["frame_id"] == "uav_1"
    transforms = [json.loads(m.data) for m in topics[pose_topic(1)]]
    assert [t["translation"]["x"] for t in transforms[:2]] == [7.0, 10.0]
    assert {(t["parent_frame_id"], t["child_frame_id"]) for t in transforms} == {("world", "uav_1")}
    assert [m.schema_name for m in topics["/tf/target"]][:1] == ["foxglove.FrameTransform"]


def test_bad_and_missing_messages_are_kept_and_counted(tmp_path):
    path = tmp_path / "bad.mcap"
    good = [codec.encode_action(codec.Action(RUN, 5, 0, step, seq, 1)) for step, seq in ((0, 3), (1, 4), (2, 7))]
    late = codec.encode_action(codec.Action(RUN, 5, 0, 2, 6, 1))
    garbage = b"SWRM not really"
    key = keyspace.action_key(RUN, 0)
    recorder = record(
        path,
        [
            (key, good[0]),
            (key, good[1]),
            (key, garbage),
            (key, good[2]),
            (key, late),
            (keyspace.world_key(RUN, "status"), b"{not json"),
            ("swarm/r1/elsewhere", b"x"),
        ],
    )
    report = recorder.finish()
    # 1 and 2 came before the first message seen; 5 never came; 6 came late and filled its gap.
    assert report.dropped == {key: 1} and report.before_start == {key: 2} and report.out_of_order == {key: 1}
    assert report.malformed == {key: 1, keyspace.world_key(RUN, "status"): 1, "swarm/r1/elsewhere": 1}
    topics = by_topic(recorded(path)[0])
    assert [m.data for m in topics[key]] == [*good, late]
    kept = [json.loads(m.data) for m in topics[MALFORMED_TOPIC]]
    assert base64.b64decode(kept[0]["data"]) == garbage and kept[0]["key"] == key
    assert inspect_recording(path).dropped == {key: 1}


def test_inspect_reports_episodes_and_success_rate(tmp_path):
    path = tmp_path / "episodes.mcap"
    record(path, synthetic_episodes(RUN, 2, steps=3, episodes=3)).finish()
    found = inspect_recording(path).to_dict()
    assert found["finished"] and found["episodes_ended"] == 3 and found["success_rate"] == pytest.approx(1 / 3)
    assert [(e["episode"], e["success"], e["steps"]) for e in found["episodes"]] == [
        (0, False, 3),
        (1, True, 3),
        (2, False, 3),
    ]
    assert found["episodes"][0]["outcomes"] == {"uav_0": "arrived", "uav_1": "collision"}
    assert found["duration_s"] > 0 and found["dropped"] == 0 and found["world_config"]
