"""`swarm view` against a real router and a publisher as the world, watched by a Foxglove protocol client."""

from __future__ import annotations

import base64
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bench.foxglove_client import Data, FoxgloveClient
from swarm.fabric import codec
from swarm.processes import Child
from tests.fabric.router_harness import WAIT_S, free_port, wait_matched
from tests.recording.recording_support import RELIABLE, frame_for, stopped_at_exit, synthetic_episodes

STEPS = 12


def viewer_child(router, port: int, log: Path) -> Child:
    args = ["view", "--run", router.run, "--creds-dir", str(router.creds_dir), "--connect", router.endpoint,
            "--listen", f"127.0.0.1:{port}", "--nice", "0"]
    child = Child("viewer", args, log).start()
    child.wait_ready(WAIT_S * 2)
    return child


def publish_as_world(router, stop: threading.Event, frames: set[bytes]) -> None:
    """The world's side of synthetic episodes (observations, poses, target, events), paced, until ``stop``; the
    pixels of every uav_0 frame sent go to ``frames``."""
    with router.session("world") as world:
        publishers = {}
        for key, payload in synthetic_episodes(router.run, 2, STEPS, episodes=1000):
            if stop.is_set():
                return
            if "/action" in key:
                continue
            if key not in publishers:
                publishers[key] = world.declare_publisher(key, **RELIABLE)
                wait_matched(publishers[key])
            if key.endswith("/uav/0/obs"):
                frames.add(codec.decode_observation(payload).frame.tobytes())
            publishers[key].put(payload)
            time.sleep(0.004)


def test_a_client_sees_cameras_transforms_and_trails_of_the_running_session(start_router, tmp_path):
    router = start_router(2, run="v1")
    port = free_port()
    with stopped_at_exit(viewer_child(router, port, tmp_path / "viewer.log")) as viewer:
        stop = threading.Event()
        sent_frames: set[bytes] = set()
        publisher = threading.Thread(target=publish_as_world, args=(router, stop, sent_frames), daemon=True)
        publisher.start()
        try:
            with FoxgloveClient(f"ws://127.0.0.1:{port}") as client:
                client.subscribe("/uav_0/camera", "/tf/uav_0", "/trails")
                got: dict[str, list[Data]] = {}
                deadline = time.monotonic() + WAIT_S * 3
                while time.monotonic() < deadline and not all(len(got.get(t, [])) >= 3 for t in client.wanted):
                    data = client.poll(1.0)
                    if isinstance(data, Data):
                        got.setdefault(data.topic, []).append(data)
                channels = dict(client.channels)
        finally:
            stop.set()
            publisher.join(WAIT_S)
        assert viewer.stop() == 0
    report = (tmp_path / "viewer.log").read_text().strip().splitlines()[-1]
    assert re.fullmatch(r"viewer: \d+ samples received, \d+ dropped at the viewer, \d+ messages served on \d+ "
                        r"topics; publish to send p50 [\d.]+ ms, p95 [\d.]+ ms", report), report
    assert {t: len(got.get(t, [])) >= 3 for t in ("/uav_0/camera", "/tf/uav_0", "/trails")} == dict.fromkeys(
        ("/uav_0/camera", "/tf/uav_0", "/trails"), True
    ), {t: len(v) for t, v in got.items()}
    assert channels["/uav_0/camera"]["schemaName"] == "foxglove.RawImage"
    assert channels["/tf/uav_0"]["schemaName"] == "foxglove.FrameTransform"
    assert "/world/events" in channels and "/world/poses" in channels
    assert not any(topic.startswith("swarm/") for topic in channels)  # codec channels are not served

    assert {frame_for(0, step, 0).tobytes() for step in range(STEPS + 1)} <= sent_frames
    for data in got["/uav_0/camera"]:
        image = data.json()
        assert (image["frame_id"], image["width"], image["height"], image["encoding"]) == ("uav_0", 84, 84, "rgb8")
        pixels = np.frombuffer(base64.b64decode(image["data"]), np.uint8)
        assert pixels.tobytes() in sent_frames
        assert image["timestamp"]["sec"] * 10**9 + image["timestamp"]["nsec"] == data.log_time_ns

    sent_positions = {(4.0 + 3.0 * step, 8.0, 8.0) for step in range(1, STEPS + 1)}
    for data in got["/tf/uav_0"]:
        tf = data.json()
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "uav_0")
        assert (tf["translation"]["x"], tf["translation"]["y"], tf["translation"]["z"]) in sent_positions

    for data in got["/trails"]:
        trails = {e["id"]: e["lines"][0]["points"] for e in data.json()["entities"]}
        xs = [p["x"] for p in trails["trail_0"]]
        assert xs == [4.0 + 3.0 * step for step in range(1, len(xs) + 1)]  # the episode's path from its first step


def run_view(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm.cli", "view", "--nice", "0", *args],
                          capture_output=True, text=True, timeout=WAIT_S * 3)


def test_port_in_use_no_router_and_wrong_credentials_are_one_line_errors(start_router, tmp_path):
    import socket

    router = start_router(2, run="v2")
    common = ["--run", "v2", "--creds-dir", str(router.creds_dir)]
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        in_use = run_view(*common, "--connect", router.endpoint, "--listen", f"127.0.0.1:{taken}")
    no_router = run_view(*common, "--connect", f"tcp/127.0.0.1:{free_port()}", "--listen", "127.0.0.1:0")
    other = start_router(2, run="v2", creds_dir=tmp_path / "other-creds")
    wrong = run_view(*common, "--connect", other.endpoint, "--listen", "127.0.0.1:0")
    for result, words in ((in_use, f"127.0.0.1:{taken}"), (no_router, "no router"), (wrong, "no router")):
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 1 and len(lines) == 1, result.stderr
        assert lines[0].startswith("swarm view: error: ") and words in lines[0], lines[0]
    assert "in use" in in_use.stderr


@pytest.mark.parametrize("text", ["8765", "host:", ":80", "h:70000"])
def test_a_listen_address_is_host_and_port(text):
    from swarm.view.live import parse_listen

    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_listen(text)


def test_launch_refuses_a_view_port_in_use_before_starting_anything(tmp_path):
    import socket

    with socket.create_server(("127.0.0.1", 0)) as busy:
        taken = busy.getsockname()[1]
        result = subprocess.run(
            [sys.executable, "-m", "swarm.cli", "launch", "--scenario", "tiny", "--agents", "1", "--mode", "fly",
             "--out", str(tmp_path / "run"), "--view", f"127.0.0.1:{taken}"],
            capture_output=True, text=True, timeout=WAIT_S * 3,
        )
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith(f"swarm launch: error: --view 127.0.0.1:{taken}: ") and "in use" in lines[0]
    assert not (tmp_path / "run").exists()


def test_launch_view_serves_a_fly_session_to_a_client_and_stops_the_viewer(tmp_path):
    from swarm.launcher import LaunchConfig, Launcher
    from tests.agents.test_fly_cli import moving_policy

    port = free_port()
    cfg = LaunchConfig(scenario="tiny", agents=1, mode="fly", steps=60, run="lv", out=tmp_path / "run",
                       policy_dir=moving_policy(tmp_path / "policies"), restart_agents=False,
                       view=f"127.0.0.1:{port}")
    launcher = Launcher(cfg, say=lambda line: None, progress=False)
    result: list[dict] = []
    session = threading.Thread(target=lambda: result.append(launcher.run()), daemon=True)
    session.start()
    got: dict[str, list[Data]] = {}
    deadline = time.monotonic() + 120
    while not ("viewer" in launcher.children and launcher.children["viewer"].ready.is_set()):
        assert session.is_alive() and time.monotonic() < deadline, "the viewer never got ready"
        time.sleep(0.05)
    from websockets.exceptions import ConnectionClosed

    with FoxgloveClient(f"ws://127.0.0.1:{port}") as client:
        client.subscribe("/uav_0/camera", "/tf/uav_0", "/city")
        try:
            while session.is_alive() and time.monotonic() < deadline:
                data = client.poll(0.5)
                if isinstance(data, Data):
                    got.setdefault(data.topic, []).append(data)
        except ConnectionClosed:
            pass  # the launcher stopped the viewer at the end of the session
    session.join(30)
    assert result and result[0]["status"]["total_steps"] == 60
    assert launcher.children["viewer"].returncode() == 0
    assert {"/uav_0/camera", "/tf/uav_0", "/city"} <= set(got), {t: len(v) for t, v in got.items()}
    image = got["/uav_0/camera"][-1].json()
    assert np.frombuffer(base64.b64decode(image["data"]), np.uint8).size == 84 * 84 * 3
    city = got["/city"][0].json()
    assert {e["id"] for e in city["entities"]} >= {"ground", "buildings", "target_zone", "target", "uav_0"}
