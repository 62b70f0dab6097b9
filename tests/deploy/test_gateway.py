"""The gateway flying the emulated PX4 over real UDP: start-up, actions, failsafes, retries, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deploy.gateway import Gateway, GatewayConfig, GatewayError, Telemetry
from deploy.px4 import HOLD, LAND, OFFBOARD
from swarm.fabric.actions import ACTION_NAMES
from tests.deploy.conftest import FAST_GATEWAY, MAV, free_udp_port, near, wait_for

ALTITUDE = FAST_GATEWAY["mission_altitude_m"]
ACCEPTED = MAV.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = MAV.MAV_RESULT_TEMPORARILY_REJECTED


def _arrived(emulator, target):
    """The vehicle's position once it is at ``target`` (the emulator ends a move exactly on it), else None."""
    position = emulator.snapshot().position_ned_m
    return position if near(position, target, 1e-3) else None


@pytest.mark.parametrize(("hold_yaw", "mask"), [(True, 2552), (False, 3576)])
def test_start_up_reaches_offboard_armed_at_the_mission_altitude(flight, hold_yaw, mask):
    received: list[Telemetry] = []
    emulator, gateway = flight(hold_yaw=hold_yaw, on_telemetry=received.append)
    state = emulator.snapshot()
    assert state.mode == OFFBOARD and state.armed
    assert near(state.position_ned_m, (0.0, 0.0, -ALTITUDE), 0.3)
    # Exactly two commands, in order: the mode switch (accepted only after the pre-stream), then arming.
    assert state.commands == ((MAV.MAV_CMD_DO_SET_MODE, ACCEPTED), (MAV.MAV_CMD_COMPONENT_ARM_DISARM, ACCEPTED))
    frame, type_mask, x, y, z = state.last_setpoint
    assert (frame, type_mask) == (MAV.MAV_FRAME_LOCAL_NED, mask)
    assert (x, y, z) == pytest.approx((0.0, 0.0, -ALTITUDE))
    heard = wait_for(lambda: emulator.snapshot().peers.get((255, 191)), "the gateway's heartbeat")
    assert heard == (MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID)
    telemetry = gateway.telemetry()
    assert (telemetry.status, telemetry.armed, telemetry.mode) == ("flying", True, "OFFBOARD")
    assert telemetry.offset_world_m == pytest.approx((0.0, 0.0, ALTITUDE), abs=0.3)
    wait_for(lambda: any(t.status == "flying" for t in received), "telemetry through the callback")
    assert received[0].uav == 0 and received[-1].to_dict()["counters"]["setpoints_sent"] > 0


def test_each_action_moves_the_vehicle_by_its_step_in_its_direction(flight):
    emulator, gateway = flight()
    # World x east, y north, z up; the emulator reports local NED (north, east, down).
    expected_ned = {
        "up": (0.0, 0.0, -1.6),
        "down": (0.0, 0.0, 1.6),
        "front": (0.0, 4.0, 0.0),
        "back": (0.0, -4.0, 0.0),
        "left": (4.0, 0.0, 0.0),
        "right": (-4.0, 0.0, 0.0),
        "hover": (0.0, 0.0, 0.0),
    }
    # start() returns within arrival_tolerance_m of the climb target: let the vehicle settle before measuring.
    before = wait_for(lambda: _arrived(emulator, gateway.telemetry().target_ned_m), "the vehicle at the climb target")
    for step, action in enumerate([2, 4, 0, 5, 3, 1, 6, 2, 2]):
        assert gateway.on_action(step, action)
        target = gateway.telemetry().target_ned_m
        after = wait_for(lambda t=target: _arrived(emulator, t), f"the vehicle to fly {ACTION_NAMES[action]}")
        moved = tuple(a - b for a, b in zip(after, before, strict=True))
        assert moved == pytest.approx(expected_ned[ACTION_NAMES[action]], abs=0.01), ACTION_NAMES[action]
        before = after
    # Two fronts net of everything else: 8 m east of the start, at the mission altitude.
    assert emulator.snapshot().position_ned_m == pytest.approx((0.0, 8.0, -ALTITUDE), abs=0.05)
    wait_for(lambda: near(gateway.telemetry().offset_world_m, (8.0, 0.0, ALTITUDE)), "telemetry in world axes")
    telemetry = gateway.telemetry()
    assert telemetry.last_step == 8 and telemetry.counters["actions_applied"] == 9
    assert emulator.snapshot().mode == OFFBOARD


def test_no_action_holds_then_lands(flight):
    emulator, gateway = flight(action_timeout_s=0.3, land_after_s=1.0)
    assert gateway.on_action(0, 2)  # front
    wait_for(lambda: gateway.telemetry().status == "hold", "hold")
    state = emulator.snapshot()
    assert state.mode == OFFBOARD and state.armed  # holding is the gateway streaming its last target
    assert state.last_setpoint[2:] == pytest.approx((0.0, 4.0, -ALTITUDE))
    assert wait_for(lambda: gateway.wait_until_done(timeout=0.1) == "landed", "landing")
    state = emulator.snapshot()
    assert state.mode == LAND and not state.armed
    assert state.position_ned_m == pytest.approx((0.0, 4.0, 0.0), abs=0.05)
    assert state.commands[-1] == (MAV.MAV_CMD_NAV_LAND, ACCEPTED)
    counters = gateway.telemetry().counters
    assert (counters["holds"], counters["landings_commanded"]) == (1, 1)
    assert not gateway.on_action(1, 0)
    assert gateway.telemetry().counters["actions_not_flying"] == 1


def test_an_action_after_hold_resumes_following(flight):
    emulator, gateway = flight(action_timeout_s=0.3, land_after_s=10.0)
    wait_for(lambda: gateway.telemetry().status == "hold", "hold")
    assert gateway.on_action(0, 4)  # left: north
    assert gateway.telemetry().status == "flying"
    wait_for(lambda: near(emulator.snapshot().position_ned_m, (4.0, 0.0, -ALTITUDE)), "the vehicle to fly left")


def test_temporarily_rejected_commands_are_retried(flight):
    emulator, gateway = flight(emulator={"reject_commands": 2})
    state = emulator.snapshot()
    assert state.commands == (
        (MAV.MAV_CMD_DO_SET_MODE, TEMPORARILY_REJECTED),
        (MAV.MAV_CMD_DO_SET_MODE, TEMPORARILY_REJECTED),
        (MAV.MAV_CMD_DO_SET_MODE, ACCEPTED),
        (MAV.MAV_CMD_COMPONENT_ARM_DISARM, ACCEPTED),
    )
    assert state.mode == OFFBOARD and state.armed
    assert gateway.telemetry().counters["command_retries"] == 2


def test_rejections_beyond_the_retries_fail_with_a_clear_message(flight):
    emulator, gateway = flight(emulator={"reject_commands": 5}, start=False, command_retries=1)
    with pytest.raises(
        GatewayError, match="DO_SET_MODE OFFBOARD failed after 2 tries: MAV_RESULT_TEMPORARILY_REJECTED"
    ):
        gateway.start()
    assert gateway.telemetry().status == "failed"
    assert not emulator.snapshot().armed


def test_offboard_is_refused_when_the_prestream_is_too_short(flight):
    emulator, gateway = flight(emulator={"offboard_warmup_s": 1.0}, start=False, prestream_s=0.2, command_retries=0)
    with pytest.raises(GatewayError, match="OFFBOARD.*TEMPORARILY_REJECTED"):
        gateway.start()
    state = emulator.snapshot()
    assert state.mode == HOLD and not state.armed
    assert state.commands == ((MAV.MAV_CMD_DO_SET_MODE, TEMPORARILY_REJECTED),)
    assert state.counters["setpoints_accepted"] > 0


def test_a_denied_command_fails_at_once_naming_its_result(scripted_autopilot, lone_gateway):
    port = free_udp_port()
    gateway = lone_gateway(f"udpin:127.0.0.1:{port}")
    scripted_autopilot(port, result=MAV.MAV_RESULT_DENIED)
    with pytest.raises(GatewayError, match="DO_SET_MODE OFFBOARD refused by the autopilot: MAV_RESULT_DENIED"):
        gateway.start()
    assert gateway.telemetry().counters["command_retries"] == 0


def test_an_autopilot_that_is_not_px4_is_refused(scripted_autopilot, lone_gateway):
    port = free_udp_port()
    gateway = lone_gateway(f"udpin:127.0.0.1:{port}")
    scripted_autopilot(port, autopilot=MAV.MAV_AUTOPILOT_ARDUPILOTMEGA)
    with pytest.raises(GatewayError, match="MAV_AUTOPILOT_ARDUPILOTMEGA, not PX4"):
        gateway.start()


def test_an_autopilot_without_a_position_estimate_is_a_clear_error(scripted_autopilot, lone_gateway):
    port = free_udp_port()
    gateway = lone_gateway(f"udpin:127.0.0.1:{port}", connect_timeout_s=0.3)
    scripted_autopilot(port, position=(math.nan, math.nan, math.nan))
    with pytest.raises(GatewayError, match="LOCAL_POSITION_NED without a valid estimate .* within 0.3 s") as error:
        gateway.start()
    assert gateway.telemetry().counters["positions_invalid"] > 0
    assert "SIH: SYS_AUTOSTART 1100" in str(error.value)


def test_no_local_position_at_all_says_what_to_enable(vehicle, lone_gateway):
    # A PX4 without an estimate (classic HITL with no sensor simulator) sends heartbeats but no LOCAL_POSITION_NED.
    emulator, port = vehicle(listen=False, local_position=False, heartbeat_hz=20.0)
    gateway = lone_gateway(f"udpin:127.0.0.1:{port}", connect_timeout_s=1.0)
    with pytest.raises(GatewayError, match="no LOCAL_POSITION_NED from the autopilot within 1 s") as error:
        gateway.start()
    message = str(error.value)
    assert "simulation in hardware (SIH: SYS_AUTOSTART 1100" in message and "HIL_SENSOR" in message
    assert emulator.snapshot().commands == ()  # it never asked for OFFBOARD without a position


def test_no_autopilot_is_a_clear_error(lone_gateway):
    port = free_udp_port()
    gateway = lone_gateway(f"udpin:127.0.0.1:{port}", connect_timeout_s=0.3)
    with pytest.raises(GatewayError, match=f"no autopilot HEARTBEAT on udpin:127.0.0.1:{port} within 0.3 s"):
        gateway.start()
    assert gateway.telemetry().status == "failed"


def test_a_silent_autopilot_is_reported_and_the_gateway_stops_sending(flight):
    emulator, gateway = flight()
    emulator.set_silent(True)
    assert gateway.wait_until_done(timeout=5.0) == "link_lost"
    telemetry = gateway.telemetry()
    assert "autopilot HEARTBEAT lost" in telemetry.error
    assert telemetry.counters["link_losses"] == 1
    # The vehicle leaves OFFBOARD only when setpoints stop for COM_OF_LOSS_T: the gateway went quiet.
    wait_for(lambda: emulator.snapshot().mode == HOLD, "the vehicle to hold after the setpoints stopped")
    assert not gateway.on_action(0, 2)


def test_bad_actions_are_dropped_and_counted(flight):
    emulator, gateway = flight()
    target = gateway.telemetry().target_ned_m
    bad = [(0, 7), (0, -1), (0, "2"), (0, 2.0), (0, True), (0, None), (-1, 2), ("1", 2), (0.5, 2)]
    assert [gateway.on_action(step, action) for step, action in bad] == [False] * len(bad)
    telemetry = gateway.telemetry()
    assert telemetry.counters["actions_bad"] == len(bad)
    assert telemetry.target_ned_m == target and telemetry.counters["actions_applied"] == 0
    assert gateway.on_action(np.int64(3), np.int64(0))  # numpy integers are integers
    assert gateway.telemetry().target_ned_m == pytest.approx((0.0, 0.0, -ALTITUDE - 1.6))


def test_actions_before_the_start_up_is_over_are_not_flown():
    gateway = Gateway(GatewayConfig(**FAST_GATEWAY))
    assert not gateway.on_action(0, 2)
    assert gateway.telemetry().counters["actions_not_flying"] == 1


def test_targets_outside_the_geofence_are_clamped_never_sent(flight):
    emulator, gateway = flight(geofence_min_ned_m=(-10.0, -10.0, -6.0), geofence_max_ned_m=(6.0, 10.0, 0.0))
    assert gateway.on_action(0, 4) and gateway.on_action(1, 4)  # left twice: 8 m north asked, 6 m allowed
    assert gateway.on_action(2, 0)  # up: 6.6 m asked, 6 m allowed
    assert gateway.telemetry().target_ned_m == pytest.approx((6.0, 0.0, -6.0))
    assert gateway.telemetry().counters["geofence_clamped"] == 2
    wait_for(lambda: near(emulator.snapshot().position_ned_m, (6.0, 0.0, -6.0)), "the vehicle at the fence")
    assert emulator.snapshot().last_setpoint[2:] == pytest.approx((6.0, 0.0, -6.0))


def test_a_failing_telemetry_callback_is_counted_and_flying_goes_on(flight):
    def broken(telemetry: Telemetry) -> None:
        raise RuntimeError("publisher down")

    emulator, gateway = flight(on_telemetry=broken)
    wait_for(lambda: gateway.telemetry().counters["telemetry_callback_errors"] >= 3, "callback errors")
    assert gateway.on_action(0, 2)
    wait_for(lambda: near(emulator.snapshot().position_ned_m, (0.0, 4.0, -ALTITUDE)), "the vehicle to fly front")


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"sysid": 1, "compid": 1}, "the autopilot's"),
        ({"sysid": 0}, "sysid"),
        ({"setpoint_hz": 2.0}, "setpoint_hz"),
        ({"land_after_s": 1.0, "action_timeout_s": 2.0}, "land_after_s"),
        ({"mission_altitude_m": 50.0}, "mission_altitude_m"),
        ({"geofence_min_ned_m": (1.0, -1.0, -1.0)}, "geofence"),
        ({"geofence_max_ned_m": (1.0, 1.0)}, "geofence_max_ned_m"),
        ({"command_retries": -1}, "command_retries"),
        ({"prestream_s": math.nan}, "prestream_s"),
        ({"hold_yaw": 1}, "hold_yaw"),
        ({"mavlink_url": ""}, "mavlink_url"),
    ],
)
def test_gateway_config_is_validated(changes, field):
    with pytest.raises(ValueError, match=field):
        GatewayConfig(**changes)


def test_gateway_config_from_toml(tmp_path):
    path = tmp_path / "gateway.toml"
    path.write_text('uav = 2\nmavlink_url = "udpin:0.0.0.0:14541"\ngeofence_max_ned_m = [50.0, 50.0, 0.0]\n')
    config = GatewayConfig.from_toml(path, mission_altitude_m=12.0)
    assert (config.uav, config.mavlink_url, config.mission_altitude_m) == (2, "udpin:0.0.0.0:14541", 12.0)
    assert config.geofence_max_ned_m == (50.0, 50.0, 0.0)
    path.write_text("altitude = 3\n")
    with pytest.raises(ValueError, match="unknown GatewayConfig field"):
        GatewayConfig.from_toml(path)
