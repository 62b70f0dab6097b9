"""The gateway's interface: its configuration, its telemetry, its statuses and counters, and the world/NED axes.

``deploy.gateway`` flies a UAV with these; the Zenoh layer and the command line build and read them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from deploy import px4
from deploy.config import check_int, check_non_negative, check_positive, check_vector, config_from_toml
from swarm.fabric.actions import action_deltas

STATUSES = (
    "starting",
    "flying",
    "hold",
    "done",
    "returning",
    "returned",
    "autopilot_hold",
    "landing",
    "landed",
    "link_lost",
    "failed",
    "stopped",
)
"""``done``: the world ended this UAV's episode (arrived, collided, time limit): it holds, ignoring actions, until the
episode ends for all; ``returning``: retracing the episode's path back to its start; ``returned``: there, waiting for
the next episode; ``autopilot_hold``: OFFBOARD was lost and the gateway put the autopilot in Hold
(``offboard_lost = "hold"``)."""
IN_AIR_STATUSES = frozenset({"flying", "hold", "done", "returning", "returned", "autopilot_hold"})
"""Statuses in which the vehicle is armed in the air under the gateway's control."""
OFFBOARD_LOST_ACTIONS = ("retry", "hold", "land")
FINAL_STATUSES = frozenset({"landed", "link_lost", "failed", "stopped"})
COUNTERS = (
    "actions_applied",
    "actions_bad",
    "actions_not_flying",
    "geofence_clamped",
    "setpoints_sent",
    "holds",
    "landings_commanded",
    "offboard_losses",
    "offboard_requests",
    "returns",
    "command_retries",
    "ack_timeouts",
    "link_losses",
    "positions_invalid",
    "telemetry_callback_errors",
)

Vector = tuple[float, float, float]


def world_to_ned(v: Vector) -> Vector:
    """A world vector (x east, y north, z up) in local NED (north, east, down)."""
    return (float(v[1]), float(v[0]), -float(v[2]))


def ned_to_world(v: Vector) -> Vector:
    """A local NED vector (north, east, down) in world axes (x east, y north, z up)."""
    return (float(v[1]), float(v[0]), -float(v[2]))


def action_deltas_world(step_horizontal_m: float, step_vertical_m: float) -> tuple[Vector, ...]:
    """Displacement of each action in world axes, as the world moves its UAVs: front +x, left +y, up +z."""
    return action_deltas(step_horizontal_m, step_vertical_m)


def scenario_geofence(
    city_size_m: tuple[float, float], ceiling_m: float, start_xy_m: tuple[float, float], margin_m: float = 0.0
) -> tuple[Vector, Vector]:
    """The geofence (min, max local NED, metres from the start-up position) that keeps a vehicle inside a city.

    The city spans x 0..size_x (east), y 0..size_y (north) and heights 0..ceiling_m; the vehicle starts on the ground
    below world ``start_xy_m``. ``margin_m`` (a UAV's radius) keeps its centre that far inside every side; down stops
    at 0, the start-up height.
    """
    (sx, sy), (x0, y0) = city_size_m, start_xy_m
    if not (margin_m < x0 < sx - margin_m and margin_m < y0 < sy - margin_m):
        raise ValueError(f"start {start_xy_m} is not inside the city 0..{sx} x 0..{sy} (margin {margin_m} m)")
    lo = (margin_m - y0, margin_m - x0, -(ceiling_m - margin_m))
    hi = (sy - margin_m - y0, sx - margin_m - x0, 0.0)
    return lo, hi


class GatewayError(RuntimeError):
    """The gateway cannot go on; the message says why."""


@dataclass(frozen=True)
class GatewayConfig:
    """One UAV's gateway: its MAVLink link and ids, the action geometry, the rates and the failsafes."""

    uav: int = 0
    """Index of the UAV this gateway flies (its keys are ``uav/<uav>/...``)."""
    mavlink_url: str = "udpin:0.0.0.0:14540"
    """pymavlink connection string: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` or a serial device."""
    baud: int = 57600
    """Serial baud rate, for a serial device only (a Pixhawk TELEM port; USB ignores it)."""
    sysid: int = 255
    """The gateway's own MAVLink system id; never the autopilot's."""
    compid: int = 191
    """The gateway's own MAVLink component id (191 is MAV_COMP_ID_ONBOARD_COMPUTER). Gateways sharing one link need
    ids of their own (e.g. 191, 192, 193): a PX4 answers a command meant for another system with a FAILED ack
    addressed to the sender, which only the sender's ids tell apart."""
    autopilot_sysid: int = 1
    """The system id of the autopilot this gateway flies (``--target-sysid``; PX4 ``MAV_SYS_ID``, 1 by default,
    i+1 for SITL instance i): on a link shared by several vehicles it commands and reads only this one; 0 takes
    the first autopilot heard."""
    autopilot_compid: int = 1
    """The autopilot's component id (PX4's autopilot is 1)."""
    step_horizontal_m: float = 4.0
    """Distance of one front, back, left or right action."""
    step_vertical_m: float = 1.6
    """Distance of one up or down action."""
    mission_altitude_m: float = 10.0
    """Height above the start-up position climbed to before the first action."""
    hold_yaw: bool = True
    """Send yaw 90 degrees (east, the world's forward) with each setpoint (type mask 2552); False sends position
    only (type mask 3576) and leaves yaw to PX4."""
    geofence_min_ned_m: Vector = (-100.0, -100.0, -40.0)
    """Lowest north, east and down a target may have, in metres from the start-up position."""
    geofence_max_ned_m: Vector = (100.0, 100.0, 0.0)
    """Highest north, east and down a target may have, in metres from the start-up position (down 0: never
    below the start-up height)."""
    setpoint_hz: float = 10.0
    """Rate of the setpoint stream; PX4 needs more than 2 Hz."""
    heartbeat_hz: float = 1.0
    """Rate of the gateway's own HEARTBEAT."""
    telemetry_hz: float = 10.0
    """Rate of the telemetry callback and of the failsafe checks."""
    prestream_s: float = 1.5
    """Seconds of setpoints at the current position before asking for OFFBOARD (PX4 needs more than 1 s)."""
    connect_timeout_s: float = 10.0
    """Longest wait for the autopilot's first HEARTBEAT and first LOCAL_POSITION_NED."""
    ack_timeout_s: float = 1.0
    """Longest wait for the COMMAND_ACK of one command."""
    command_retries: int = 3
    """Times a command is sent again after an ack timeout or TEMPORARILY_REJECTED."""
    retry_delay_s: float = 0.5
    """Wait before sending again a command the autopilot TEMPORARILY_REJECTED."""
    climb_timeout_s: float = 30.0
    """Longest wait to reach the mission altitude."""
    arrival_tolerance_m: float = 0.3
    """Distance from the climb target that counts as arrived."""
    action_timeout_s: float = 2.0
    """Seconds without an action after which the UAV holds (the last target keeps streaming)."""
    land_after_s: float = 30.0
    """Seconds without an action after which the gateway commands a landing."""
    link_lost_s: float = 3.0
    """Seconds without an autopilot HEARTBEAT after which the gateway stops sending and reports the link lost."""
    offboard_lost: str = "retry"
    """What to do when a HEARTBEAT says the autopilot left OFFBOARD in flight: 'retry' asks for OFFBOARD again while
    the setpoint stream is current (``offboard_retries`` times, then lands), 'hold' switches the autopilot to Hold
    (AUTO.LOITER) and stops following actions, 'land' lands."""
    offboard_retries: int = 3
    """Requests for OFFBOARD after one loss before the gateway gives up and lands."""
    land_timeout_s: float = 60.0
    """Longest wait for the autopilot to land and disarm when the gateway is stopped (Ctrl-C, end of session)."""
    return_step_s: float = 1.0
    """Retracing the path back to the start moves the target one waypoint per this many seconds (one world step,
    so that no rendered pose jumps more than one step's motion)."""
    return_wait_s: float = 900.0
    """Longest wait for the next episode, at the start after a return or where its UAV's episode ended; then the
    gateway lands."""

    def __post_init__(self) -> None:
        check_int("uav", self.uav, 0, 9999)
        if not isinstance(self.mavlink_url, str) or not self.mavlink_url:
            raise ValueError(f"mavlink_url={self.mavlink_url!r} is malformed: a pymavlink connection string is allowed")
        check_int("baud", self.baud, 1, 20_000_000)
        check_int("sysid", self.sysid, 1, 255)
        check_int("compid", self.compid, 1, 255)
        check_int("autopilot_sysid", self.autopilot_sysid, 0, 255)
        check_int("autopilot_compid", self.autopilot_compid, 1, 255)
        if (self.sysid, self.compid) == (self.autopilot_sysid or 1, self.autopilot_compid):
            raise ValueError(
                f"sysid/compid={self.sysid}/{self.compid} are the autopilot's: PX4 ignores commands from its own ids"
            )
        check_int("command_retries", self.command_retries, 0, 100)
        check_int("offboard_retries", self.offboard_retries, 0, 100)
        if self.offboard_lost not in OFFBOARD_LOST_ACTIONS:
            raise ValueError(
                f"offboard_lost={self.offboard_lost!r} is unknown: one of {', '.join(OFFBOARD_LOST_ACTIONS)} is allowed"
            )
        check_non_negative("retry_delay_s", self.retry_delay_s)
        if not isinstance(self.hold_yaw, bool):
            raise ValueError(f"hold_yaw={self.hold_yaw!r} is malformed: true or false is allowed")
        for name in (
            "step_horizontal_m",
            "step_vertical_m",
            "mission_altitude_m",
            "heartbeat_hz",
            "telemetry_hz",
            "prestream_s",
            "connect_timeout_s",
            "ack_timeout_s",
            "climb_timeout_s",
            "arrival_tolerance_m",
            "action_timeout_s",
            "land_after_s",
            "link_lost_s",
            "land_timeout_s",
            "return_step_s",
            "return_wait_s",
        ):
            check_positive(name, getattr(self, name))
        check_positive("setpoint_hz", self.setpoint_hz)
        if self.setpoint_hz <= 2.0:
            raise ValueError(f"setpoint_hz={self.setpoint_hz!r} is out of range: PX4 needs more than 2 Hz")
        if self.land_after_s <= self.action_timeout_s:
            raise ValueError(
                f"land_after_s={self.land_after_s!r} is out of range: more than action_timeout_s="
                f"{self.action_timeout_s} is allowed (hold first, then land)"
            )
        lo = check_vector("geofence_min_ned_m", self.geofence_min_ned_m)
        hi = check_vector("geofence_max_ned_m", self.geofence_max_ned_m)
        object.__setattr__(self, "geofence_min_ned_m", lo)
        object.__setattr__(self, "geofence_max_ned_m", hi)
        if not all(a <= 0.0 <= b and a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(
                f"geofence {lo}..{hi} is out of range: a box around the start-up position (min <= 0 <= max) is allowed"
            )
        if -self.mission_altitude_m < lo[2]:
            raise ValueError(
                f"mission_altitude_m={self.mission_altitude_m!r} is out of range: the geofence allows "
                f"{-lo[2]} m above the start-up position"
            )

    @property
    def type_mask(self) -> int:
        """SET_POSITION_TARGET_LOCAL_NED type mask: position and yaw (2552) or position only (3576)."""
        return px4.TYPE_MASK_POSITION_YAW if self.hold_yaw else px4.TYPE_MASK_POSITION

    @property
    def action_deltas_ned(self) -> tuple[Vector, ...]:
        """Displacement of each action in local NED."""
        return tuple(world_to_ned(d) for d in action_deltas_world(self.step_horizontal_m, self.step_vertical_m))

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> GatewayConfig:
        return config_from_toml(cls, path, **overrides)


@dataclass(frozen=True)
class Telemetry:
    """What the gateway knows of its UAV at one moment; the Zenoh layer publishes it on ``uav/<I>/telemetry``."""

    uav: int
    status: str
    """One of STATUSES."""
    armed: bool
    mode: str
    """The autopilot's mode as pymavlink names it ('OFFBOARD', 'LOITER', 'LAND', ...); '' before a HEARTBEAT."""
    position_ned_m: Vector | None
    """Last LOCAL_POSITION_NED."""
    target_ned_m: Vector | None
    """Target being streamed (or last streamed)."""
    offset_world_m: Vector | None
    """Position minus the start-up position, in world axes (x east, y north, z up)."""
    last_step: int | None
    """Step of the last applied action."""
    offboard_lost: bool
    """The last HEARTBEAT in flight showed a mode other than OFFBOARD (the gateway is dealing with it)."""
    returned_episode: int | None
    """The episode after which the vehicle last came back to its start (status ``returned`` while it waits there)."""
    counters: dict[str, int]
    error: str | None
    """Why the gateway stopped or what last went wrong."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
