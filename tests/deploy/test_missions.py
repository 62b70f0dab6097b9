"""Whole missions with the emulated PX4: the city's geofence, flying back to the start between episodes, landing
when stopped, and OFFBOARD lost in flight."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from deploy.gateway import Gateway, GatewayConfig, retrace_route
from deploy.gateway_config import scenario_geofence, world_to_ned
from deploy.px4 import HOLD, LAND, OFFBOARD
from swarm.commands.deploy_cmd import _scenario_fields
from swarm.fabric.actions import ACTION_NAMES
from tests.deploy.conftest import MAV, WAIT_S, near, wait_for
from world.config import load_scenario

ACTION = {name: index for index, name in enumerate(ACTION_NAMES)}
ACCEPTED = MAV.MAV_RESULT_ACCEPTED
QUICK = {"speed_mps": 200.0, "climb_mps": 50.0}
"""An emulator that covers a whole city in a second or two."""
TOLERANCE = GatewayConfig().arrival_tolerance_m


def _arrived(emulator, gateway):
    target = gateway.telemetry().target_ned_m
    return near(emulator.snapshot().position_ned_m, target, 1e-3)


def _distance_to_path(point, path) -> float:
    """Distance from a point to a polyline (consecutive points of ``path``)."""
    p = np.asarray(point, dtype=float)
    best = math.inf
    for a, b in zip(path, path[1:], strict=False):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        d = b - a
        t = 0.0 if not d.any() else float(np.clip(np.dot(p - a, d) / np.dot(d, d), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(p - (a + t * d))))
    return best


# ----------------------------------------------------------------------------------------------- geofence


def test_scenario_geofence_is_the_city_in_the_uavs_own_frame():
    world = load_scenario("s1")
    x0, y0, _ = world.starts[0]  # (8, 40): 8 m from the west edge, 40 m from the south edge
    lo, hi = scenario_geofence(world.city_size_m, world.ceiling_m, (x0, y0), margin_m=0.7)
    assert lo == pytest.approx((0.7 - 40.0, 0.7 - 8.0, -(30.0 - 0.7)))
    assert hi == pytest.approx((200.0 - 0.7 - 40.0, 200.0 - 0.7 - 8.0, 0.0))
    fields = _scenario_fields("s1", 2)  # what `swarm gateway --scenario s1 --uav 2` (and the launcher) uses
    assert fields["geofence_min_ned_m"] == pytest.approx((0.7 - 180.0, 0.7 - 8.0, -29.3))
    assert fields["mission_altitude_m"] == world.starts[2][2]
    with pytest.raises(ValueError, match="not inside the city"):
        scenario_geofence((200.0, 200.0), 30.0, (250.0, 10.0))


@pytest.mark.parametrize("scenario", ["s1", "s2"])
def test_every_uav_can_fly_to_the_target_zone_without_clamping(flight, scenario):
    world = load_scenario(scenario)
    x_min, y_min, x_max, y_max = world.target_zone
    centre = ((x_min + x_max) / 2, (y_min + y_max) / 2)
    for uav, (x0, y0, z0) in enumerate(world.starts):
        emulator, gateway = flight(emulator=QUICK, uav=uav, **_scenario_fields(scenario, uav))
        # A scripted way there: east along the take-off row, then north or south to the zone's middle.
        script = ["front"] * math.ceil((centre[0] - x0) / 4.0)
        script += ["left" if centre[1] > y0 else "right"] * round(abs(centre[1] - y0) / 4.0)
        for step, name in enumerate(script):
            assert gateway.on_action(step, ACTION[name])
        wait_for(lambda e=emulator, g=gateway: _arrived(e, g), f"uav {uav} of {scenario} at the zone")
        telemetry = wait_for(lambda g=gateway: g.telemetry() if g.telemetry().offset_world_m else None, "telemetry")
        assert telemetry.counters["geofence_clamped"] == 0, f"uav {uav} of {scenario} was clamped before the zone"
        x, y = x0 + telemetry.offset_world_m[0], y0 + telemetry.offset_world_m[1]
        assert x_min <= x <= x_max and y_min <= y <= y_max, (uav, x, y)
        assert telemetry.offset_world_m[2] == pytest.approx(z0, abs=0.05)
        gateway.stop()
        emulator.stop()


def test_the_default_fence_stops_short_of_the_zone_and_the_citys_fence_at_its_edge(flight):
    world = load_scenario("s1")
    x0, y0, _ = world.starts[0]
    # Without the scenario: a box of 100 m around the start, so the UAV stays at x = 108 m, 64 m short of the zone.
    emulator, gateway = flight(emulator=QUICK)
    for step in range(45):
        gateway.on_action(step, ACTION["front"])
    assert gateway.telemetry().counters["geofence_clamped"] > 0
    assert x0 + gateway.telemetry().target_ned_m[1] == pytest.approx(108.0)
    gateway.stop()
    emulator.stop()
    # With it: backing out of the city stops 0.7 m (a UAV's radius) inside its west edge, climbing at the ceiling.
    emulator, gateway = flight(emulator=QUICK, **_scenario_fields("s1", 0))
    for step in range(5):
        gateway.on_action(step, ACTION["back"])
    for step in range(5, 25):
        gateway.on_action(step, ACTION["up"])
    target = gateway.telemetry().target_ned_m
    assert x0 + target[1] == pytest.approx(world.uav_radius_m)
    assert -target[2] == pytest.approx(world.ceiling_m - world.uav_radius_m)
    # Clamped: the last 4 backs (the first leaves 4 m of the 7.3 m), and the ups after 12 (10 + 12 x 1.6 = 29.2 m).
    assert gateway.telemetry().counters["geofence_clamped"] == 4 + 8


# ----------------------------------------------------------------------------------------------- episodes


def test_retrace_route_flies_each_leg_backwards_and_cuts_loops():
    a, b, c, d = (0.0, 0.0, -5.0), (0.0, 4.0, -5.0), (0.0, 8.0, -5.0), (4.0, 8.0, -5.0)
    assert retrace_route([a, b, c, d]) == [c, b, a]
    assert retrace_route([a, a, b, b]) == [a]  # hovers repeat a waypoint
    assert retrace_route([a, b, c, d, c, b]) == [a]  # back where it was at b: the loop b..b is cut
    assert retrace_route([a, b, a]) == []  # already at the start
    assert retrace_route([a]) == []


@pytest.mark.parametrize(
    "script",
    [["front", "front", "left", "up", "front"], ["front", "front", "left", "back", "right", "front", "front"]],
)
def test_return_to_start_retraces_the_flown_path_then_waits_for_the_next_episode(flight, script):
    emulator, gateway = flight(return_step_s=0.05)
    path = [gateway.telemetry().target_ned_m]
    for step, name in enumerate(script):
        assert gateway.on_action(step, ACTION[name])
        path.append(gateway.telemetry().target_ned_m)
        wait_for(lambda: _arrived(emulator, gateway), f"the vehicle to fly {name}")
    samples: list[tuple[float, float, float]] = []
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            samples.append(emulator.snapshot().position_ned_m)
            done.wait(0.005)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        assert gateway.return_to_start(0)
        assert gateway.telemetry().status == "returning"
        assert not gateway.on_action(99, ACTION["front"])  # no actions while it flies back
        telemetry = wait_for(lambda: gateway.telemetry() if gateway.telemetry().status == "returned" else None,
                             "the vehicle back at its start")
    finally:
        done.set()
        sampler.join(WAIT_S)
    assert telemetry.returned_episode == 0 and telemetry.counters["returns"] == 1
    assert near(emulator.snapshot().position_ned_m, path[0], TOLERANCE + 1e-6)
    # Every position on the way back lies on the path flown out: no short cut through what the path went around.
    assert len(samples) > 10
    assert max(_distance_to_path(p, path) for p in samples) < TOLERANCE + 0.05
    assert telemetry.counters["geofence_clamped"] == 0
    # Returned, it takes the next episode's actions from the start.
    assert gateway.on_action(0, ACTION["front"])
    assert gateway.telemetry().status == "flying"
    assert gateway.telemetry().target_ned_m == pytest.approx(np.add(path[0], world_to_ned((4.0, 0.0, 0.0))))
    assert gateway.return_to_start(1) and gateway.telemetry().status == "returning"


def test_a_uav_done_in_the_world_holds_without_landing_until_the_episode_ends(flight):
    emulator, gateway = flight(action_timeout_s=0.2, land_after_s=0.5)
    assert gateway.on_action(0, ACTION["front"])
    assert gateway.uav_done(0)
    # Longer than land_after_s without an action: a flying gateway would have landed by now (see
    # test_no_action_holds_then_lands); a done one holds for the other UAVs' sake.
    time.sleep(1.5)
    telemetry = gateway.telemetry()
    assert telemetry.status == "done" and telemetry.counters["landings_commanded"] == 0
    assert emulator.snapshot().armed and emulator.snapshot().mode == OFFBOARD
    assert not gateway.on_action(1, ACTION["front"])
    assert gateway.return_to_start(0)
    wait_for(lambda: gateway.telemetry().status == "returned", "the return")


def test_return_to_start_is_refused_unless_flying(flight):
    emulator, gateway = flight(start=False)
    assert not gateway.return_to_start(0)
    emulator.stop()


# ----------------------------------------------------------------------------------------------- stopping


def _run_in_thread(gateway: Gateway, stop: threading.Event, abort: threading.Event | None = None):
    result = {}
    thread = threading.Thread(target=lambda: result.update(final=gateway.run(stop, abort)), daemon=True)
    thread.start()
    wait_for(lambda: gateway.telemetry().status == "flying", "the gateway flying")
    return thread, result


def test_stopping_lands_and_waits_for_the_disarm(flight):
    emulator, gateway = flight(start=False)
    stop = threading.Event()
    thread, result = _run_in_thread(gateway, stop)
    assert gateway.on_action(0, ACTION["front"])
    stop.set()
    thread.join(WAIT_S)
    assert not thread.is_alive()
    assert result["final"].status == "landed" and not result["final"].armed
    state = emulator.snapshot()
    assert not state.armed and state.position_ned_m[2] == pytest.approx(0.0, abs=0.05)
    assert (MAV.MAV_CMD_NAV_LAND, ACCEPTED) in state.commands
    assert result["final"].counters["landings_commanded"] == 1


def test_abort_while_landing_stops_at_once(flight):
    emulator, gateway = flight(emulator={"land_mps": 0.3}, start=False)  # 5 m at 0.3 m/s: a long landing
    stop, abort = threading.Event(), threading.Event()
    thread, result = _run_in_thread(gateway, stop, abort)
    stop.set()
    wait_for(lambda: gateway.telemetry().status == "landing", "the landing")
    abort.set()
    thread.join(WAIT_S)
    assert not thread.is_alive()
    state = emulator.snapshot()
    assert result["final"].status == "stopped"
    assert state.armed and state.mode == LAND and state.position_ned_m[2] < -1.0  # still coming down on its own


# ----------------------------------------------------------------------------------------------- OFFBOARD lost


def test_offboard_lost_after_a_stalled_stream_is_asked_for_again(flight):
    seen = []
    emulator, gateway = flight(on_telemetry=seen.append)
    emulator.set_deaf(True)  # no setpoint reaches PX4: after COM_OF_LOSS_T it leaves OFFBOARD for Hold
    wait_for(lambda: emulator.snapshot().mode == HOLD, "the autopilot in Hold")
    wait_for(lambda: gateway.telemetry().offboard_lost, "the loss on the gateway's telemetry")
    emulator.set_deaf(False)
    wait_for(lambda: emulator.snapshot().mode == OFFBOARD, "OFFBOARD again")
    def recovered():
        telemetry = gateway.telemetry()
        return telemetry if not telemetry.offboard_lost and telemetry.mode == "OFFBOARD" else None

    telemetry = wait_for(recovered, "the gateway to report OFFBOARD again")
    assert telemetry.status == "flying" and telemetry.error is None
    assert telemetry.counters["offboard_requests"] >= 1
    # Every time the vehicle left OFFBOARD is reported once: the deaf spell's, and any later stall of the stream
    # a loaded machine can cause (both count on the vehicle too).
    vehicle_losses = emulator.snapshot().counters["offboard_losses"]
    assert vehicle_losses >= 1
    wait_for(lambda: gateway.telemetry().counters["offboard_losses"] >= vehicle_losses, "every loss reported")
    assert gateway.telemetry().counters["offboard_losses"] == emulator.snapshot().counters["offboard_losses"]
    assert any(t.offboard_lost and t.mode == "LOITER" for t in seen)
    # Flying as before: an action moves the vehicle.
    assert gateway.on_action(0, ACTION["front"])
    wait_for(lambda: _arrived(emulator, gateway), "the vehicle to fly front after the recovery")


def test_offboard_taken_away_is_asked_for_again(flight):
    emulator, gateway = flight()
    emulator.force_mode(HOLD)  # a pilot's switch or a failsafe
    wait_for(lambda: emulator.snapshot().mode == OFFBOARD, "OFFBOARD again")
    commands = emulator.snapshot().commands
    assert commands.count((MAV.MAV_CMD_DO_SET_MODE, ACCEPTED)) == 2  # the start-up's and the new request
    wait_for(lambda: not gateway.telemetry().offboard_lost, "the gateway back to normal")


@pytest.mark.parametrize(("setting", "status", "mode"), [("land", "landed", LAND), ("hold", "autopilot_hold", HOLD)])
def test_offboard_lost_holds_or_lands_as_configured(flight, setting, status, mode):
    emulator, gateway = flight(offboard_lost=setting)
    emulator.force_mode(HOLD)
    wait_for(lambda: gateway.telemetry().status == status, f"status {status}")
    state = emulator.snapshot()
    assert state.mode == mode
    assert gateway.telemetry().counters["offboard_losses"] == 1
    assert gateway.telemetry().counters["offboard_requests"] == 0
    assert not gateway.on_action(0, ACTION["front"])


def test_offboard_refused_again_and_again_ends_in_a_landing(flight):
    emulator, gateway = flight(offboard_retries=2, command_retries=0)
    emulator.reject_next_commands(2)  # both requests for OFFBOARD are refused
    emulator.force_mode(HOLD)
    wait_for(lambda: gateway.telemetry().status == "landed", "the landing")
    telemetry = gateway.telemetry()
    assert telemetry.counters["offboard_requests"] == 2 and telemetry.counters["landings_commanded"] == 1
    assert emulator.snapshot().commands[-1] == (MAV.MAV_CMD_NAV_LAND, ACCEPTED)


def test_gateway_config_checks_the_new_fields():
    with pytest.raises(ValueError, match="offboard_lost='panic' is unknown"):
        GatewayConfig(offboard_lost="panic")
    with pytest.raises(ValueError, match="return_step_s"):
        GatewayConfig(return_step_s=0.0)
