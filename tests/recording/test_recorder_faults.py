"""The recorder never dies on a message: frames it cannot draw, oversized and malformed messages, a failing
derived channel; each is still recorded (byte for byte on its key, or clipped under /malformed) and counted."""

from __future__ import annotations

import base64
import json
import signal

import numpy as np
import pytest

from swarm.fabric import codec, keyspace
from swarm.recording.inspection import inspect_recording
from swarm.recording.mcap_io import McapFileWriter
from swarm.recording.recorder import MALFORMED_KEEP_BYTES, SessionRecorder
from swarm.recording.schemas import LIBRARY, MALFORMED_TOPIC, camera_topic, reward_topic
from tests.fabric.router_harness import wait_matched
from tests.recording.recording_support import (
    RELIABLE,
    by_topic,
    end,
    frame_for,
    recorded,
    recorder_child,
    stopped_at_exit,
    wait_until,
)

RUN = "r1"
T0 = 1_700_000_000_000_000_000


def observation(step: int, frame: np.ndarray, run: str = RUN) -> bytes:
    return codec.encode_observation(codec.Observation(run, 9, 0, step, step + 1, 0.5, False, False, frame))


def test_a_frame_it_cannot_draw_is_recorded_byte_for_byte_and_counted(tmp_path):
    path = tmp_path / "mono.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN)
    key = keyspace.obs_key(RUN, 0)
    mono = observation(0, np.full((84, 84, 1), 7, dtype=np.uint8))
    good = observation(1, frame_for(0, 1, 0))
    recorder.on_sample(key, mono, T0)
    recorder.on_sample(key, good, T0 + 1)
    report = recorder.finish()
    assert report.finished and report.undrawn == {key: 1} and report.malformed == {}
    topics = by_topic(recorded(path)[0])
    assert [m.data for m in topics[key]] == [mono, good]
    assert len(topics[camera_topic(0)]) == 1, "the RGB frame after it is still drawn"
    assert [json.loads(m.data)["step"] for m in topics[reward_topic(0)]] == [0, 1]
    assert report.dropped == {key: 0}
    assert "not drawn 1" in "\n".join(report.lines())
    found = inspect_recording(path)
    assert (found.malformed, found.undrawn) == (0, 1) and "malformed 0, not drawn 1" in found.text()


def test_an_error_in_a_derived_channel_does_not_escape(tmp_path, monkeypatch):
    path = tmp_path / "boom.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN)

    def broken(*args, **kwargs):
        raise RuntimeError("a drawing bug")

    monkeypatch.setattr(recorder, "_image", broken)
    key = keyspace.obs_key(RUN, 0)
    payload = observation(0, frame_for(0, 0, 0))
    recorder.on_sample(key, payload, T0)
    report = recorder.finish()
    assert report.undrawn == {key: 1}
    assert [m.data for m in by_topic(recorded(path)[0])[key]] == [payload]


@pytest.mark.parametrize("channel", ["obs", "action", "world"])
def test_oversized_messages_are_clipped_with_their_length(tmp_path, channel):
    path = tmp_path / "big.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN)
    key = {
        "obs": keyspace.obs_key(RUN, 0),
        "action": keyspace.action_key(RUN, 0),
        "world": keyspace.world_key(RUN, "status"),
    }[channel]
    cap = recorder.size_cap(key)
    assert cap < 5_000_000
    # On the observation key, a well-formed observation of a 1290 x 1290 frame: 5 MB, far above an 84 x 84 world's.
    big_frame = np.zeros((1290, 1290, 3), dtype=np.uint8)
    payload = observation(0, big_frame) if channel == "obs" else b"x" * 5_000_000
    recorder.on_sample(key, payload, T0)
    report = recorder.finish()
    assert report.malformed == {key: 1}
    assert key not in report.counts, "an oversized message is not decoded or drawn"
    (kept,) = [json.loads(m.data) for m in by_topic(recorded(path)[0])[MALFORMED_TOPIC]]
    assert kept["fault"] == "size" and kept["key"] == key and kept["length"] == len(payload)
    assert base64.b64decode(kept["data"]) == payload[:MALFORMED_KEEP_BYTES]
    assert path.stat().st_size < 100_000


def test_caps_fit_the_messages_of_the_world(tmp_path):
    recorder = SessionRecorder(McapFileWriter(tmp_path / "caps.mcap", library=LIBRARY), RUN)
    obs = observation(0, frame_for(0, 0, 0), run="r" * 64)
    assert len(obs) <= recorder.size_cap(keyspace.obs_key(RUN, 0)) < 2 * len(obs)
    from world import load_scenario

    recorder.use_world_config(load_scenario("tiny").replace(image_size=128).to_dict(), T0, source="scenario")
    big = observation(0, np.zeros((128, 128, 3), dtype=np.uint8))
    assert len(big) <= recorder.size_cap(keyspace.obs_key(RUN, 0))
    recorder.finish()


def test_malformed_messages_are_kept_up_to_the_cap_with_their_length(tmp_path):
    path = tmp_path / "bad.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN)
    key = keyspace.obs_key(RUN, 1)
    garbage = b"SWRM" + bytes(range(256)) * 40  # under the observation cap, but does not decode
    assert len(garbage) > MALFORMED_KEEP_BYTES
    recorder.on_sample(key, garbage, T0)
    report = recorder.finish()
    assert report.malformed == {key: 1}
    (kept,) = [json.loads(m.data) for m in by_topic(recorded(path)[0])[MALFORMED_TOPIC]]
    assert kept["length"] == len(garbage) and base64.b64decode(kept["data"]) == garbage[:MALFORMED_KEEP_BYTES]


def test_clipped_intake_keeps_the_length(tmp_path):
    """What the recorder process queues from a Zenoh callback: at most the cap, with the original size."""
    path = tmp_path / "intake.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN)
    key = keyspace.action_key(RUN, 0)
    data, size = recorder.clip(key, b"y" * 3_000_000)
    assert size == 3_000_000 and len(data) == MALFORMED_KEEP_BYTES
    small = codec.encode_action(codec.Action(RUN, 1, 0, 0, 1, 2))
    assert recorder.clip(key, small) == (small, len(small))
    recorder.on_sample(key, data, T0, size=size)
    report = recorder.finish()
    (kept,) = [json.loads(m.data) for m in by_topic(recorded(path)[0])[MALFORMED_TOPIC]]
    assert report.malformed == {key: 1} and kept["length"] == 3_000_000 and kept["fault"] == "size"


def test_recorder_process_survives_a_mono_frame_and_a_flood(start_router, tmp_path):
    """With the world's credentials: an 84x84x1 observation and a 6 MB one, then good traffic; the recorder
    process keeps recording and finishes its file."""
    router = start_router(1)
    run = router.run
    out = tmp_path / "session.mcap"
    key = keyspace.obs_key(run, 0)
    with stopped_at_exit(recorder_child(router, out, tmp_path / "recorder.log", "--agents", "1", "--json")) as rec:
        with router.session("world") as world:
            publisher = world.declare_publisher(key, **RELIABLE)
            wait_matched(publisher)
            sent = [
                observation(0, np.full((84, 84, 1), 3, dtype=np.uint8), run=run),
                observation(1, np.zeros((1400, 1400, 3), dtype=np.uint8), run=run),
                observation(2, frame_for(0, 2, 0), run=run),
            ]
            for payload in sent:
                publisher.put(payload)
            wait_until(lambda: len(by_topic(recorded(out)[0]).get(camera_topic(0), [])) == 1, "the good frame drawn")
        assert rec.alive()
        assert end(rec, signal.SIGTERM) == 0
        report = json.loads(
            wait_until(lambda: rec.tail and rec.tail[-1].startswith("{") and rec.tail[-1], "the recorder's JSON report")
        )
    assert report["finished"] and report["undrawn"] == {key: 1} and report["malformed"] == {key: 1}
    topics = by_topic(recorded(out)[0])
    assert [m.data for m in topics[key]] == [sent[0], sent[2]]
    kept = [json.loads(m.data) for m in topics[MALFORMED_TOPIC]]
    assert [(k["fault"], k["length"]) for k in kept] == [("derived", 0), ("size", len(sent[1]))]
