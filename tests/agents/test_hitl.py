"""Hardware in the loop with emulated PX4s: gateways fly the agents' actions, the world renders where they flew."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from swarm.fabric import codec
from swarm.launcher import LaunchConfig, Launcher
from training.checkpoint import save_learner
from training.config import make_config
from training.learner import Learner


def test_launch_hitl_emulated_flies_the_policy_through_px4_and_poses_the_world_from_telemetry(tmp_path):
    policies = tmp_path / "policies"
    config = make_config("c51-duel", "cpu", scenario="tiny", buffer_size=64, batch_size=8)
    save_learner(Learner(config, 0), policies / "uav0.pt", run_dir=policies, frames_dir=Path("replay"), segments=[])
    recording = tmp_path / "hitl.mcap"
    launch = LaunchConfig(
        scenario="tiny", agents=1, mode="fly", run="hitl", out=tmp_path / "run", policy_dir=policies, hitl=True,
        emulate=True, rate_hz=4.0, steps=24, episodes=1, record=recording, restart_agents=False,
    )
    launcher = Launcher(launch, say=lambda line: None, progress=False)
    summary = launcher.run()
    assert summary["status"]["total_steps"] > 0
    assert "vehicles flying=[0]" in launcher.children["world"].ready_line
    assert all(not child.alive() for child in launcher.children.values())

    poses, telemetry = [], []
    with open(recording, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            if channel.topic == "swarm/hitl/world/poses":
                body = codec.decode_json_message(message.data).body
                if "uav_0" in body["uavs"]:
                    poses.append(body["uavs"]["uav_0"])
            elif channel.topic == "swarm/hitl/uav/0/telemetry":
                telemetry.append(codec.decode_json_message(message.data).body)
    assert len(poses) >= 5 and telemetry
    assert any(t["status"] == "flying" for t in telemetry)
    # The world's UAV went where the emulated autopilot flew it: start plus the gateway's reported offset.
    moved = np.linalg.norm(np.array(poses[-1]) - np.array(poses[0]))
    offsets = [t["offset_world_m"] for t in telemetry if t.get("offset_world_m")]
    assert moved > 1.0 and offsets
    start = np.array(launch_start(), dtype=float)
    flown = np.array(offsets[-1]) + np.array([start[0], start[1], 0.0])
    assert np.linalg.norm(flown - np.array(poses[-1])) < 4.0 + 1e-6  # within one step of the last telemetry


def launch_start() -> tuple[float, float, float]:
    from world import load_scenario

    return load_scenario("tiny").starts[0]
