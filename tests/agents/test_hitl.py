"""Hardware in the loop with emulated PX4s: gateways fly the agents' actions, the world renders where they flew."""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from swarm.fabric import codec
from swarm.launcher import LaunchConfig, Launcher, hitl_line, not_landed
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
    # The world is the run's router: its first ready line says it listens, the next that the vehicles fly.
    assert "vehicles flying=[0]" in (tmp_path / "run" / "logs" / "world.log").read_text()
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


S1_RATE_HZ = 8.0
"""The world's rate for the s1 HITL check: 8 steps a second (each emulator covers a 4 m step in a tenth of a second,
the launcher gives it 40 m/s), eight times real time's 1 Hz; it flew every UAV to the zone on two busy cores."""


def test_hitl_s1_flies_a_whole_episode_with_the_shipped_policies_and_lands_every_vehicle(tmp_path):
    # swarm launch --scenario s1 --mode fly --hitl --emulate --episodes 1, at a faster world rate than 1 Hz. The
    # return to the start between two episodes is the tiny-scenario test's above.
    recording = tmp_path / "s1.mcap"
    launch = LaunchConfig(
        scenario="s1", agents=3, mode="fly", run="hitls1", out=tmp_path / "run", hitl=True, emulate=True,
        rate_hz=S1_RATE_HZ, episodes=1, record=recording, restart_agents=False,
    )
    launcher = Launcher(launch, say=lambda line: None, progress=False)
    summary = launcher.run()
    assert summary["episodes"] == 1 and summary["flights"] == 3, summary
    assert summary["arrivals"] >= 2, summary
    # No vehicle left armed: every gateway landed and saw the disarm, and every emulator stopped disarmed.
    vehicles = summary["vehicles_at_end"]
    assert sorted(vehicles) == ["gateway0", "gateway1", "gateway2", "px4-0", "px4-1", "px4-2"]
    assert summary["not_landed"] == [], vehicles
    assert all(vehicles[f"px4-{i}"].startswith("stopped disarmed") for i in range(3))
    assert all(not child.alive() for child in launcher.children.values())
    covered = summary["recording"]
    assert covered["episodes_recorded"] == 1 and covered["finished"] and covered["dropped"] == 0, covered
    # The geofence (the city) never held a UAV back on its way to the zone.
    for i in range(3):
        assert "outside the geofence" not in (launch.out / "logs" / f"gateway{i}.log").read_text()


def test_not_landed_and_the_hitl_line_name_every_vehicle_not_known_to_be_down():
    ends = {"gateway0": "landed", "gateway1": "stopped", "px4-0": "stopped disarmed, LAND at NED (0.0, 0.0, 0.0)",
            "px4-1": "stopped ARMED, LOITER at NED (0.0, 4.0, -8.0)", "px4-2": "unknown"}
    assert not_landed(ends) == ["gateway1", "px4-1", "px4-2"]
    line = hitl_line({"flights": 9, "arrivals": 8, "not_landed": not_landed(ends)})
    assert line == "HITL: 8 of 9 UAV flights arrived (0.89); NOT landed and disarmed: gateway1, px4-1, px4-2"
    assert hitl_line({"flights": 3, "arrivals": 3, "not_landed": []}).endswith("every vehicle landed and disarmed")


def launch_start() -> tuple[float, float, float]:
    from world import load_scenario

    return load_scenario("tiny").starts[0]


def test_launch_hitl_gives_each_gateway_its_scenario_and_the_world_step(tmp_path):
    launch = LaunchConfig(scenario="s1", agents=3, mode="fly", out=tmp_path / "run", hitl=True, emulate=True,
                          rate_hz=2.0)
    vehicles = {child.name: child.args for child in Launcher(launch, say=lambda line: None)._vehicles()}
    assert sorted(vehicles) == ["gateway0", "gateway1", "gateway2", "px4-0", "px4-1", "px4-2"]
    for i in range(3):
        args = vehicles[f"gateway{i}"]
        # The geofence comes from the scenario's city in this UAV's own frame (swarm gateway --scenario).
        assert args[args.index("--scenario") + 1] == "s1" and args[args.index("--uav") + 1] == str(i)
        assert args[args.index("--return-step") + 1] == "0.5"
        emulator = vehicles[f"px4-{i}"]
        assert float(emulator[emulator.index("--speed") + 1]) >= 4.0 * 2.0  # a 4 m step within a 0.5 s tick


def test_launch_hitl_gives_each_gateway_its_autopilot_system_id(tmp_path):
    launch = LaunchConfig(scenario="s1", agents=3, mode="fly", out=tmp_path / "run", hitl=True, emulate=True,
                          rate_hz=2.0, target_sysid={1: 2})
    vehicles = {child.name: child.args for child in Launcher(launch, say=lambda line: None)._vehicles()}
    for i, sysid in enumerate((1, 2, 1)):
        gateway, emulator = vehicles[f"gateway{i}"], vehicles[f"px4-{i}"]
        assert gateway[gateway.index("--target-sysid") + 1] == str(sysid)
        assert emulator[emulator.index("--sysid") + 1] == str(sysid)
    with pytest.raises(ValueError, match="target_sysid"):
        LaunchConfig(scenario="s1", agents=3, mode="fly", hitl=True, emulate=True, rate_hz=2.0, target_sysid={3: 4})


class FakeGateway:
    """A gateway process that lands on its first SIGINT (``landing_signals`` = 1) or only stops on the second."""

    def __init__(self, name: str, landing_signals: int) -> None:
        self.name, self.landing_signals, self.signals, self.stopped = name, landing_signals, [], False

    def alive(self) -> bool:
        return len(self.signals) < self.landing_signals

    def signal(self, signum: int) -> None:
        self.signals.append(signum)

    def stop(self, timeout_s: float = 10.0) -> None:
        self.stopped = True


def test_launcher_lands_the_gateways_with_one_sigint_and_a_second_stop_sends_another(tmp_path):
    launcher = Launcher(LaunchConfig(scenario="tiny", agents=1, mode="fly", out=tmp_path / "run"), say=lambda _: None)
    landed = FakeGateway("gateway0", landing_signals=1)
    launcher.children = {"gateway0": landed}
    launcher._land_vehicles(["gateway0"])
    assert landed.signals == [signal.SIGINT] and landed.stopped  # one SIGINT: it lands and waits for the disarm
    # Ctrl-C twice: the launcher's second stop() passes a second SIGINT on, which stops a gateway at once.
    slow = FakeGateway("gateway0", landing_signals=2)
    launcher.children = {"gateway0": slow}
    launcher.stop()
    launcher.stop()
    launcher._land_vehicles(["gateway0"])
    assert slow.signals == [signal.SIGINT, signal.SIGINT] and slow.stopped
