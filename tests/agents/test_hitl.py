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
        emulate=True, rate_hz=4.0, steps=400, episodes=2, record=recording, restart_agents=False,
    )
    launcher = Launcher(launch, say=lambda line: None, progress=False)
    summary = launcher.run()
    assert summary["episodes"] == 2, summary  # two whole episodes: the vehicle flew back to its start in between
    assert "vehicles flying=[0]" in launcher.children["world"].ready_line
    assert all(not child.alive() for child in launcher.children.values())

    poses, telemetry = [], []
    with open(recording, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            if channel.topic == "swarm/hitl/world/poses":
                body = codec.decode_json_message(message.data).body
                if "uav_0" in body["uavs"]:
                    poses.append((body["episode"], body["step"], body["uavs"]["uav_0"]))
            elif channel.topic == "swarm/hitl/uav/0/telemetry":
                telemetry.append(codec.decode_json_message(message.data).body)
    assert len(poses) >= 5 and telemetry
    assert any(t["status"] == "flying" for t in telemetry)
    # The world's UAV went where the emulated autopilot flew it: start plus the gateway's reported offset.
    start = np.array(launch_start(), dtype=float)
    first_episode = [np.array(p) for episode, _, p in poses if episode == poses[0][0]]
    offsets = [t["offset_world_m"] for t in telemetry if t.get("offset_world_m") and t["status"] == "flying"]
    assert offsets and max(np.linalg.norm(p - first_episode[0]) for p in first_episode) > 1.0
    # No rendered pose jumps: across both episodes and the return between them, each pose is within what the
    # vehicle can fly in a tick (a step of 4 m across and 1.6 m up or down, once more when two actions fall in one
    # tick of this 4 Hz world) of the one before; the reset finds the vehicle where the world puts it.
    track = np.array([p for _, _, p in poses])
    one_step = float(np.hypot(4.0, 1.6))
    assert float(np.linalg.norm(np.diff(track, axis=0), axis=1).max()) <= 2 * one_step
    reset = next(k for k, (episode, _, _) in enumerate(poses) if episode != poses[0][0])
    assert np.linalg.norm(track[reset] - track[reset - 1]) < 0.5
    second = [p for episode, step, p in poses if episode == poses[-1][0] and step == 0]
    assert poses[-1][0] == poses[0][0] + 1 and second
    assert np.linalg.norm(np.array(second[0]) - start) < 1e-6  # the second episode starts at the start...
    back = [t for t in telemetry if t["status"] == "returned"]
    assert back and back[0]["returned_episode"] == poses[0][0]  # ...where the vehicle had flown back to
    assert np.linalg.norm(np.array(back[0]["offset_world_m"]) - np.array([0.0, 0.0, start[2]])) < 0.35
    # At the end of the session the gateway landed its vehicle and waited for the disarm.
    assert telemetry[-1]["status"] == "landed" and not telemetry[-1]["armed"]
    assert telemetry[-1]["counters"]["landings_commanded"] == 1


def launch_start() -> tuple[float, float, float]:
    from world import load_scenario

    return load_scenario("tiny").starts[0]
