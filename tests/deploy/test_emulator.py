"""The PX4 emulator on its own, driven by raw pymavlink clients: what a ground station or gateway sees."""

from __future__ import annotations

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
