"""A MAVLink vehicle that behaves as PX4 does, as far as a gateway can tell: for tests and demos.

It runs in a thread (``Px4Emulator(config).start()`` ... ``stop()``) or in the foreground (``run()``, used by
``swarm px4-emulator``). What it does, and the part of PX4 each rule is taken from:

- ``HEARTBEAT`` at ``heartbeat_hz`` (PX4: 1 Hz): type QUADROTOR, autopilot PX4, ``custom_mode = (main << 16) |
  (sub << 24)``, ``base_mode = CUSTOM_MODE_ENABLED | AUTO | STABILIZE | GUIDED`` (what PX4's
  ``get_mavlink_navigation_mode`` sets for every auto and offboard mode, the only modes flown here), plus
  ``SAFETY_ARMED`` when armed; system status STANDBY, or ACTIVE when armed. It starts disarmed in Hold
  (AUTO.LOITER) on the ground.
- ``LOCAL_POSITION_NED`` at ``position_hz`` (30 Hz or more); with ``local_position=False`` none at all and no
  OFFBOARD, as a PX4 without a position estimate (classic HITL with no sensor simulator).
- The other streams PX4 sends on an onboard link (``mavlink_main.cpp``, ``streams_mode_onboard``; each rate is a
  config field, 0 turns the stream off): ``EXTENDED_SYS_STATE`` (5 Hz), landed state ON_GROUND when landed, else
  IN_AIR, or LANDING in AUTO.LAND (``streams/EXTENDED_SYS_STATE.hpp``), VTOL state UNDEFINED; ``HOME_POSITION``
  (0.5 Hz), the home that PX4's commander sets at boot and again at each arming on the ground: local x, y, z and
  its latitude, longitude and altitude from ``origin_lla`` (the local frame's origin) moved by that offset; none
  without a position estimate, as ``streams/HOME_POSITION.hpp`` sends only a valid home; ``SYS_STATUS`` (5 Hz):
  gyro, accelerometer, magnetometer, barometer, GPS and AHRS present, enabled and healthy (GPS and AHRS
  unhealthy without a position estimate), no battery (voltage UINT16_MAX, current and remaining -1). PX4's
  onboard link also streams attitude, IMU and many more, which a gateway does not read: not sent here.
- ``COMMAND_LONG`` (``mavlink_receiver.cpp`` then ``Commander.cpp``): a target other than its own system, or a
  component other than its own or 0, is acked FAILED; a command from its own system *and* component is ignored
  (no ack); every other command gets one ``COMMAND_ACK``:
  ``DO_SET_MODE`` (param1 base mode, param2 main, param3 sub): OFFBOARD as PX4's commander allows it today
  (``HealthAndArmingChecks/checks/offboardCheck.cpp``): as soon as an accepted setpoint is newer than
  ``offboard_loss_s`` (``COM_OF_LOSS_T``) and the local position is valid, so one setpoint and then the switch at
  once (MAVSDK's flow) is accepted; with ``offboard_warmup_s`` > 0, the stricter rule of older documentation
  instead: setpoints at more than ``offboard_min_rate_hz`` for more than ``offboard_warmup_s``. Otherwise
  TEMPORARILY_REJECTED. AUTO.LOITER
  and AUTO.LAND always; manual modes (no manual control here) and the other auto modes (no mission, no home
  logic here) TEMPORARILY_REJECTED; a main mode PX4 does not know is ACCEPTED and changes nothing, as PX4 does.
  ``COMPONENT_ARM_DISARM``: param1 rounded must be 1 (arm) or 0 (disarm), anything else is UNSUPPORTED; arming
  off the ground or disarming in the air is TEMPORARILY_REJECTED unless param2 is 21196 (forced).
  ``NAV_LAND``: AUTO.LAND. Any other command: UNSUPPORTED.
- ``SET_POSITION_TARGET_LOCAL_NED`` (``handle_message_set_position_target_local_ned``): only for its system (or 0)
  and component (or 0); only ``MAV_FRAME_LOCAL_NED`` and ``MAV_FRAME_BODY_NED``, any other frame (e.g.
  BODY_OFFSET_NED) is dropped and counted; in BODY_NED the position is dropped, so a position-only BODY_NED
  message is invalid, dropped and counted; FORCE with acceleration is dropped. Each accepted message is the
  offboard "proof of life"; it becomes the setpoint only while in OFFBOARD.
- In OFFBOARD with no setpoint for ``offboard_loss_s`` (``COM_OF_LOSS_T``) it switches to Hold.
- Flying: straight toward the position setpoint (or along a velocity setpoint) at no more than ``speed_mps``
  horizontally and ``climb_mps`` vertically; Hold keeps the position it was entered at; AUTO.LAND descends at
  ``land_mps``. On the ground (its start z) it disarms after ``disarm_land_s`` once it has flown
  (``COM_DISARM_LAND``) or ``disarm_preflight_s`` after arming if it never took off (``COM_DISARM_PRFLT``), as
  ``Commander::handleAutoDisarm`` does; either set to 0 turns that auto-disarm off, as in PX4.
  Disarmed, it sits on the ground. Acceleration setpoints count as proof of life but are flown as a hold.

Test hooks: ``reject_next_commands(k)`` answers the next k commands TEMPORARILY_REJECTED without acting;
``set_silent(True)`` stops everything it sends, as a cut link looks from the other end; ``set_deaf(True)`` drops
everything it receives (a link cut the other way: in OFFBOARD, Hold follows after ``offboard_loss_s``);
``force_mode(mode)`` switches mode as a pilot or a failsafe would.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink import mavutil

from deploy import px4
from deploy.config import check_int, check_non_negative, check_positive, check_vector, config_from_toml
from deploy.px4 import HOLD, LAND, MAV, OFFBOARD, Px4Mode

log = logging.getLogger(__name__)

FORCED_ARM_DISARM = 21196
"""param2 of COMPONENT_ARM_DISARM that skips PX4's checks."""
LANDED_MARGIN_M = 0.05
"""Within this height of the ground the vehicle counts as landed."""
MAX_TICK_S = 0.01
"""Longest wait for input between two physics steps."""
MAX_MESSAGES_PER_TICK = 200
"""Messages read before the next physics step, so a flood cannot stall the vehicle."""

_AUTO_FLAGS = MAV.MAV_MODE_FLAG_AUTO_ENABLED | MAV.MAV_MODE_FLAG_STABILIZE_ENABLED | MAV.MAV_MODE_FLAG_GUIDED_ENABLED
_MANUAL_MAIN_MODES = frozenset(
    {
        mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL,
        mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL,
        mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL,
        mavutil.PX4_CUSTOM_MAIN_MODE_ACRO,
        mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED,
        mavutil.PX4_CUSTOM_MAIN_MODE_RATTITUDE,
    }
)
_POSITION_BITS = (
    MAV.POSITION_TARGET_TYPEMASK_X_IGNORE,
    MAV.POSITION_TARGET_TYPEMASK_Y_IGNORE,
    MAV.POSITION_TARGET_TYPEMASK_Z_IGNORE,
)
_VELOCITY_BITS = (
    MAV.POSITION_TARGET_TYPEMASK_VX_IGNORE,
    MAV.POSITION_TARGET_TYPEMASK_VY_IGNORE,
    MAV.POSITION_TARGET_TYPEMASK_VZ_IGNORE,
)
_ACCELERATION_BITS = (
    MAV.POSITION_TARGET_TYPEMASK_AX_IGNORE,
    MAV.POSITION_TARGET_TYPEMASK_AY_IGNORE,
    MAV.POSITION_TARGET_TYPEMASK_AZ_IGNORE,
)
_ANY_VELOCITY_IGNORED = sum(_VELOCITY_BITS)
_ANY_ACCELERATION_IGNORED = sum(_ACCELERATION_BITS)
NAN3 = (math.nan, math.nan, math.nan)
EARTH_RADIUS_M = 6_371_000.0
_POSITION_SENSORS = MAV.MAV_SYS_STATUS_SENSOR_GPS | MAV.MAV_SYS_STATUS_AHRS
_SENSORS = (
    MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | MAV.MAV_SYS_STATUS_SENSOR_3D_MAG
    | MAV.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _POSITION_SENSORS
)

COUNTERS = (
    "setpoints_accepted",
    "setpoints_unsupported_frame",
    "setpoints_invalid",
    "setpoints_force_rejected",
    "setpoints_other_target",
    "commands_wrong_target",
    "commands_own_id_ignored",
    "commands_rejected_on_request",
    "offboard_losses",
    "auto_disarms",
)


@dataclass(frozen=True)
class EmulatorConfig:
    """One emulated PX4 vehicle: its link, ids, start, speeds and the PX4 parameters it obeys."""

    mavlink_url: str = "udpout:127.0.0.1:14540"
    """pymavlink connection string it talks on (``udpout:`` sends first, as PX4 SITL does to an offboard API)."""
    sysid: int = 1
    """Its MAVLink system id (PX4 ``MAV_SYS_ID``)."""
    compid: int = 1
    """Its MAVLink component id (PX4's autopilot is component 1)."""
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where it stands at start, local NED metres; its z is the ground."""
    speed_mps: float = 5.0
    """Largest horizontal speed toward a setpoint."""
    climb_mps: float = 3.0
    """Largest vertical speed, up or down."""
    land_mps: float = 0.7
    """Descent speed in AUTO.LAND (PX4 ``MPC_LAND_SPEED``)."""
    heartbeat_hz: float = 1.0
    """HEARTBEAT rate (PX4 sends 1 Hz)."""
    position_hz: float = 30.0
    """LOCAL_POSITION_NED rate, 30 Hz or more (PX4's onboard link: 30 Hz)."""
    extended_sys_state_hz: float = 5.0
    """EXTENDED_SYS_STATE rate (PX4's onboard link: 5 Hz); 0: not sent."""
    home_position_hz: float = 0.5
    """HOME_POSITION rate (PX4's onboard link: 0.5 Hz); 0: not sent."""
    sys_status_hz: float = 5.0
    """SYS_STATUS rate (PX4's onboard link: 5 Hz); 0: not sent."""
    origin_lla: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    """Latitude and longitude (degrees) and altitude (m AMSL) of the local frame's origin, for HOME_POSITION
    (PX4 SITL's default home)."""
    offboard_loss_s: float = 1.0
    """Seconds without a setpoint after which OFFBOARD gives way to Hold (PX4 ``COM_OF_LOSS_T``)."""
    offboard_min_rate_hz: float = 2.0
    """Setpoint rate below which the stream does not count as alive for entering OFFBOARD."""
    offboard_warmup_s: float = 0.0
    """0: OFFBOARD is accepted once a setpoint is newer than ``offboard_loss_s`` (PX4's commander today). More than
    0: the strict rule of older documentation, the stream alive (above ``offboard_min_rate_hz``) for this long."""
    local_position: bool = True
    """Whether it has a position estimate: False sends no LOCAL_POSITION_NED and refuses OFFBOARD."""
    disarm_land_s: float = 2.0
    """Seconds on the ground after a flight before it disarms (PX4 ``COM_DISARM_LAND``); 0: never."""
    disarm_preflight_s: float = 10.0
    """Seconds armed on the ground without taking off before it disarms (PX4 ``COM_DISARM_PRFLT``); 0: never."""
    reject_commands: int = 0
    """The first this many commands are answered TEMPORARILY_REJECTED without acting (for retry tests)."""

    def __post_init__(self) -> None:
        if not isinstance(self.mavlink_url, str) or not self.mavlink_url:
            raise ValueError(f"mavlink_url={self.mavlink_url!r} is malformed: a pymavlink connection string is allowed")
        check_int("sysid", self.sysid, 1, 255)
        check_int("compid", self.compid, 1, 255)
        object.__setattr__(self, "start_ned_m", check_vector("start_ned_m", self.start_ned_m))
        for name in ("speed_mps", "climb_mps", "land_mps", "heartbeat_hz", "offboard_loss_s", "offboard_min_rate_hz"):
            check_positive(name, getattr(self, name))
        for name in ("offboard_warmup_s", "disarm_land_s", "disarm_preflight_s", "extended_sys_state_hz",
                     "home_position_hz", "sys_status_hz"):
            check_non_negative(name, getattr(self, name))
        object.__setattr__(self, "origin_lla", check_vector("origin_lla", self.origin_lla))
        if not (-90.0 <= self.origin_lla[0] <= 90.0 and -180.0 <= self.origin_lla[1] <= 180.0):
            raise ValueError(f"origin_lla={self.origin_lla!r} is out of range: latitude -90..90, longitude -180..180")
        check_positive("position_hz", self.position_hz)
        if self.position_hz < 30:
            raise ValueError(f"position_hz={self.position_hz!r} is out of range: 30 Hz or more is allowed")
        check_int("reject_commands", self.reject_commands, 0, 1_000_000)
        if not isinstance(self.local_position, bool):
            raise ValueError(f"local_position={self.local_position!r} is malformed: true or false is allowed")

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> EmulatorConfig:
        return config_from_toml(cls, path, **overrides)


@dataclass(frozen=True)
class Setpoint:
    """What one accepted SET_POSITION_TARGET_LOCAL_NED asks for, in local NED; NaN means not given."""

    position: tuple[float, float, float]
    velocity: tuple[float, float, float]


@dataclass(frozen=True)
class EmulatorState:
    """A consistent snapshot of the vehicle, for tests and logs."""

    position_ned_m: tuple[float, float, float]
    velocity_ned_mps: tuple[float, float, float]
    armed: bool
    mode: Px4Mode
    mode_name: str
    counters: dict[str, int]
    commands: tuple[tuple[int, int], ...]
    """(command, result) of every command answered, in order."""
    last_setpoint: tuple[int, int, float, float, float] | None
    """(frame, type_mask, x, y, z) of the last accepted SET_POSITION_TARGET_LOCAL_NED."""
    peers: dict[tuple[int, int], tuple[int, int]]
    """(system, component) -> (MAV_TYPE, MAV_AUTOPILOT) of every HEARTBEAT heard."""
    landed_state: int
    """MAV_LANDED_STATE, as EXTENDED_SYS_STATE says."""
    home_ned_m: tuple[float, float, float]
    """The home position (set at boot and at each arming on the ground), local NED."""


class Px4Emulator:
    """The emulated vehicle; ``with Px4Emulator(cfg).start() as vehicle: ...`` stops it on exit."""

    def __init__(self, config: EmulatorConfig) -> None:
        self.config = config
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None
        self._boot = time.monotonic()
        self._ground_z = config.start_ned_m[2]
        self._position = config.start_ned_m
        self._velocity = (0.0, 0.0, 0.0)
        self._yaw = 0.0
        self._armed = False
        self._armed_at = 0.0
        self._mode = HOLD
        self._hold_point = config.start_ned_m
        self._home = config.start_ned_m
        self._setpoint: Setpoint | None = None
        self._last_setpoint: tuple[int, int, float, float, float] | None = None
        self._stream_since: float | None = None
        self._last_stream_at: float | None = None
        self._has_flown = False
        self._landed_since: float | None = None
        self._reject_left = config.reject_commands
        self._silent = False
        self._deaf = False
        self._counters = dict.fromkeys(COUNTERS, 0)
        self._commands: list[tuple[int, int]] = []
        self._peers: dict[tuple[int, int], tuple[int, int]] = {}
        self._warned: set[str] = set()

    # ----------------------------------------------------------------- life cycle

    def start(self) -> Px4Emulator:
        """Open the link and run the vehicle in a daemon thread."""
        if self._thread is not None:
            raise RuntimeError("the emulator is already running")
        self._open()
        self._thread = threading.Thread(target=self.run, name=f"px4-emulator-{self.config.sysid}", daemon=True)
        self._thread.start()
        return self

    def run(self) -> None:
        """Run the vehicle in this thread until ``stop()``; closes the link on the way out."""
        conn = self._open()
        try:
            cfg = self.config
            rates = (
                (cfg.position_hz, self._send_position),
                (cfg.heartbeat_hz, self._send_heartbeat),
                (cfg.extended_sys_state_hz, self._send_extended_sys_state),
                (cfg.home_position_hz, self._send_home_position),
                (cfg.sys_status_hz, self._send_sys_status),
            )
            streams = [(1.0 / hz, send) for hz, send in rates if hz > 0]
            last = time.monotonic()
            due = [last] * len(streams)
            while not self._stop.is_set():
                now = time.monotonic()
                conn.select(max(0.0, min(*due, now + MAX_TICK_S) - now))
                for _ in range(MAX_MESSAGES_PER_TICK):
                    msg = conn.recv_msg()
                    if msg is None:
                        break
                    with self._lock:
                        if not self._deaf:
                            self._handle(msg, time.monotonic())
                now = time.monotonic()
                with self._lock:
                    self._advance(now - last, now)
                    last = now
                    for k, (period, send) in enumerate(streams):
                        if now >= due[k]:
                            if not self._silent:
                                send(now)
                            due[k] = px4.next_tick(due[k], period, now)
        finally:
            conn.close()

    def stop(self) -> None:
        """Stop the vehicle thread and close the link; safe to call twice."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def __enter__(self) -> Px4Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----------------------------------------------------------------- test hooks and state

    def reject_next_commands(self, count: int) -> None:
        """Answer the next ``count`` commands TEMPORARILY_REJECTED without acting on them."""
        check_int("count", count, 0, 1_000_000)
        with self._lock:
            self._reject_left = count

    def set_silent(self, silent: bool) -> None:
        """Stop (True) or resume (False) everything the vehicle sends; it keeps listening and flying."""
        with self._lock:
            self._silent = bool(silent)

    def set_deaf(self, deaf: bool) -> None:
        """Drop (True) or read again (False) everything the vehicle receives; it keeps sending and flying."""
        with self._lock:
            self._deaf = bool(deaf)

    def force_mode(self, mode: Px4Mode) -> None:
        """Switch to ``mode`` at once, as an RC switch or a failsafe does (no command, no ack)."""
        with self._lock:
            self._enter(mode)

    def snapshot(self) -> EmulatorState:
        with self._lock:
            return EmulatorState(
                position_ned_m=self._position,
                velocity_ned_mps=self._velocity,
                armed=self._armed,
                mode=self._mode,
                mode_name=px4.mode_name(self._base_mode(), self._mode.custom_mode),
                counters=dict(self._counters),
                commands=tuple(self._commands),
                last_setpoint=self._last_setpoint,
                peers=dict(self._peers),
                landed_state=self._landed_state(),
                home_ned_m=self._home,
            )

    # ----------------------------------------------------------------- input

    def _open(self) -> Any:
        if self._conn is None:
            self._conn = mavutil.mavlink_connection(
                self.config.mavlink_url, source_system=self.config.sysid, source_component=self.config.compid
            )
        return self._conn

    def _handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg, now)
        elif kind == "COMMAND_LONG":
            self._on_command(msg, now)
        elif kind == "HEARTBEAT":
            self._peers[(msg.get_srcSystem(), msg.get_srcComponent())] = (msg.type, msg.autopilot)

    def _on_setpoint(self, msg: Any, now: float) -> None:
        if msg.target_system not in (0, self.config.sysid) or msg.target_component not in (0, self.config.compid):
            self._drop("setpoints_other_target", f"setpoint for {msg.target_system}/{msg.target_component} ignored")
            return
        mask = msg.type_mask
        if msg.coordinate_frame == MAV.MAV_FRAME_LOCAL_NED:
            position = _masked((msg.x, msg.y, msg.z), mask, _POSITION_BITS)
            velocity = _masked((msg.vx, msg.vy, msg.vz), mask, _VELOCITY_BITS)
            acceleration = _masked((msg.afx, msg.afy, msg.afz), mask, _ACCELERATION_BITS)
        elif msg.coordinate_frame == MAV.MAV_FRAME_BODY_NED:
            position = NAN3  # PX4 drops the position of a BODY_NED setpoint
            # PX4 ignores the whole vector when any of its axes is ignored, and turns velocity by yaw only.
            if mask & _ANY_VELOCITY_IGNORED:
                velocity = NAN3
            else:
                c, s = math.cos(self._yaw), math.sin(self._yaw)
                velocity = (c * msg.vx - s * msg.vy, s * msg.vx + c * msg.vy, msg.vz)
            acceleration = NAN3 if mask & _ANY_ACCELERATION_IGNORED else (msg.afx, msg.afy, msg.afz)
        else:
            self._drop(
                "setpoints_unsupported_frame",
                f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {msg.coordinate_frame} unsupported",
            )
            return
        uses_acceleration = _any_finite(acceleration)
        if uses_acceleration and mask & MAV.POSITION_TARGET_TYPEMASK_FORCE_SET:
            self._drop("setpoints_force_rejected", "SET_POSITION_TARGET_LOCAL_NED force not supported")
            return
        if not (_any_finite(position) or _any_finite(velocity) or uses_acceleration):
            self._drop("setpoints_invalid", "SET_POSITION_TARGET_LOCAL_NED invalid")
            return
        self._counters["setpoints_accepted"] += 1
        gap = 1.0 / self.config.offboard_min_rate_hz
        if self._last_stream_at is None or now - self._last_stream_at > gap:
            self._stream_since = now
        self._last_stream_at = now
        self._last_setpoint = (msg.coordinate_frame, mask, msg.x, msg.y, msg.z)
        if self._mode == OFFBOARD:
            self._setpoint = Setpoint(position, velocity)
            if not mask & MAV.POSITION_TARGET_TYPEMASK_YAW_IGNORE and math.isfinite(msg.yaw):
                self._yaw = msg.yaw  # turned at once: only BODY_NED velocities depend on it

    def _on_command(self, msg: Any, now: float) -> None:
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.target_system != self.config.sysid or msg.target_component not in (0, self.config.compid):
            self._counters["commands_wrong_target"] += 1
            self._ack(msg.command, MAV.MAV_RESULT_FAILED, source)
            return
        if source == (self.config.sysid, self.config.compid):
            self._drop("commands_own_id_ignored", f"ignoring CMD with same SYS/COMP ({source[0]}/{source[1]}) ID")
            return
        if self._reject_left > 0:
            self._reject_left -= 1
            self._counters["commands_rejected_on_request"] += 1
            self._ack(msg.command, MAV.MAV_RESULT_TEMPORARILY_REJECTED, source)
            return
        if msg.command == MAV.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(_byte(msg.param1), _byte(msg.param2), _byte(msg.param3), now)
        elif msg.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(msg.param1, msg.param2, now)
        elif msg.command == MAV.MAV_CMD_NAV_LAND:
            self._enter(LAND)
            result = MAV.MAV_RESULT_ACCEPTED
        else:
            result = MAV.MAV_RESULT_UNSUPPORTED
        self._ack(msg.command, result, source)

    def _set_mode(self, base_mode: int, main: int, sub: int, now: float) -> int:
        if not base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            # Without custom modes PX4 reads AUTO as Mission and MANUAL_INPUT as a manual mode: neither can run here.
            wanted_unavailable = base_mode & (MAV.MAV_MODE_FLAG_AUTO_ENABLED | MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED if wanted_unavailable else MAV.MAV_RESULT_ACCEPTED
        wanted = Px4Mode(main, sub if main == mavutil.PX4_CUSTOM_MAIN_MODE_AUTO else 0)
        if wanted in (HOLD, LAND) or (wanted == OFFBOARD and self._offboard_available(now)):
            self._enter(wanted)
            return MAV.MAV_RESULT_ACCEPTED
        if wanted == OFFBOARD or main == mavutil.PX4_CUSTOM_MAIN_MODE_AUTO or main in _MANUAL_MAIN_MODES:
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED
        return MAV.MAV_RESULT_ACCEPTED  # PX4 leaves the mode alone for a main mode it does not know

    def _arm_disarm(self, param1: float, param2: float, now: float) -> int:
        action = _lround(param1)
        if action not in (0, 1):
            log.warning("Unsupported ARM_DISARM param: %.3f", param1)
            return MAV.MAV_RESULT_UNSUPPORTED
        forced = _lround(param2) == FORCED_ARM_DISARM
        if bool(action) == self._armed:
            return MAV.MAV_RESULT_ACCEPTED
        if not (forced or self._landed()):
            log.warning("%s denied: not landed", "Arming" if action else "Disarming")
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED
        if action:
            self._armed, self._armed_at, self._has_flown, self._landed_since = True, now, False, None
            if self._landed():
                self._home = self._position  # PX4's commander sets home again at each arming on the ground
            log.info("armed")
        else:
            self._disarm("command")
        return MAV.MAV_RESULT_ACCEPTED

    def _offboard_available(self, now: float) -> bool:
        if self._last_stream_at is None or self._stream_since is None or not self.config.local_position:
            return False
        if self.config.offboard_warmup_s == 0:
            return now - self._last_stream_at <= self.config.offboard_loss_s
        alive = now - self._last_stream_at <= 1.0 / self.config.offboard_min_rate_hz
        return alive and now - self._stream_since > self.config.offboard_warmup_s

    # ----------------------------------------------------------------- state changes and physics

    def _enter(self, mode: Px4Mode) -> None:
        if mode == self._mode:
            return
        log.info("mode %s", px4.mode_name(self._base_mode(), mode.custom_mode))
        self._mode = mode
        self._hold_point = self._position
        # PX4 uses only setpoints that arrive while in OFFBOARD: until the next one, hold where it is.
        self._setpoint = None

    def _disarm(self, why: str) -> None:
        self._armed = False
        self._landed_since = None
        log.info("disarmed (%s)", why)

    def _landed(self) -> bool:
        return self._position[2] >= self._ground_z - LANDED_MARGIN_M

    def _advance(self, dt: float, now: float) -> None:
        stream_at = self._last_stream_at
        if self._mode == OFFBOARD and stream_at is not None and now - stream_at > self.config.offboard_loss_s:
            self._counters["offboard_losses"] += 1
            log.warning("offboard setpoints lost for %.2f s: switching to Hold", now - stream_at)
            self._enter(HOLD)
        before = self._position
        if not self._armed:
            x, y, _ = self._position
            self._position = (x, y, self._ground_z)
        else:
            goal, velocity = self._goal()
            self._position = self._moved(goal, velocity, dt)
            self._check_landing(now)
        if dt > 0:
            self._velocity = tuple((a - b) / dt for a, b in zip(self._position, before, strict=True))

    def _goal(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Position goal and velocity command, NaN where not given."""
        hx, hy, hz = self._hold_point
        if self._mode == LAND:
            return (hx, hy, math.nan), (math.nan, math.nan, self.config.land_mps)
        if self._mode == OFFBOARD and self._setpoint is not None:
            return self._setpoint.position, self._setpoint.velocity
        return (hx, hy, hz), NAN3

    def _moved(
        self, goal: tuple[float, float, float], velocity: tuple[float, float, float], dt: float
    ) -> tuple[float, float, float]:
        x, y, z = self._position
        reach_xy, reach_z = self.config.speed_mps * dt, self.config.climb_mps * dt
        if math.isfinite(goal[0]) and math.isfinite(goal[1]):
            dx, dy = goal[0] - x, goal[1] - y
        elif math.isfinite(velocity[0]) and math.isfinite(velocity[1]):
            dx, dy = velocity[0] * dt, velocity[1] * dt
        else:
            dx = dy = 0.0
        distance = math.hypot(dx, dy)
        if distance > reach_xy:
            dx, dy = dx * reach_xy / distance, dy * reach_xy / distance
        if math.isfinite(goal[2]):
            dz = goal[2] - z
        elif math.isfinite(velocity[2]):
            dz = velocity[2] * dt
        else:
            dz = 0.0
        dz = max(-reach_z, min(reach_z, dz))
        return x + dx, y + dy, min(z + dz, self._ground_z)

    def _check_landing(self, now: float) -> None:
        if not self._landed():
            self._has_flown, self._landed_since = True, None
            return
        if self._landed_since is None:
            self._landed_since = now
        land_s, preflight_s = self.config.disarm_land_s, self.config.disarm_preflight_s
        if self._has_flown:
            if land_s > 0 and now - self._landed_since >= land_s:
                self._counters["auto_disarms"] += 1
                self._disarm("landed")
        elif preflight_s > 0 and now - self._armed_at >= preflight_s:
            self._counters["auto_disarms"] += 1
            self._disarm("no take-off after arming")

    # ----------------------------------------------------------------- output

    def _base_mode(self) -> int:
        armed = MAV.MAV_MODE_FLAG_SAFETY_ARMED if self._armed else 0
        return MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _AUTO_FLAGS | armed

    def _send_heartbeat(self, now: float) -> None:
        status = MAV.MAV_STATE_ACTIVE if self._armed else MAV.MAV_STATE_STANDBY
        self._conn.mav.heartbeat_send(
            MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, self._base_mode(), self._mode.custom_mode, status
        )

    def _send_position(self, now: float) -> None:
        if not self.config.local_position:
            return
        self._conn.mav.local_position_ned_send(px4.time_boot_ms(self._boot, now), *self._position, *self._velocity)

    def _landed_state(self) -> int:
        """MAV_LANDED_STATE as PX4's EXTENDED_SYS_STATE stream reports it."""
        if not self._armed or self._landed():
            return MAV.MAV_LANDED_STATE_ON_GROUND
        return MAV.MAV_LANDED_STATE_LANDING if self._mode == LAND else MAV.MAV_LANDED_STATE_IN_AIR

    def _send_extended_sys_state(self, now: float) -> None:
        self._conn.mav.extended_sys_state_send(MAV.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _send_home_position(self, now: float) -> None:
        if not self.config.local_position:
            return  # PX4 sends a home only once it is valid
        latitude, longitude, altitude = _offset_lla(self.config.origin_lla, self._home)
        self._conn.mav.home_position_send(
            round(latitude * 1e7), round(longitude * 1e7), round(altitude * 1e3), *self._home,
            (math.nan,) * 4, 0.0, 0.0, 0.0,
        )

    def _send_sys_status(self, now: float) -> None:
        healthy = _SENSORS if self.config.local_position else _SENSORS & ~_POSITION_SENSORS
        no_battery = (0xFFFF, -1, -1)  # voltage unknown, current and remaining unknown
        self._conn.mav.sys_status_send(_SENSORS, _SENSORS, healthy, 0, *no_battery, 0, 0, 0, 0, 0, 0)

    def _ack(self, command: int, result: int, source: tuple[int, int]) -> None:
        self._commands.append((command, result))
        if self._silent:
            return
        if self._conn.mavlink20():
            # MAVLink 2 acks name their requester, as PX4's do.
            self._conn.mav.command_ack_send(command, result, 0, 0, source[0], source[1])
        else:
            self._conn.mav.command_ack_send(command, result)

    def _drop(self, counter: str, message: str) -> None:
        self._counters[counter] += 1
        # Once at warning level per kind: a wrong stream repeats the same drop many times a second.
        log.log(logging.DEBUG if counter in self._warned else logging.WARNING, message)
        self._warned.add(counter)


def _offset_lla(origin: tuple[float, float, float], ned: tuple[float, float, float]) -> tuple[float, float, float]:
    """Latitude, longitude (degrees) and altitude (m) of a local NED point, on a sphere, near ``origin``."""
    latitude, longitude, altitude = origin
    north, east, down = ned
    dlat = math.degrees(north / EARTH_RADIUS_M)
    dlon = math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(latitude))))
    return latitude + dlat, longitude + dlon, altitude - down


def _masked(values: tuple[float, float, float], mask: int, bits: tuple[int, int, int]) -> tuple[float, float, float]:
    """The vector with NaN on each axis whose IGNORE bit is set in the type mask."""
    return tuple(math.nan if mask & bit else float(v) for v, bit in zip(values, bits, strict=True))


def _any_finite(values: tuple[float, float, float]) -> bool:
    return any(math.isfinite(v) for v in values)


def _lround(value: float) -> int | None:
    """C's lroundf (halves away from zero); None for NaN or infinity."""
    if not math.isfinite(value):
        return None
    return int(math.copysign(math.floor(abs(value) + 0.5), value))


def _byte(value: float) -> int:
    """A float command parameter cast to uint8 as PX4 does; NaN or infinity reads as 0."""
    return int(value) & 0xFF if math.isfinite(value) else 0
