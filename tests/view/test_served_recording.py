"""`swarm replay --view`: a recording served with playback control, sought by a Foxglove protocol client."""

from __future__ import annotations

import base64
import re
import threading
import time
from pathlib import Path

import numpy as np

from bench.foxglove_client import PAUSE, PLAY, Data, FoxgloveClient, PlaybackState
from swarm.recording.mcap_io import McapFileWriter
from swarm.recording.recorder import SessionRecorder
from swarm.recording.schemas import LIBRARY
from swarm.view.served import RecordingServer, ServeConfig
from tests.fabric.router_harness import WAIT_S
from tests.recording.recording_support import frame_for, synthetic_episodes

T0 = 1_700_000_000 * 10**9
TICK_NS = 5_000_000
STEPS, EPISODES = 10, 3


def write_recording(path: Path) -> dict[int, tuple[int, int]]:
    """A synthetic session, one message every TICK_NS; returns each uav_0 observation's (episode, step) by log time."""
    from swarm.fabric import codec

    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), "r1")
    frames = {}
    for i, (key, payload) in enumerate(synthetic_episodes("r1", 2, STEPS, episodes=EPISODES)):
        t = T0 + i * TICK_NS
        recorder.on_sample(key, payload, t)
        if key.endswith("uav/0/obs"):
            msg = codec.decode_observation(payload, run="r1")
            frames[t] = (msg.episode, msg.step)
    recorder.finish()
    return frames


def next_of(client: FoxgloveClient, kind: type, topic: str | None = None):
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        got = client.poll(1.0)
        if isinstance(got, kind) and (topic is None or got.topic == topic):
            return got
    raise AssertionError(f"no {kind.__name__} {topic or ''} within {WAIT_S} s")


def state_for(client: FoxgloveClient, request_id: str) -> PlaybackState:
    """The playback state that answers ``request_id`` (data frames on the way are skipped)."""
    state = next_of(client, PlaybackState)
    while state.request_id != request_id:
        state = next_of(client, PlaybackState)
    return state


def test_a_client_plays_and_seeks_a_served_recording(tmp_path):
    path = tmp_path / "session.mcap"
    frames = write_recording(path)
    lines: list[str] = []
    server = RecordingServer(ServeConfig(recording=path, listen="127.0.0.1:0", speed=1.0), announce=lines.append)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while not lines and time.monotonic() < deadline:
            time.sleep(0.05)
        port = int(re.search(r"ws://127\.0\.0\.1:(\d+)", lines[0]).group(1))
        with FoxgloveClient(f"ws://127.0.0.1:{port}") as client:
            assert "playbackControl" in client.server_info["capabilities"], client.server_info
            client.subscribe("/uav_0/camera", "/tf/uav_0")
            deadline = time.monotonic() + WAIT_S
            while {"/uav_0/camera", "/tf/uav_0"} - set(client.channels) and time.monotonic() < deadline:
                client.poll(0.2)
            times = sorted(frames)
            for request_id, target in (("mid", times[len(times) // 2] - 1), ("start", T0), ("late", times[-3] + 1)):
                # Paused and drained first, so that no frame sent before the seek is taken for one after it.
                client.request(PAUSE, speed=2.0, request_id=f"pause-{request_id}")
                paused = state_for(client, f"pause-{request_id}")
                assert paused.status in ("paused", "ended") and not paused.did_seek
                while client.poll(0.3) is not None:
                    pass
                client.request(PLAY, speed=2.0, seek_ns=target, request_id=request_id)
                state = state_for(client, request_id)
                assert (state.did_seek, state.status, state.speed) == (True, "playing", 2.0)
                camera = next_of(client, Data, "/uav_0/camera")
                # The first frame after the seek is the first one recorded at or after the time sought.
                expected = min(t for t in times if t >= target)
                assert camera.log_time_ns == expected
                episode, step = frames[expected]
                pixels = np.frombuffer(base64.b64decode(camera.json()["data"]), np.uint8)
                assert pixels.tobytes() == frame_for(episode, step, 0).tobytes()
    finally:
        server.stop()
        thread.join(WAIT_S)
    assert not thread.is_alive()
    assert len(server.playback.seeks) == 3


def test_a_recording_cut_short_is_served_up_to_its_last_complete_chunk(tmp_path):
    from swarm.view.served import RecordingSource

    path = tmp_path / "session.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY, chunk_size=8192), "r1")
    for i, (key, payload) in enumerate(synthetic_episodes("r1", 2, STEPS, episodes=EPISODES)):
        recorder.on_sample(key, payload, T0 + i * TICK_NS)
    recorder.finish()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.7)])  # a killed recorder: no index, no footer

    full, partial = RecordingSource(path), RecordingSource(cut)
    assert (full.indexed, partial.indexed) == (True, False)
    assert partial.start_ns == full.start_ns and partial.end_ns < full.end_ns
    assert [c.data for c in partial.cities] == [c.data for c in full.cities if c.log_time_ns <= partial.end_ns]
    seek = (partial.start_ns + partial.end_ns) // 2
    after_cut = [(m.topic, m.log_time_ns, m.data) for m in partial.messages(seek)]
    indexed = [(m.topic, m.log_time_ns, m.data) for m in full.messages(seek) if m.log_time_ns <= partial.end_ns]
    assert after_cut and sorted(after_cut) == sorted(indexed)
    assert min(t for _, t, _ in after_cut) >= seek
