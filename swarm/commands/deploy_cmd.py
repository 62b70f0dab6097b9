"""`swarm gateway` and `swarm px4-emulator`: one UAV flown by PX4 over MAVLink, and a PX4 stand-in for tests."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from swarm.commands.tls_options import add_tls_argument, client_endpoints
from swarm.fabric import DEFAULT_ENDPOINT

if TYPE_CHECKING:
    from deploy.gateway import GatewayConfig, Telemetry

URL_HELP = (
    "pymavlink connection string: udpin:0.0.0.0:14540 (listen), udpout:HOST:PORT (send first), tcp:HOST:PORT, "
    "or a serial device such as /dev/ttyACM0"
)


def register(subparsers: argparse._SubParsersAction) -> None:
    gateway = subparsers.add_parser(
        "gateway",
        help="fly one UAV's actions with PX4 over MAVLink (offboard position setpoints)",
        description=(
            "The MAVLink gateway of one UAV: waits for the autopilot, streams setpoints, switches PX4 to OFFBOARD, "
            "arms, climbs to the mission altitude, then turns each action of uav/<I>/action into an absolute local "
            "NED target (4 m front/back/left/right, 1.6 m up/down; world x east, y north, z up), clamped into the "
            "geofence (--scenario: the city's bounds and ceiling). Holds when actions stop, lands after "
            "--land-after seconds, stops sending if the autopilot falls silent, asks for OFFBOARD again if PX4 "
            "leaves it (--offboard-lost). With --run it joins the run's Zenoh router as gateway<I> and flies back "
            "to its start after each episode; without, it flies the MAVLink side only (take off, hold, land). "
            "SIGINT or SIGTERM lands the vehicle and waits for the disarm (--land-timeout) before exiting; a second "
            "one exits at once. Exit status 0 once landed or stopped, 1 on failure or a lost link."
        ),
    )
    gateway.add_argument("--uav", type=int, required=True, help="index of the UAV this gateway flies")
    gateway.add_argument("--mavlink", required=True, metavar="URL", help=URL_HELP)
    gateway.add_argument("--baud", type=int, help="serial baud rate, for a serial device (default 57600)")
    gateway.add_argument("--sysid", type=int, help="the gateway's own MAVLink system id (default 255)")
    gateway.add_argument("--compid", type=int, help="the gateway's own MAVLink component id (default 191)")
    gateway.add_argument(
        "--target-sysid", "--autopilot-sysid", dest="target_sysid", type=int,
        help="system id of the autopilot to fly (PX4's MAV_SYS_ID; default 1; SITL instance i has i+1); on a link "
        "shared by several vehicles the gateway commands and reads only this one (0: the first heard)",
    )
    gateway.add_argument("--altitude", type=float, help="mission altitude above the start, metres (default 10)")
    gateway.add_argument("--action-timeout", type=float, help="seconds without an action before holding (default 2)")
    gateway.add_argument("--land-after", type=float, help="seconds without an action before landing (default 30)")
    gateway.add_argument(
        "--scenario",
        help="scenario name or TOML: the geofence is its city's bounds and ceiling in this UAV's local frame (its "
        "start is the scenario's start for --uav), and --altitude defaults to that start's height",
    )
    gateway.add_argument("--geofence-min", type=float, nargs=3, metavar=("N", "E", "D"),
                         help="lowest north, east, down of a target, metres from the start-up position")
    gateway.add_argument("--geofence-max", type=float, nargs=3, metavar=("N", "E", "D"),
                         help="highest north, east, down of a target, metres from the start-up position")
    gateway.add_argument("--offboard-lost", choices=("retry", "hold", "land"),
                         help="when PX4 leaves OFFBOARD in flight: ask again (default), hold or land")
    gateway.add_argument("--return-step", type=float, metavar="S",
                         help="seconds per waypoint when flying back to the start between episodes (default 1)")
    gateway.add_argument("--land-timeout", type=float, metavar="S",
                         help="longest wait for the disarm after landing on a stop (default 60)")
    gateway.add_argument("--config", type=Path, help="TOML file of GatewayConfig fields; flags override it")
    gateway.add_argument("--run", help="run name: join its Zenoh router as gateway<I> (MAVLink side only without)")
    gateway.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help=f"router endpoint, repeatable ({DEFAULT_ENDPOINT})"
    )
    gateway.add_argument("--creds-dir", type=Path, help="credentials folder of the run (default runs/RUN/creds)")
    add_tls_argument(gateway)
    gateway.set_defaults(handler=_gateway)

    emulator = subparsers.add_parser(
        "px4-emulator",
        help="a MAVLink vehicle that behaves as PX4 does (offboard rules, modes, acks), for tests and demos",
        description=(
            "Runs one emulated PX4 vehicle: heartbeats with PX4 custom modes, the streams of PX4's onboard link "
            "(LOCAL_POSITION_NED 30 Hz, EXTENDED_SYS_STATE and SYS_STATUS 5 Hz, HOME_POSITION 0.5 Hz), a "
            "COMMAND_ACK for every command, OFFBOARD once a setpoint is newer than 1 s (COM_OF_LOSS_T), LOCAL_NED and "
            "BODY_NED frames only, Hold after 1 s without setpoints, AUTO.LAND, auto-disarm after landing or when "
            "armed without a take-off. Stops on SIGINT or SIGTERM."
        ),
    )
    emulator.add_argument("--mavlink", required=True, metavar="URL", help=URL_HELP)
    emulator.add_argument("--sysid", type=int, help="its MAVLink system id (default 1)")
    emulator.add_argument("--compid", type=int, help="its MAVLink component id (default 1)")
    emulator.add_argument("--speed", type=float, help="largest horizontal speed, m/s (default 5)")
    emulator.add_argument("--climb", type=float, help="largest vertical speed, m/s (default 3)")
    emulator.add_argument("--land-speed", type=float, help="descent speed in AUTO.LAND, m/s (default 0.7)")
    emulator.add_argument("--start", type=float, nargs=3, metavar=("N", "E", "D"), help="start position, local NED m")
    emulator.add_argument("--reject-commands", type=int, metavar="K", help="answer the first K commands rejected")
    emulator.add_argument(
        "--offboard-warmup", type=float, metavar="S",
        help="accept OFFBOARD only after S seconds of setpoints above 2 Hz (the strict rule of older PX4 docs; "
        "default 0: as PX4's commander does today, a setpoint newer than COM_OF_LOSS_T is enough)",
    )
    emulator.add_argument("--disarm-land", type=float, metavar="S",
                          help="seconds on the ground after a flight before it disarms (COM_DISARM_LAND, default 2; "
                          "0: never)")
    emulator.add_argument("--disarm-preflight", type=float, metavar="S",
                          help="seconds armed on the ground without a take-off before it disarms (COM_DISARM_PRFLT, "
                          "default 10; 0: never)")
    emulator.add_argument("--config", type=Path, help="TOML file of EmulatorConfig fields; flags override it")
    emulator.set_defaults(handler=_emulator)


def _gateway(args: argparse.Namespace) -> int:
    from deploy.gateway import GatewayConfig, GatewayError

    if args.run is None and (args.connect or args.creds_dir):
        raise ValueError("--connect and --creds-dir need --run")
    if args.run is None and args.tls:
        raise ValueError("--tls needs --run")
    overrides = _given(
        uav=args.uav,
        mavlink_url=args.mavlink,
        baud=args.baud,
        sysid=args.sysid,
        compid=args.compid,
        autopilot_sysid=args.target_sysid,
        mission_altitude_m=args.altitude,
        action_timeout_s=args.action_timeout,
        land_after_s=args.land_after,
        offboard_lost=args.offboard_lost,
        return_step_s=args.return_step,
        land_timeout_s=args.land_timeout,
        geofence_min_ned_m=tuple(args.geofence_min) if args.geofence_min else None,
        geofence_max_ned_m=tuple(args.geofence_max) if args.geofence_max else None,
    )
    if args.scenario is not None:
        overrides = {**_scenario_fields(args.scenario, args.uav), **overrides}
    config = GatewayConfig.from_toml(args.config, **overrides) if args.config else GatewayConfig(**overrides)
    if args.run is not None:  # its certificate is checked before the MAVLink link or Zenoh is opened
        args.creds_dir = args.creds_dir or Path("runs") / args.run / "creds"
        args.connect = list(client_endpoints(args.connect, args.tls, DEFAULT_ENDPOINT, creds_dir=args.creds_dir,
                                             role=f"gateway{config.uav}", run=args.run))
    _log_to_stderr()
    stop, abort = threading.Event(), threading.Event()

    def on_signal(*_: Any) -> None:
        if stop.is_set():
            print(f"gateway {config.uav}: second signal: stopping at once, without waiting for the landing",
                  file=sys.stderr, flush=True)
            abort.set()
        else:
            print(f"gateway {config.uav}: stopping: landing first (signal again to stop at once)",
                  file=sys.stderr, flush=True)
        stop.set()

    try:
        with _on_signals(on_signal):
            final = _fly(config, args, stop, abort)
    except (GatewayError, ConnectionError) as exc:
        print(f"swarm gateway: error: {exc}", file=sys.stderr)
        return 1
    print(f"gateway {config.uav}: {final.status}" + (f" ({final.error})" if final.error else ""), flush=True)
    return 0 if final.status in ("landed", "stopped") else 1


def _scenario_fields(scenario: str, uav: int) -> dict[str, Any]:
    """The geofence (the city's bounds and ceiling in UAV ``uav``'s local frame) and mission altitude of a scenario."""
    from deploy.gateway_config import scenario_geofence
    from world.config import load_scenario

    world = load_scenario(scenario)
    if not 0 <= uav < world.n_uavs:
        raise ValueError(f"--uav {uav} is out of range: scenario {world.scenario!r} has {world.n_uavs} UAVs")
    if world.start_region:
        raise ValueError(f"scenario {world.scenario!r} draws its starts at every reset: a gateway needs fixed starts")
    x, y, z = world.starts[uav]
    lo, hi = scenario_geofence(world.city_size_m, world.ceiling_m, (x, y), margin_m=world.uav_radius_m)
    return {"geofence_min_ned_m": lo, "geofence_max_ned_m": hi, "mission_altitude_m": z}


def _fly(config: GatewayConfig, args: argparse.Namespace, stop: threading.Event, abort: threading.Event) -> Telemetry:
    if args.run is None:
        from deploy.gateway import Gateway

        print(f"gateway {config.uav}: MAVLink side only: no action source, it will hold and land", flush=True)
        return Gateway(config).run(stop, abort)
    from deploy.gateway_zenoh import run_gateway

    return run_gateway(
        config,
        run=args.run,
        connect=args.connect or [DEFAULT_ENDPOINT],
        creds_dir=args.creds_dir or Path("runs") / args.run / "creds",
        stop=stop,
        announce=lambda line: print(line, flush=True),
        abort=abort,
    )


def _emulator(args: argparse.Namespace) -> int:
    from deploy.px4_emulator import EmulatorConfig, Px4Emulator

    overrides = _given(
        mavlink_url=args.mavlink,
        sysid=args.sysid,
        compid=args.compid,
        speed_mps=args.speed,
        climb_mps=args.climb,
        land_mps=args.land_speed,
        start_ned_m=tuple(args.start) if args.start else None,
        reject_commands=args.reject_commands,
        offboard_warmup_s=args.offboard_warmup,
        disarm_land_s=args.disarm_land,
        disarm_preflight_s=args.disarm_preflight,
    )
    config = EmulatorConfig.from_toml(args.config, **overrides) if args.config else EmulatorConfig(**overrides)
    _log_to_stderr()
    vehicle = Px4Emulator(config)
    try:
        with _on_signals(lambda *_: vehicle.stop()):
            print(f"ready: px4-emulator {config.sysid}/{config.compid} on {config.mavlink_url}", flush=True)
            vehicle.run()
    except OSError as exc:
        print(f"swarm px4-emulator: error: cannot open {config.mavlink_url!r}: {exc}", file=sys.stderr)
        return 1
    print(emulator_final_line(config.sysid, config.compid, vehicle.snapshot()), flush=True)
    return 0


def emulator_final_line(sysid: int, compid: int, state: Any) -> str:
    """The emulator's last line: whether it was left armed, and where (``swarm launch`` reads it)."""
    armed = "ARMED" if state.armed else "disarmed"
    north, east, down = state.position_ned_m
    where = f"NED ({north:.1f}, {east:.1f}, {down:.1f})"
    return f"px4-emulator {sysid}/{compid}: stopped {armed}, {state.mode_name} at {where}"


def _given(**values: Any) -> dict[str, Any]:
    """The flags the user gave (argparse leaves the others None), so the config's defaults stay in one place."""
    return {name: value for name, value in values.items() if value is not None}


def _log_to_stderr() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")


@contextlib.contextmanager
def _on_signals(handler: Callable[..., None]) -> Iterator[None]:
    """SIGINT and SIGTERM call ``handler`` (a clean stop) inside the block; the previous handlers come back after."""
    previous = {signum: signal.signal(signum, handler) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)
