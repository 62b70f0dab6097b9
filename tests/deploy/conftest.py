"""Gateways, emulated PX4 vehicles and raw MAVLink clients on free loopback UDP ports; all stopped in teardown.

Timings are shortened (fast vehicle, short warm-up and time-outs) so that each flight takes about a second;
every wait polls a condition until a deadline.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import pytest
from pymavlink import mavutil

from deploy.gateway import Gateway, GatewayConfig
from deploy.px4_emulator import EmulatorConfig, Px4Emulator

MAV = mavutil.mavlink
WAIT_S = 10.0
"""Longest wait for anything that should happen; a passing test waits far less."""
POLL_S = 0.01
"""Interval between two looks at a condition."""

FAST_EMULATOR = dict(
    speed_mps=40.0,
    climb_mps=20.0,
    land_mps=10.0,
    heartbeat_hz=20.0,
    position_hz=50.0,  # a 40 m/s vehicle: positions 0.8 m apart at most
    offboard_warmup_s=0.3,
    offboard_loss_s=0.3,
    disarm_land_s=0.2,
)
FAST_GATEWAY = dict(
    mission_altitude_m=5.0,
    prestream_s=0.5,
    setpoint_hz=20.0,
    heartbeat_hz=5.0,
    telemetry_hz=20.0,
    connect_timeout_s=5.0,
    ack_timeout_s=0.5,
    retry_delay_s=0.05,
    climb_timeout_s=5.0,
    action_timeout_s=5.0,
    land_after_s=10.0,
    link_lost_s=0.6,
)

T = TypeVar("T")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_for(condition: Callable[[], T], what: str, timeout: float = WAIT_S) -> T:
    """Poll ``condition`` until it returns something truthy (returned), or fail naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(POLL_S)


def near(a: tuple[float, ...], b: tuple[float, ...], tolerance: float = 0.05) -> bool:
    return math.dist(a, b) <= tolerance


class Client:
    """A raw pymavlink peer (a ground station by default) talking to a ``udpin:`` vehicle."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=compid)
        # A udpin vehicle answers only peers it has heard from.
        self.conn.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self.acks: list[tuple[int, int]] = []

    def recv(self, kind: str, condition: Callable[[Any], bool] = lambda m: True, timeout: float = WAIT_S) -> Any:
        """The next message of ``kind`` from the vehicle that passes ``condition``."""
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            msg = self.conn.recv_match(blocking=True, timeout=remaining)
            if msg is None:
                break
            if msg.get_type() == "COMMAND_ACK":
                self.acks.append((msg.command, msg.result))
            if msg.get_type() == kind and condition(msg):
                return msg
        pytest.fail(f"no {kind} within {timeout:g} s")

    def command(self, command: int, *params: float, target: tuple[int, int] = (1, 1)) -> int:
        """Send a COMMAND_LONG and return the result of its ack."""
        params7 = (tuple(float(p) for p in params) + (0.0,) * 7)[:7]
        self.conn.mav.command_long_send(*target, command, 0, *params7)
        return self.recv("COMMAND_ACK", lambda m: m.command == command).result

    def set_mode(self, main: int, sub: int = 0) -> int:
        return self.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def setpoint(
        self,
        position: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        frame: int = MAV.MAV_FRAME_LOCAL_NED,
        mask: int = 3576,
        velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
        acceleration: tuple[float, float, float] = (0.0, 0.0, 0.0),
        target: tuple[int, int] = (1, 1),
    ) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            0, *target, frame, mask, *position, *velocity, *acceleration, 0.0, 0.0
        )

    def stream(self, seconds: float, hz: float = 10.0, **setpoint: Any) -> None:
        """Send setpoints at ``hz`` for ``seconds``, reading the vehicle's messages between them."""
        end = time.monotonic() + seconds
        while (now := time.monotonic()) < end:
            self.setpoint(**setpoint)
            next_send = min(end, now + 1.0 / hz)
            while (remaining := next_send - time.monotonic()) > 0:
                msg = self.conn.recv_match(blocking=True, timeout=remaining)
                if msg is not None and msg.get_type() == "COMMAND_ACK":
                    self.acks.append((msg.command, msg.result))

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def vehicle() -> Iterator[Callable[..., tuple[Px4Emulator, int]]]:
    """Factory: vehicle(listen=True, **config changes) -> (a started emulator on udpin, or udpout, and its port)."""
    started: list[Px4Emulator] = []

    def start(listen: bool = True, **changes: Any) -> tuple[Px4Emulator, int]:
        port = free_udp_port()
        url = f"{'udpin' if listen else 'udpout'}:127.0.0.1:{port}"
        emulator = Px4Emulator(EmulatorConfig(mavlink_url=url, **changes)).start()
        started.append(emulator)
        return emulator, port

    yield start
    for emulator in started:
        emulator.stop()


@pytest.fixture
def client() -> Iterator[Callable[..., Client]]:
    """Factory: client(port, sysid=255, compid=190) -> a raw MAVLink peer of a udpin vehicle."""
    opened: list[Client] = []

    def open_client(port: int, sysid: int = 255, compid: int = 190) -> Client:
        peer = Client(port, sysid, compid)
        opened.append(peer)
        return peer

    yield open_client
    for peer in opened:
        peer.close()


@pytest.fixture
def flight() -> Iterator[Callable[..., tuple[Px4Emulator, Gateway]]]:
    """Factory: flight(emulator={...}, start=True, **gateway changes) -> (emulator, gateway) on one UDP link.

    The emulator sends first (``udpout``), as PX4 SITL does to an offboard API; the gateway listens (``udpin``).
    With ``start`` the gateway has finished its start-up (OFFBOARD, armed, at the mission altitude).
    """
    made: list[tuple[Px4Emulator, Gateway]] = []

    def fly(
        emulator: dict[str, Any] | None = None, start: bool = True, on_telemetry: Any = None, **changes: Any
    ) -> tuple[Px4Emulator, Gateway]:
        port = free_udp_port()
        vehicle_config = EmulatorConfig(mavlink_url=f"udpout:127.0.0.1:{port}", **{**FAST_EMULATOR, **(emulator or {})})
        gateway_config = GatewayConfig(mavlink_url=f"udpin:127.0.0.1:{port}", **{**FAST_GATEWAY, **changes})
        pair = (Px4Emulator(vehicle_config), Gateway(gateway_config, on_telemetry=on_telemetry))
        made.append(pair)
        pair[0].start()
        if start:
            pair[1].start()
        return pair

    yield fly
    for emulator, gateway in made:
        gateway.stop()
        emulator.stop()


@pytest.fixture
def lone_gateway() -> Iterator[Callable[..., Gateway]]:
    """Factory: lone_gateway(url, **changes) -> a gateway on that pymavlink URL, not started."""
    made: list[Gateway] = []

    def make(url: str, **changes: Any) -> Gateway:
        gateway = Gateway(GatewayConfig(mavlink_url=url, **{**FAST_GATEWAY, **changes}))
        made.append(gateway)
        return gateway

    yield make
    for gateway in made:
        gateway.stop()


class ScriptedAutopilot:
    """A minimal MAVLink peer that claims to be an autopilot and answers every command with one result."""

    def __init__(
        self,
        port: int,
        autopilot: int = MAV.MAV_AUTOPILOT_PX4,
        result: int = MAV.MAV_RESULT_DENIED,
        position: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.autopilot, self.result, self.position = autopilot, result, position
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.conn.mav.heartbeat_send(MAV.MAV_TYPE_QUADROTOR, self.autopilot, 1, 0, MAV.MAV_STATE_STANDBY)
            self.conn.mav.local_position_ned_send(0, *self.position, 0.0, 0.0, 0.0)
            msg = self.conn.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.05)
            if msg is not None:
                self.conn.mav.command_ack_send(msg.command, self.result)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.conn.close()


@pytest.fixture
def scripted_autopilot() -> Iterator[Callable[..., ScriptedAutopilot]]:
    made: list[ScriptedAutopilot] = []

    def make(port: int, **kwargs: Any) -> ScriptedAutopilot:
        peer = ScriptedAutopilot(port, **kwargs)
        made.append(peer)
        return peer

    yield make
    for peer in made:
        peer.stop()
