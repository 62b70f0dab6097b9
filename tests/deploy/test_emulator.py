"""The PX4 emulator on its own, driven by raw pymavlink clients: what a ground station or gateway sees."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil

from deploy.px4 import HOLD, LAND, OFFBOARD
from deploy.px4_emulator import EmulatorConfig
from tests.deploy.conftest import FAST_EMULATOR, MAV, near, wait_for

AUTO_FLAGS = MAV.MAV_MODE_FLAG_AUTO_ENABLED | MAV.MAV_MODE_FLAG_STABILIZE_ENABLED | MAV.MAV_MODE_FLAG_GUIDED_ENABLED
TEMPORARILY_REJECTED = MAV.MAV_RESULT_TEMPORARILY_REJECTED
ACCEPTED = MAV.MAV_RESULT_ACCEPTED
POSITION_ONLY = 3576
NOTHING_USED = 3583  # every IGNORE bit set: what PX4 logs as invalid
ACCELERATION_ONLY = 3135
FORCE = MAV.POSITION_TARGET_TYPEMASK_FORCE_SET


def test_heartbeat_and_position_stream_look_like_px4(vehicle, client):
    _, port = vehicle()
    gcs = client(port)
    beat = gcs.recv("HEARTBEAT")
    assert (beat.get_srcSystem(), beat.get_srcComponent()) == (1, 1)
    assert (beat.type, beat.autopilot) == (MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4)
    assert beat.base_mode == MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | AUTO_FLAGS  # disarmed
    assert beat.custom_mode == HOLD.custom_mode
    assert beat.system_status == MAV.MAV_STATE_STANDBY
    # pymavlink's own bookkeeping reads it as a PX4 vehicle in Hold.
    assert gcs.conn.target_system == 1
    assert gcs.conn.sysid_state[1].flightmode == "LOITER"
    assert gcs.conn.sysid_state[1].mav_autopilot == MAV.MAV_AUTOPILOT_PX4
    stamps = [gcs.recv("LOCAL_POSITION_NED").time_boot_ms for _ in range(31)]
    assert (stamps[-1] - stamps[0]) / 30 <= 1000 / 30, "LOCAL_POSITION_NED comes slower than 30 Hz"


def test_offboard_is_accepted_once_a_setpoint_is_recent_as_px4_commander_does(vehicle, client):
    # offboardCheck.cpp: an offboard setpoint newer than COM_OF_LOSS_T (1 s) and a valid local position suffice.
    emulator, port = vehicle()
    gcs = client(port)
    assert gcs.set_mode(OFFBOARD.main) == TEMPORARILY_REJECTED  # no setpoint yet
    gcs.setpoint((0.0, 0.0, -2.0))
    assert gcs.set_mode(OFFBOARD.main) == ACCEPTED  # one setpoint, then the switch at once (MAVSDK's flow)
    assert emulator.snapshot().mode == OFFBOARD


def test_offboard_is_refused_once_the_last_setpoint_is_older_than_com_of_loss_t(vehicle, client):
    _, port = vehicle(offboard_loss_s=0.3)
    gcs = client(port)
    gcs.setpoint()
    gcs.stream(0.5, hz=1.0)  # reads for 0.5 s after one setpoint: it is now 0.5 s old
    assert gcs.set_mode(OFFBOARD.main) == TEMPORARILY_REJECTED


def test_offboard_needs_a_local_position(vehicle, client):
    _, port = vehicle(local_position=False)
    gcs = client(port)
    gcs.stream(0.3, hz=10)
    assert gcs.set_mode(OFFBOARD.main) == TEMPORARILY_REJECTED


def test_strict_legacy_rule_needs_more_than_a_second_of_setpoints_above_2_hz(vehicle, client):
    emulator, port = vehicle(offboard_warmup_s=1.0)  # older documentation: 1 s of stream at more than 2 Hz
    gcs = client(port)
    assert gcs.set_mode(OFFBOARD.main) == TEMPORARILY_REJECTED
    gcs.stream(0.5, hz=10)
    assert gcs.set_mode(OFFBOARD.main) == TEMPORARILY_REJECTED, "accepted after only 0.5 s of setpoints"
    gcs.stream(0.7, hz=10)
    assert gcs.set_mode(OFFBOARD.main) == ACCEPTED
    assert gcs.recv("HEARTBEAT", lambda m: m.custom_mode == OFFBOARD.custom_mode)
    assert emulator.snapshot().mode_name == "OFFBOARD"


def test_a_slow_stream_does_not_open_offboard(vehicle, client):
    _, port = vehicle(offboard_warmup_s=0.3)
    gcs = client(port)
    gcs.stream(1.2, hz=1.5)  # 1.5 Hz: each gap is longer than 0.5 s
    assert gcs.set_mode(OFFBOARD.main) == TEMPORARILY_REJECTED


@pytest.mark.parametrize(
    ("frame", "mask", "counter"),
    [
        (MAV.MAV_FRAME_BODY_OFFSET_NED, POSITION_ONLY, "setpoints_unsupported_frame"),
        (MAV.MAV_FRAME_LOCAL_OFFSET_NED, POSITION_ONLY, "setpoints_unsupported_frame"),
        (MAV.MAV_FRAME_BODY_NED, POSITION_ONLY, "setpoints_invalid"),  # PX4 drops a BODY_NED position
        (MAV.MAV_FRAME_LOCAL_NED, NOTHING_USED, "setpoints_invalid"),
        (MAV.MAV_FRAME_LOCAL_NED, ACCELERATION_ONLY | FORCE, "setpoints_force_rejected"),
    ],
)
def test_setpoints_px4_drops_are_dropped_counted_and_keep_offboard_closed(vehicle, client, frame, mask, counter):
    emulator, port = vehicle(offboard_warmup_s=0.3)
    gcs = client(port)
    gcs.stream(0.6, hz=20, frame=frame, mask=mask)
    assert gcs.set_mode(OFFBOARD.main) == TEMPORARILY_REJECTED
    counters = emulator.snapshot().counters
    assert counters[counter] >= 5
    assert counters["setpoints_accepted"] == 0


def test_body_ned_velocity_and_wrong_targets(vehicle, client):
    emulator, port = vehicle(offboard_warmup_s=0.3)
    gcs = client(port)
    gcs.stream(0.3, hz=20, target=(7, 1))
    assert emulator.snapshot().counters["setpoints_other_target"] >= 5
    velocity_only = 0b110111000111  # ignore position, acceleration, yaw rate; use velocity and yaw
    gcs.stream(0.6, hz=20, frame=MAV.MAV_FRAME_BODY_NED, mask=velocity_only, target=(0, 0))
    assert gcs.set_mode(OFFBOARD.main) == ACCEPTED
    assert emulator.snapshot().last_setpoint[:2] == (MAV.MAV_FRAME_BODY_NED, velocity_only)


def test_commands_are_checked_and_answered_as_px4_does(vehicle, client):
    emulator, port = vehicle()
    gcs = client(port)
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(7, 1)) == MAV.MAV_RESULT_FAILED
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 5)) == MAV.MAV_RESULT_FAILED
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 2) == MAV.MAV_RESULT_UNSUPPORTED
    assert gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == MAV.MAV_RESULT_UNSUPPORTED
    assert gcs.set_mode(mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL) == TEMPORARILY_REJECTED  # no manual control
    assert gcs.set_mode(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, 0) == TEMPORARILY_REJECTED  # mission: none
    assert gcs.set_mode(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, 99) == TEMPORARILY_REJECTED  # unknown auto mode
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 0)) == ACCEPTED
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED  # on the ground
    assert gcs.set_mode(LAND.main, LAND.sub) == ACCEPTED
    assert emulator.snapshot().counters["commands_wrong_target"] == 2


def test_commands_from_its_own_ids_are_ignored(vehicle, client):
    emulator, port = vehicle()
    impostor = client(port, sysid=1, compid=1)
    gcs = client(port)
    impostor.conn.mav.command_long_send(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    wait_for(lambda: emulator.snapshot().counters["commands_own_id_ignored"] == 1, "the impostor's command")
    assert not emulator.snapshot().armed
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    # Both clients hear everything the vehicle sends: the only ARM ack is the ground station's.
    assert [ack for ack in gcs.acks if ack[0] == MAV.MAV_CMD_COMPONENT_ARM_DISARM] == [
        (MAV.MAV_CMD_COMPONENT_ARM_DISARM, ACCEPTED)
    ]
    assert emulator.snapshot().commands == ((MAV.MAV_CMD_COMPONENT_ARM_DISARM, ACCEPTED),)


def test_rejects_the_next_commands_on_request(vehicle, client):
    emulator, port = vehicle()
    gcs = client(port)
    emulator.reject_next_commands(2)
    results = [gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) for _ in range(3)]
    assert results == [TEMPORARILY_REJECTED, TEMPORARILY_REJECTED, ACCEPTED]
    assert emulator.snapshot().counters["commands_rejected_on_request"] == 2


def test_flies_offboard_then_holds_when_setpoints_stop_then_lands_and_disarms(vehicle, client):
    emulator, port = vehicle(**FAST_EMULATOR)
    gcs = client(port)
    gcs.stream(0.5, hz=20)
    assert gcs.set_mode(OFFBOARD.main) == ACCEPTED
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    goal = (3.0, -2.0, -5.0)
    while not near(emulator.snapshot().position_ned_m, goal):
        gcs.stream(0.1, hz=20, position=goal)
    armed = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | AUTO_FLAGS | MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert gcs.recv("HEARTBEAT", lambda m: m.base_mode == armed).system_status == MAV.MAV_STATE_ACTIVE
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0) == TEMPORARILY_REJECTED  # in the air
    # No more setpoints: after COM_OF_LOSS_T the vehicle leaves OFFBOARD for Hold, where it is.
    gcs.recv("HEARTBEAT", lambda m: m.custom_mode == HOLD.custom_mode)
    state = emulator.snapshot()
    assert state.counters["offboard_losses"] == 1 and state.armed
    assert near(state.position_ned_m, goal)
    assert gcs.command(MAV.MAV_CMD_NAV_LAND) == ACCEPTED
    landed = gcs.recv("HEARTBEAT", lambda m: not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
    assert landed.custom_mode == LAND.custom_mode
    position = gcs.recv("LOCAL_POSITION_NED")
    assert near((position.x, position.y, position.z), (3.0, -2.0, 0.0))
    assert emulator.snapshot().counters["auto_disarms"] == 1


def test_emulator_config_is_validated():
    with pytest.raises(ValueError, match="position_hz"):
        EmulatorConfig(position_hz=20.0)
    with pytest.raises(ValueError, match="start_ned_m"):
        EmulatorConfig(start_ned_m=(0.0, 0.0))
    with pytest.raises(ValueError, match="speed_mps"):
        EmulatorConfig(speed_mps=0.0)


def _collect(gcs, kinds: set[str], positions: int) -> tuple[dict[str, list], float]:
    """Messages of ``kinds`` heard until ``positions`` LOCAL_POSITION_NED came, and the seconds their stamps span."""
    heard: dict[str, list] = {kind: [] for kind in kinds}
    stamps = []
    while len(stamps) < positions:
        msg = gcs.conn.recv_match(blocking=True, timeout=5.0)
        assert msg is not None, "the vehicle fell silent"
        if msg.get_type() == "LOCAL_POSITION_NED":
            stamps.append(msg.time_boot_ms)
        elif msg.get_type() in heard:
            heard[msg.get_type()].append(msg)
    return heard, (stamps[-1] - stamps[0]) / 1000.0


def test_streams_what_px4_sends_on_an_onboard_link_at_its_rates(vehicle, client):
    # mavlink_main.cpp, streams_mode_onboard: LOCAL_POSITION_NED 30 Hz, EXTENDED_SYS_STATE 5 Hz, SYS_STATUS 5 Hz,
    # HOME_POSITION 0.5 Hz; HEARTBEAT 1 Hz. Rates are counted against the vehicle's own position stamps.
    _, port = vehicle(start_ned_m=(2.0, -3.0, 0.0))
    gcs = client(port)
    gcs.recv("HEARTBEAT")
    kinds = {"EXTENDED_SYS_STATE", "SYS_STATUS", "HOME_POSITION", "HEARTBEAT"}
    heard, span = _collect(gcs, kinds, positions=91)  # 3 s of positions at 30 Hz
    assert 2.5 <= span <= 3.5, f"LOCAL_POSITION_NED is not at 30 Hz: 90 periods took {span:.2f} s"
    for kind, hz in (("EXTENDED_SYS_STATE", 5.0), ("SYS_STATUS", 5.0), ("HEARTBEAT", 1.0)):
        assert 0.6 * hz * span <= len(heard[kind]) <= 1.4 * hz * span + 1, (kind, len(heard[kind]), span)
    assert 1 <= len(heard["HOME_POSITION"]) <= 3
    state = heard["EXTENDED_SYS_STATE"][-1]
    assert (state.vtol_state, state.landed_state) == (MAV.MAV_VTOL_STATE_UNDEFINED, MAV.MAV_LANDED_STATE_ON_GROUND)
    home = heard["HOME_POSITION"][-1]
    assert (home.x, home.y, home.z) == (2.0, -3.0, 0.0)
    # The local origin is PX4 SITL's default home; 2 m north and 3 m west of it, on the same altitude.
    assert home.latitude == round((47.397742 + math.degrees(2.0 / 6_371_000.0)) * 1e7)
    assert home.longitude < round(8.545594e7) and home.altitude == 488_000
    status = heard["SYS_STATUS"][-1]
    sensors = status.onboard_control_sensors_present
    assert sensors & MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO and sensors & MAV.MAV_SYS_STATUS_SENSOR_GPS
    assert status.onboard_control_sensors_health == sensors == status.onboard_control_sensors_enabled
    assert (status.voltage_battery, status.current_battery, status.battery_remaining) == (0xFFFF, -1, -1)


def test_without_a_position_estimate_no_home_and_sys_status_says_so(vehicle, client):
    _, port = vehicle(local_position=False, home_position_hz=20.0, sys_status_hz=20.0)
    gcs = client(port)
    status = gcs.recv("SYS_STATUS")
    assert not status.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_SENSOR_GPS
    assert status.onboard_control_sensors_present & MAV.MAV_SYS_STATUS_SENSOR_GPS
    with pytest.raises(pytest.fail.Exception):
        gcs.recv("HOME_POSITION", timeout=0.5)  # 20 Hz would have sent ten


def test_landed_state_and_home_follow_the_flight(vehicle, client):
    emulator, port = vehicle(**FAST_EMULATOR, extended_sys_state_hz=50.0, home_position_hz=20.0)
    gcs = client(port)
    gcs.stream(0.4, hz=20, position=(5.0, 5.0, 0.0))
    assert gcs.set_mode(OFFBOARD.main) == ACCEPTED
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    goal = (5.0, 5.0, -4.0)
    while not near(emulator.snapshot().position_ned_m, goal):
        gcs.stream(0.1, hz=20, position=goal)
    assert gcs.recv("EXTENDED_SYS_STATE").landed_state == MAV.MAV_LANDED_STATE_IN_AIR
    assert gcs.command(MAV.MAV_CMD_NAV_LAND) == ACCEPTED
    assert gcs.recv("EXTENDED_SYS_STATE", lambda m: m.landed_state != MAV.MAV_LANDED_STATE_IN_AIR).landed_state == (
        MAV.MAV_LANDED_STATE_LANDING
    )
    gcs.recv("EXTENDED_SYS_STATE", lambda m: m.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND)
    wait_for(lambda: not emulator.snapshot().armed, "the disarm after landing")
    # Armed again where it landed: PX4 moves home there.
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    home = gcs.recv("HOME_POSITION", lambda m: (m.x, m.y) != (0.0, 0.0))
    assert near((home.x, home.y, home.z), (5.0, 5.0, 0.0)) and emulator.snapshot().home_ned_m == (5.0, 5.0, 0.0)


def test_armed_on_the_ground_without_a_take_off_it_disarms_after_com_disarm_prflt(vehicle, client):
    emulator, port = vehicle(disarm_preflight_s=0.3, heartbeat_hz=20.0)
    gcs = client(port)
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    gcs.recv("HEARTBEAT", lambda m: m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
    gcs.recv("HEARTBEAT", lambda m: not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
    state = emulator.snapshot()
    assert state.counters["auto_disarms"] == 1 and state.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND


@pytest.mark.parametrize("flown", [False, True])
def test_zero_turns_auto_disarm_off_as_in_px4(vehicle, client, flown):
    # Commander::handleAutoDisarm only acts on COM_DISARM_LAND / COM_DISARM_PRFLT greater than 0.
    emulator, port = vehicle(**{**FAST_EMULATOR, "disarm_land_s": 0.0}, disarm_preflight_s=0.0)
    gcs = client(port)
    if flown:
        gcs.stream(0.5, hz=20)  # past the 0.3 s warm-up with a margin: the mode change follows the last setpoint
        assert gcs.set_mode(OFFBOARD.main) == ACCEPTED
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    if flown:
        while emulator.snapshot().position_ned_m[2] > -2.0:
            gcs.stream(0.1, hz=20, position=(0.0, 0.0, -2.0))
        assert gcs.command(MAV.MAV_CMD_NAV_LAND) == ACCEPTED
        gcs.recv("EXTENDED_SYS_STATE", lambda m: m.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND)
    gcs.stream(0.5, hz=1.0)  # listens for half a second: no disarm comes
    state = emulator.snapshot()
    assert state.armed and state.counters["auto_disarms"] == 0
