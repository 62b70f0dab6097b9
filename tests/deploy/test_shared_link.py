"""Several vehicles on one MAVLink link (PX4 SITL instances joined by a MAVLink router): each gateway commands and
reads only its own autopilot's system id.

The link is a small UDP hub on 127.0.0.1 that passes every datagram from one peer on to all the others, as a
MAVLink router does.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from deploy.gateway import Gateway, GatewayConfig
from deploy.px4 import LAND, MAV, OFFBOARD
from deploy.px4_emulator import EmulatorConfig, Px4Emulator
from tests.deploy.conftest import FAST_EMULATOR, FAST_GATEWAY, WAIT_S, wait_for

ROOT = Path(__file__).resolve().parents[2]


class UdpHub:
    """Every datagram received from one peer is sent to every other peer heard so far."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.peers: set[tuple[str, int]] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, peer = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            self.peers.add(peer)
            for other in list(self.peers):
                if other != peer:
                    with contextlib.suppress(OSError):
                        self.sock.sendto(data, other)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.sock.close()


@pytest.fixture
def hub() -> Iterator[UdpHub]:
    link = UdpHub()
    yield link
    link.stop()


def test_a_gateway_flies_system_1_by_default_even_when_another_vehicle_is_heard_first(hub):
    url = f"udpout:127.0.0.1:{hub.port}"
    other = Px4Emulator(EmulatorConfig(mavlink_url=url, sysid=3, **FAST_EMULATOR)).start()
    gateway = Gateway(GatewayConfig(mavlink_url=url, **FAST_GATEWAY))
    mine: Px4Emulator | None = None
    starting = threading.Thread(target=gateway.start, daemon=True)
    try:
        starting.start()
        wait_for(lambda: len(hub.peers) == 2, "the gateway and vehicle 3 on the link")
        time.sleep(0.3)  # vehicle 3's heartbeats (20 Hz) reach the gateway first
        mine = Px4Emulator(EmulatorConfig(mavlink_url=url, sysid=1, **FAST_EMULATOR)).start()
        wait_for(lambda: gateway.telemetry().status == "flying", "the gateway at its mission altitude")
        assert mine.snapshot().armed and mine.snapshot().mode_name == "OFFBOARD"
        state = other.snapshot()
        assert not state.armed and state.mode_name == "LOITER"
        assert state.counters["setpoints_other_target"] > 0 and state.counters["setpoints_accepted"] == 0
        assert gateway.telemetry().position_ned_m == pytest.approx(mine.snapshot().position_ned_m, abs=0.5)
    finally:
        gateway.stop()
        starting.join(timeout=WAIT_S)
        other.stop()
        if mine is not None:
            mine.stop()


def test_a_gateway_that_hears_only_other_systems_says_which_to_target(hub):
    url = f"udpout:127.0.0.1:{hub.port}"
    with Px4Emulator(EmulatorConfig(mavlink_url=url, sysid=2, **FAST_EMULATOR)).start():
        gateway = Gateway(GatewayConfig(mavlink_url=url, **{**FAST_GATEWAY, "connect_timeout_s": 1.0}))
        with pytest.raises(Exception, match=r"only from system\(s\) 2: give --target-sysid"):
            gateway.start()


def test_three_gateways_fly_three_px4s_on_one_shared_link_in_mavlink_2(hub, tmp_path):
    # As PX4 SITL instances 0..2 (MAV_SYS_ID 1..3) behind a MAVLink router: every vehicle hears every gateway, and
    # answers every other gateway's commands with FAILED acks addressed to that gateway's system and component.
    emulator_toml = tmp_path / "emulator.toml"
    emulator_toml.write_text("".join(f"{k} = {v!r}\n" for k, v in FAST_EMULATOR.items()))
    gateway_toml = tmp_path / "gateway.toml"
    gateway_toml.write_text("".join(f"{k} = {v!r}\n" for k, v in FAST_GATEWAY.items()))
    env = {**os.environ, "MAVLINK20": "1"}  # MAVLink 2: acks name their requester
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    swarm = [sys.executable, "-m", "swarm.cli"]
    url = f"udpout:127.0.0.1:{hub.port}"
    emulators, gateways = [], []
    try:
        for sysid in (1, 2, 3):
            emulators.append(subprocess.Popen(
                [*swarm, "px4-emulator", "--mavlink", url, "--sysid", str(sysid), "--config", str(emulator_toml)],
                cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            ))
        wait_for(lambda: len(hub.peers) == 3, "three vehicles on the link")
        for uav in range(3):
            gateways.append(subprocess.Popen(
                [*swarm, "gateway", "--uav", str(uav), "--mavlink", url, "--target-sysid", str(uav + 1),
                 "--compid", str(191 + uav), "--config", str(gateway_toml), "--action-timeout", "0.3",
                 "--land-after", "1.0"],
                cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            ))
        results = [gateway.communicate(timeout=6 * WAIT_S) for gateway in gateways]
        for uav, (gateway, (out, err)) in enumerate(zip(gateways, results, strict=True)):
            assert gateway.returncode == 0, err[-3000:]
            assert out.splitlines()[-1] == f"gateway {uav}: landed"
            assert f"gateway {uav}: autopilot {uav + 1}/1 heard" in err
        for emulator in emulators:
            emulator.send_signal(signal.SIGTERM)
        logs = [emulator.communicate(timeout=WAIT_S)[1] for emulator in emulators]
        for sysid, log in zip((1, 2, 3), logs, strict=True):
            # Each vehicle was armed once, by its own gateway, flew, landed and disarmed; the other gateways'
            # setpoints were not for it.
            assert log.count(" armed") == 1 and "disarmed (landed)" in log, log[-2000:]
            assert "setpoint for" in log and "ignored" in log, f"vehicle {sysid} heard no other gateway's setpoint"
    finally:
        for process in [*gateways, *emulators]:
            if process.poll() is None:
                process.kill()
            process.wait()


class Mavlink2Autopilot:
    """A PX4-like peer on a raw UDP socket in MAVLink 2 (pymavlink's v2 dialect used directly, so this process's
    pymavlink stays as it is): it answers every command first with a FAILED ack addressed to another gateway's
    component, as a PX4 on a shared link does to a command meant for another system, then with its own ack."""

    def __init__(self, other_compid: int) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as v2

        self.v2, self.other_compid = v2, other_compid
        self.mav = v2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = v2.MAVLink(None)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.peer: tuple[str, int] | None = None
        self.position, self.armed, self.mode = [0.0, 0.0, 0.0], False, 0
        self.acks_sent: list[tuple[int, int, int, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _send(self, msg) -> None:
        if self.peer is not None:
            self.sock.sendto(msg.pack(self.mav), self.peer)

    def _run(self) -> None:
        v2 = self.v2
        while not self._stop.is_set():
            try:
                data, self.peer = self.sock.recvfrom(65535)
                messages = self.parser.parse_buffer(data) or []
            except (TimeoutError, v2.MAVError):
                messages = []
            for msg in messages:
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and self.mode == OFFBOARD.custom_mode:
                    self.position = [msg.x, msg.y, msg.z]
                elif msg.get_type() == "COMMAND_LONG":
                    source = (msg.get_srcSystem(), msg.get_srcComponent())
                    for target in ((source[0], self.other_compid), source):
                        result = v2.MAV_RESULT_FAILED if target != source else v2.MAV_RESULT_ACCEPTED
                        self._send(self.mav.command_ack_encode(msg.command, result, 0, 0, *target))
                        self.acks_sent.append((msg.command, result, *target))
                    if msg.command == v2.MAV_CMD_DO_SET_MODE:
                        self.mode = OFFBOARD.custom_mode
                    elif msg.command == v2.MAV_CMD_COMPONENT_ARM_DISARM:
                        self.armed = bool(msg.param1)
                    elif msg.command == v2.MAV_CMD_NAV_LAND:
                        self.position[2], self.armed, self.mode = 0.0, False, LAND.custom_mode
            base = v2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (v2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            self._send(self.mav.heartbeat_encode(v2.MAV_TYPE_QUADROTOR, v2.MAV_AUTOPILOT_PX4, base, self.mode, 3))
            self._send(self.mav.local_position_ned_encode(0, *self.position, 0.0, 0.0, 0.0))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.sock.close()


def test_a_mavlink_2_ack_addressed_to_another_component_is_not_the_gateways(tmp_path):
    autopilot = Mavlink2Autopilot(other_compid=192)
    gateway_toml = tmp_path / "gateway.toml"
    gateway_toml.write_text("".join(f"{k} = {v!r}\n" for k, v in FAST_GATEWAY.items()))
    env = {**os.environ, "MAVLINK20": "1"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    command = [sys.executable, "-m", "swarm.cli", "gateway", "--uav", "0", "--mavlink",
               f"udpout:127.0.0.1:{autopilot.port}", "--compid", "191", "--config", str(gateway_toml),
               "--action-timeout", "0.2", "--land-after", "0.5"]
    try:
        gateway = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=6 * WAIT_S)
    finally:
        autopilot.stop()
    assert gateway.returncode == 0, gateway.stderr[-3000:]
    assert gateway.stdout.splitlines()[-1] == "gateway 0: landed"
    # Every command (set mode, arm, land) first drew a FAILED ack meant for component 192: the gateway ignored them.
    failed_for_other = [ack for ack in autopilot.acks_sent if ack[1] == MAV.MAV_RESULT_FAILED]
    assert len(failed_for_other) >= 3 and all(ack[2:] == (255, 192) for ack in failed_for_other)
