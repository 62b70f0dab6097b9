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
