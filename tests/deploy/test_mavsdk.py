"""MAVSDK, the SDK most PX4 users fly with, against `swarm px4-emulator`: its canonical offboard flow (one position
setpoint, then offboard started at once), a move, offboard stopped, land, disarm.

Needs the ``mavsdk`` package (the native binding, v4, which ships libmavsdk in its wheel); skipped without it.
"""

from __future__ import annotations

import asyncio
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("mavsdk", reason="MAVSDK's Python binding (pip install mavsdk) is not installed")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, PositionNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

from tests.deploy.conftest import WAIT_S, free_udp_port  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
ALTITUDE = 5.0


@pytest.fixture
def emulator_process() -> Iterator:
    """Factory: emulator_process(*flags) -> the UDP port of a `swarm px4-emulator` process sending to it."""
    started: list[subprocess.Popen] = []

    def start(*flags: str) -> int:
        port = free_udp_port()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
        command = [sys.executable, "-m", "swarm.cli", "px4-emulator", "--mavlink", f"udpout:127.0.0.1:{port}"]
        process = subprocess.Popen(
            [*command, "--speed", "20", "--climb", "10", "--land-speed", "5", *flags],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )
        started.append(process)
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(line) for line in process.stdout], daemon=True).start()
        assert lines.get(timeout=WAIT_S).startswith("ready: px4-emulator")
        return port

    yield start
    for process in started:
        process.terminate()
        try:
            process.wait(timeout=WAIT_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        process.stdout.close()


async def _until(read, condition, what: str):
    """Poll MAVSDK's telemetry ``read()`` until ``condition`` holds; the value then."""
    deadline = time.monotonic() + WAIT_S
    while True:
        value = await read()
        if condition(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what} (last: {value})")
        await asyncio.sleep(0.05)


async def _fly(port: int) -> dict:
    seen: dict = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=WAIT_S)
        assert system is not None, "MAVSDK found no autopilot"
        action, offboard, telemetry = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        await action.arm()
        seen["armed"] = await _until(telemetry.armed, bool, "armed")
        # The canonical flow: one setpoint, then start at once (no pre-stream; MAVSDK then resends it at 20 Hz).
        await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -ALTITUDE, 0.0))
        try:
            await offboard.start()
        except OffboardError as exc:
            seen["start_error"] = str(exc)
            await action.disarm()
            return seen
        seen["mode"] = await _until(
            telemetry.flight_mode, lambda mode: FlightMode(mode) == FlightMode.OFFBOARD, "OFFBOARD"
        )
        await offboard.set_position_ned(PositionNedYaw(10.0, 0.0, -ALTITUDE, 0.0))

        def at_goal(pv) -> bool:
            p = pv.position
            return abs(p.north_m - 10.0) < 0.3 and abs(p.east_m) < 0.3 and abs(p.down_m + ALTITUDE) < 0.3

        seen["moved_to"] = (await _until(telemetry.position_velocity_ned, at_goal, "the move")).position.north_m
        await offboard.stop()
        await action.land()
        await _until(telemetry.armed, lambda armed: not armed, "the disarm after landing")
        seen["landed_down_m"] = (await telemetry.position_velocity_ned()).position.down_m
    return seen


def test_mavsdk_flies_the_emulator_with_its_canonical_offboard_flow(emulator_process):
    seen = asyncio.run(_fly(emulator_process()))
    assert "start_error" not in seen, seen
    assert seen["armed"] is True
    assert FlightMode(seen["mode"]) == FlightMode.OFFBOARD
    assert seen["moved_to"] == pytest.approx(10.0, abs=0.3)
    assert seen["landed_down_m"] == pytest.approx(0.0, abs=0.1)  # landed, then PX4's auto-disarm


def test_mavsdk_canonical_flow_is_refused_by_the_strict_legacy_rule(emulator_process):
    # With the "more than 1 s of setpoints" of older documentation, offboard.start() right after one setpoint fails.
    seen = asyncio.run(_fly(emulator_process("--offboard-warmup", "1.0")))
    assert "start_error" in seen, seen
