"""The `swarm record` process on a real router: complete and exact under lockstep, finished on SIGTERM with every
CRC that the `mcap` package's validating readers check, readable but unfinished after SIGKILL."""

from __future__ import annotations

import json
import signal

from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from swarm import __version__
from swarm.cli import main
from swarm.fabric import codec, keyspace
from swarm.recording.foxglove import read_image
from swarm.recording.inspection import inspect_recording
from swarm.recording.mcap_io import read_metadata
from swarm.recording.schemas import camera_topic, reward_topic
from tests.fabric.router_harness import wait_matched
from tests.recording.recording_support import (
    RELIABLE,
    by_topic,
    end,
    frame_for,
    publish_lockstep,
    recorded,
    recorder_child,
    stopped_at_exit,
    wait_until,
)

STEPS = 12


def test_lockstep_session_is_recorded_completely_and_exactly(start_router, tmp_path):
    router = start_router(2)
    run = router.run
    out = tmp_path / "session.mcap"
    with stopped_at_exit(recorder_child(router, out, tmp_path / "recorder.log", "--agents", "2", "--json")) as rec:
        traffic = publish_lockstep(router, n_uavs=2, steps=STEPS)
        expected = sum(len(v) for v in traffic.sent.values())
        raw_topics = set(traffic.sent)
        wait_until(
            lambda: sum(len(v) for t, v in by_topic(recorded(out)[0]).items() if t in raw_topics) == expected,
            "every sent message in the file",
        )
        assert end(rec, signal.SIGTERM) == 0
        # The report is the last line the recorder prints; its output pump may still be reading it.
        report = json.loads(
            wait_until(lambda: rec.tail and rec.tail[-1].startswith("{") and rec.tail[-1], "the recorder's JSON report")
        )

    assert report["finished"] and report["total_dropped"] == 0 and sum(report["malformed"].values()) == 0
    assert sum(report["before_start"].values()) == 0 and sum(report["out_of_order"].values()) == 0
    messages, status = recorded(out)
    assert status.finished, status.reason
    topics = by_topic(messages)
    for key, payloads in traffic.sent.items():
        # Byte for byte, in order, with the sender's sequence number in the MCAP sequence field.
        assert [m.data for m in topics[key]] == payloads, key
        if key.endswith(("/obs", "/action")):
            decode = codec.decode_observation if key.endswith("/obs") else codec.decode_action
            assert [m.sequence for m in topics[key]] == [decode(p).seq for p in payloads]
        else:
            assert [m.sequence for m in topics[key]] == [json.loads(p)["body"]["seq"] for p in payloads]
        assert report["counts"][key] == len(payloads)
    for uav in range(2):
        observations = [codec.decode_observation(p) for p in traffic.sent[keyspace.obs_key(run, uav)]]
        images = topics[camera_topic(uav)]
        assert len(images) == len(observations) == STEPS + 1
        # The recorder's default: foxglove.RawImage in protobuf, the pixels exactly as the world sent them.
        assert {(m.schema_name, m.message_encoding) for m in images} == {("foxglove.RawImage", "protobuf")}
        for obs, image in zip(observations, images, strict=True):
            decoded = read_image(image.schema_name, image.message_encoding, image.data)
            assert decoded.frame.tobytes() == obs.frame.tobytes() == frame_for(obs.episode, obs.step, uav).tobytes()
            assert (decoded.frame_id, decoded.time_ns) == (f"uav_{uav}", image.log_time_ns)
        rewards = [json.loads(m.data)["reward"] for m in topics[reward_topic(uav)]]
        assert rewards == [obs.reward for obs in observations]
    metadata = read_metadata(out)
    assert metadata["swarm"]["version"] == __version__ and metadata["swarm"]["run"] == run
    assert json.loads(metadata["world_config.world_start"]["world_config"])["scenario"] == "tiny"

    found = inspect_recording(out)
    assert found.finished and sum(found.dropped.values()) == 0
    assert [(e["episode"], e["ended"], e["success"]) for e in found.episodes] == [(0, True, False)]
    assert found.channels["/city"]["messages"] == 1

    # Every chunk has its CRC, and the mcap package's readers that check the CRCs read every message.
    assert found.integrity.intact and found.integrity.chunks_ok == found.integrity.chunks > 0
    with open(out, "rb") as stream:
        chunks = [r for r in StreamReader(stream, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and all(chunk.uncompressed_crc != 0 for chunk in chunks)
    with open(out, "rb") as stream:
        assert sum(1 for _ in make_reader(stream, validate_crcs=True).iter_messages()) == len(messages)
    with open(out, "rb") as stream:
        assert sum(1 for _ in NonSeekingReader(stream, validate_crcs=True).iter_messages()) == len(messages)


def test_sigkill_leaves_a_file_readable_up_to_its_last_chunk(start_router, tmp_path, capsys):
    router = start_router(1)
    run = router.run
    out = tmp_path / "killed.mcap"
    sent = []
    with (
        stopped_at_exit(recorder_child(router, out, tmp_path / "recorder.log")) as rec,
        router.session("world") as world,
        world.declare_publisher(keyspace.obs_key(run, 0), **RELIABLE) as publisher,
    ):
        wait_matched(publisher)
        for step in range(20):
            sent.append(
                codec.encode_observation(
                    codec.Observation(run, 9, 0, step, step + 1, 0.0, False, False, frame_for(0, step, 0))
                )
            )
            publisher.put(sent[-1])
        wait_until(
            lambda: len(by_topic(recorded(out)[0]).get(keyspace.obs_key(run, 0), [])) == len(sent),
            "the observations in a complete chunk",
        )
        assert end(rec, signal.SIGKILL) == -signal.SIGKILL

    messages, status = recorded(out)
    assert not status.finished and status.reason
    assert [m.data for m in by_topic(messages)[keyspace.obs_key(run, 0)]] == sent
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "NOT finished" in text and f"{keyspace.obs_key(run, 0)}" in text
    assert f"cut short: the file ends at byte {out.stat().st_size}" in text and "unpack" not in text
    assert main(["inspect", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["finished"] is False and summary["channels"][keyspace.obs_key(run, 0)]["messages"] == 20
    assert summary["dropped"] == 0
