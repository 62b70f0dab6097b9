"""The MAVLink gateway: one UAV's discrete actions flown by PX4 as offboard position setpoints.

The action side is transport-agnostic: whoever carries the agent's actions (the Zenoh layer, a test) calls
``Gateway.on_action(step, action)``, and telemetry leaves through the ``on_telemetry`` callback.

Axes. The world is x east (the cameras' forward), y north, z up; PX4's local frame is north, east, down (NED).
So NED north = world y, NED east = world x, NED down = -world z, and each action moves the target by:

    action   world (x, y, z)     local NED (north, east, down)
    up       (0, 0, +1.6)        (0, 0, -1.6)
    down     (0, 0, -1.6)        (0, 0, +1.6)
    front    (+4, 0, 0)          (0, +4, 0)
    back     (-4, 0, 0)          (0, -4, 0)
    left     (0, +4, 0)          (+4, 0, 0)
    right    (0, -4, 0)          (-4, 0, 0)
    hover    (0, 0, 0)           (0, 0, 0)

The yaw stays fixed at 90 degrees (facing east, the world's forward), so the onboard camera looks where the
world's camera looks; with ``hold_yaw=False`` the setpoints carry position only and PX4 keeps its own yaw.

Start-up: wait for the autopilot's HEARTBEAT (the gateway's own, 1 Hz as an onboard controller, goes out from the
start, so an autopilot that listens, ``udpin:``, learns where to answer); wait for LOCAL_POSITION_NED; stream
the current position for ``prestream_s`` (PX4 wants more than 1 s of setpoints first); DO_SET_MODE OFFBOARD; arm;
climb ``mission_altitude_m``; then follow actions. Every target is absolute (``MAV_FRAME_LOCAL_NED``: PX4 drops the
offset frames), clamped into the geofence, and re-sent at ``setpoint_hz`` whatever the agent does.

Failsafes: no action for ``action_timeout_s``: hold (the last target keeps streaming); for ``land_after_s``:
NAV_LAND; autopilot HEARTBEAT silent for ``link_lost_s``: stop sending anything and report ``link_lost``. A
HEARTBEAT in flight whose custom mode is not OFFBOARD (PX4 left it: setpoints lost for ``COM_OF_LOSS_T``, a pilot,
a failsafe) is reported (``offboard_lost``, the ``offboard_losses`` counter) and handled as ``offboard_lost`` says:
ask for OFFBOARD again while the setpoint stream is current (bounded, then land), switch to Hold, or land.

Episodes: ``uav_done(episode)`` (the world ended this UAV's episode) holds where it is, without the no-action
landing, until the episode ends for every UAV; ``return_to_start(episode)`` retraces the targets flown since the
last start in reverse (each leg is a leg already flown, loops cut out), one waypoint per ``return_step_s`` and only
once the vehicle reached the previous one, then reports ``returned`` and waits there for the next episode's actions.

Stopping: ``run(stop, abort)`` lands when ``stop`` is set (NAV_LAND, then waits for the disarm up to
``land_timeout_s``); setting ``abort`` as well stops at once.
"""

from __future__ import annotations

import logging
import math
import numbers
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink import mavutil

from deploy import px4
from deploy.gateway_config import (
    COUNTERS,
    FINAL_STATUSES,
    IN_AIR_STATUSES,
    GatewayConfig,
    GatewayError,
    Telemetry,
    Vector,
    ned_to_world,
    world_to_ned,
)
from deploy.px4 import HOLD, MAV, OFFBOARD, Px4Mode
from swarm.fabric.actions import ACTION_NAMES

log = logging.getLogger(__name__)

HOLD_YAW_RAD = math.pi / 2
"""Yaw held in flight: east, the world's forward (+x)."""
READ_POLL_S = 0.1
"""Longest the reader blocks before it looks at the stop flag again."""
STOP_POLL_S = 0.2
"""Longest ``run()`` waits before it looks at its stop event again."""
OFFBOARD_SETTLE_S = 0.2
"""After OFFBOARD is accepted, HEARTBEATs older than this may still show the previous mode; they are not a loss."""
STREAM_CURRENT_PERIODS = 3
"""The setpoint stream is current when the last setpoint went out less than this many periods ago."""



class Gateway:
    """MAVLink side of one UAV's gateway; ``start()`` flies it to the mission altitude, then ``on_action`` steers."""

    def __init__(self, config: GatewayConfig, on_telemetry: Callable[[Telemetry], None] | None = None) -> None:
        self.config = config
        self._on_telemetry = on_telemetry
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._command_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._acks: queue.Queue[tuple[int, int]] = queue.Queue()
        self._conn: Any = None
        self._boot = time.monotonic()
        self._status = "starting"
        self._error: str | None = None
        self._autopilot: tuple[int, int] | None = None
        self._other_autopilots: set[int] = set()
        """System ids of the autopilots heard that are not this gateway's (a link shared by several vehicles)."""
        self._autopilot_kind = 0
        self._armed = False
        self._mode = ""
        self._last_heartbeat_at: float | None = None
        self._custom_mode: int | None = None
        self._offboard_since = math.inf
        self._offboard_lost = False
        self._last_setpoint_at: float | None = None
        self._waypoints: list[Vector] = []
        self._route: list[Vector] = []
        self._route_next_at = 0.0
        self._return_episode: int | None = None
        self._returned_episode: int | None = None
        self._waiting_since = 0.0
        self._position: Vector | None = None
        self._home: Vector | None = None
        self._target: Vector | None = None
        self._streaming = False
        self._sending = True
        self._quiet_since = 0.0
        self._last_step: int | None = None
        self._counters = dict.fromkeys(COUNTERS, 0)
        self._callback_failed_once = False

    # ----------------------------------------------------------------- life cycle

    def start(self) -> None:
        """Open the link and run the start-up sequence up to the mission altitude; GatewayError if it cannot."""
        if self._conn is not None:
            raise RuntimeError("the gateway is already started")
        cfg = self.config
        try:
            self._conn = mavutil.mavlink_connection(
                cfg.mavlink_url, baud=cfg.baud, source_system=cfg.sysid, source_component=cfg.compid
            )
        except (OSError, ValueError) as exc:
            raise GatewayError(f"cannot open the MAVLink link {cfg.mavlink_url!r}: {exc}") from exc
        for name, target in (("read", self._read_loop), ("stream", self._stream_loop), ("watch", self._watch_loop)):
            thread = threading.Thread(target=target, name=f"gateway-{cfg.uav}-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        try:
            self._start_up()
        except GatewayError as exc:
            with self._changed:
                if self._status not in FINAL_STATUSES:
                    self._status, self._error = "failed", str(exc)
            log.error("gateway %d: %s", cfg.uav, exc)
            self._shut_down()
            raise

    def run(self, stop: threading.Event, abort: threading.Event | None = None) -> Telemetry:
        """``start()``, then fly until landed, link lost or failed, or until ``stop`` is set: then land and wait for
        the disarm (``land_and_wait``), unless ``abort`` is set too; then ``stop()``.
        The last telemetry; GatewayError if the start-up fails."""
        try:
            self.start()
            while self.wait_until_done(timeout=STOP_POLL_S) not in FINAL_STATUSES and not stop.is_set():
                continue
            if stop.is_set() and not (abort is not None and abort.is_set()):
                self.land_and_wait(abort)
        finally:
            self.stop()
        return self.telemetry()

    def land_and_wait(self, abort: threading.Event | None = None) -> str:
        """Land if in the air, then wait until landed and disarmed, up to ``land_timeout_s`` or until ``abort`` is
        set; the status then."""
        with self._lock:
            in_air = self._status in IN_AIR_STATUSES
        if in_air:
            log.info("gateway %d: stopping: landing first", self.config.uav)
            try:
                self.land()
            except GatewayError as exc:
                log.error("gateway %d: %s", self.config.uav, exc)
        deadline = time.monotonic() + self.config.land_timeout_s
        with self._changed:
            while self._status == "landing" and not (abort is not None and abort.is_set()):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    log.error("gateway %d: not disarmed %g s after landing: stopping anyway", self.config.uav,
                              self.config.land_timeout_s)
                    break
                self._changed.wait(min(remaining, STOP_POLL_S))
            return self._status

    def stop(self) -> None:
        """Stop the threads and close the link, without landing (PX4 then holds after COM_OF_LOSS_T); idempotent."""
        with self._changed:
            if self._status not in FINAL_STATUSES:
                self._status = "stopped"
            self._changed.notify_all()
        self._shut_down()

    def __enter__(self) -> Gateway:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def wait_until_done(self, timeout: float | None = None) -> str:
        """Block until the gateway has landed, lost its link, failed or been stopped; the status (or the current one
        when ``timeout`` runs out)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._changed:
            while self._status not in FINAL_STATUSES:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    break
                self._changed.wait(remaining)
            return self._status

    # ----------------------------------------------------------------- the action side

    def on_action(self, step: object, action: object) -> bool:
        """Move the target by one discrete action (0 up .. 6 hover) for ``step``; False if dropped (and counted)."""
        if not (_is_int(action) and 0 <= action < len(ACTION_NAMES) and _is_int(step) and step >= 0):
            with self._lock:
                self._counters["actions_bad"] += 1
            log.debug("gateway %d: dropped bad action %r for step %r", self.config.uav, action, step)
            return False
        with self._changed:
            if self._status not in ("flying", "hold", "returned") or self._target is None:
                self._counters["actions_not_flying"] += 1
                return False
            delta = self.config.action_deltas_ned[int(action)]
            self._set_target(tuple(t + d for t, d in zip(self._target, delta, strict=True)))
            self._waypoints.append(self._target)
            if self._status == "hold":
                log.info("gateway %d: actions again, leaving hold", self.config.uav)
            elif self._status == "returned":
                log.info("gateway %d: actions again after the return: a new episode", self.config.uav)
            self._status = "flying"
            self._quiet_since = time.monotonic()
            self._last_step = int(step)
            self._counters["actions_applied"] += 1
            self._changed.notify_all()
        return True

    def land(self) -> None:
        """Command NAV_LAND now and stop streaming once PX4 accepts; GatewayError if it does not."""
        with self._lock:
            if self._status not in IN_AIR_STATUSES:
                raise GatewayError(f"cannot land while {self._status}")
            # From now on a HEARTBEAT in AUTO.LAND is the landing asked for, not OFFBOARD lost.
            self._offboard_since = math.inf
        try:
            self._command(MAV.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, 0, 0, 0, what="NAV_LAND")
        except GatewayError:
            with self._lock:
                if not self._offboard_lost:
                    self._offboard_since = time.monotonic() + OFFBOARD_SETTLE_S
            raise
        with self._changed:
            self._counters["landings_commanded"] += 1
            self._streaming = False
            if self._status in IN_AIR_STATUSES:
                self._status = "landing"
            self._changed.notify_all()

    def uav_done(self, episode: int) -> bool:
        """The world ended this UAV's episode: hold (ignoring actions) until ``return_to_start``, however long the
        other UAVs fly, up to ``return_wait_s``. False if not flying under the gateway's control."""
        with self._changed:
            if self._status == "done":
                return True
            if self._status not in ("flying", "hold"):
                return False
            self._status, self._waiting_since = "done", time.monotonic()
            log.info("gateway %d: its episode %d is over: holding until every UAV's is", self.config.uav, episode)
            self._changed.notify_all()
        return True

    def return_to_start(self, episode: int) -> bool:
        """Retrace this episode's flown targets back to its start (see the module's docstring); non-blocking.
        False if the vehicle is not flying under the gateway's control (or already returned for ``episode``)."""
        with self._changed:
            if self._status == "returning" or self._returned_episode == episode:
                return self._return_episode == episode or self._returned_episode == episode
            if self._status not in ("flying", "hold", "done", "returned") or not self._waypoints:
                log.warning("gateway %d: cannot return to the start while %s", self.config.uav, self._status)
                return False
            self._route = retrace_route(self._waypoints)
            self._status, self._return_episode = "returning", episode
            self._route_next_at = time.monotonic()
            self._counters["returns"] += 1
            log.info("gateway %d: episode %d over: retracing %d waypoints to the start", self.config.uav, episode,
                     len(self._route))
            self._changed.notify_all()
        return True

    def telemetry(self) -> Telemetry:
        with self._lock:
            offset = None
            if self._position is not None and self._home is not None:
                offset = ned_to_world(tuple(p - h for p, h in zip(self._position, self._home, strict=True)))
            return Telemetry(
                uav=self.config.uav,
                status=self._status,
                armed=self._armed,
                mode=self._mode,
                position_ned_m=self._position,
                target_ned_m=self._target,
                offset_world_m=offset,
                last_step=self._last_step,
                offboard_lost=self._offboard_lost,
                returned_episode=self._returned_episode,
                counters=dict(self._counters),
                error=self._error,
            )

    # ----------------------------------------------------------------- start-up

    def _start_up(self) -> None:
        cfg = self.config
        try:
            self._wait(
                lambda: self._autopilot is not None,
                cfg.connect_timeout_s,
                f"no autopilot HEARTBEAT on {cfg.mavlink_url} within {cfg.connect_timeout_s:g} s",
            )
        except GatewayError as exc:
            with self._lock:
                others = sorted(self._other_autopilots)
            if others and self._status not in FINAL_STATUSES:
                raise GatewayError(
                    f"no HEARTBEAT from autopilot system {cfg.autopilot_sysid} on {cfg.mavlink_url} within "
                    f"{cfg.connect_timeout_s:g} s, only from system(s) {', '.join(map(str, others))}: give "
                    "--target-sysid (PX4's MAV_SYS_ID; SITL instance i has i+1)"
                ) from exc
            raise
        with self._lock:
            autopilot, kind = self._autopilot, self._autopilot_kind
        if kind != MAV.MAV_AUTOPILOT_PX4:
            name = MAV.enums["MAV_AUTOPILOT"][kind].name if kind in MAV.enums["MAV_AUTOPILOT"] else str(kind)
            raise GatewayError(f"the autopilot {autopilot[0]}/{autopilot[1]} is {name}, not PX4: only PX4 is supported")
        if autopilot == (cfg.sysid, cfg.compid):
            raise GatewayError(f"the autopilot uses the gateway's own ids {cfg.sysid}/{cfg.compid}: change --sysid")
        log.info("gateway %d: autopilot %d/%d heard", cfg.uav, *autopilot)
        try:
            self._wait(lambda: self._position is not None, cfg.connect_timeout_s, "no local position")
        except GatewayError as exc:
            if self._status in FINAL_STATUSES:
                raise
            with self._lock:
                invalid = self._counters["positions_invalid"]
            heard = (
                f"{invalid} LOCAL_POSITION_NED without a valid estimate (NaN)"
                if invalid
                else "no LOCAL_POSITION_NED"
            )
            raise GatewayError(
                f"{heard} from the autopilot within {cfg.connect_timeout_s:g} s: PX4 has no local position estimate. "
                "On a bench Pixhawk, enable PX4's simulation in hardware (SIH: SYS_AUTOSTART 1100 for a quadrotor X, "
                "SYS_HITL 2 on recent PX4, then reboot), which simulates its own sensors and estimates a position; "
                "classic HITL (SYS_HITL 1) waits for HIL_SENSOR/HIL_GPS from an external simulator, which this "
                "project does not provide. In flight it needs GPS or another position source; and the link must "
                "stream LOCAL_POSITION_NED (MAVLink mode onboard, or MAV_CMD_SET_MESSAGE_INTERVAL)."
            ) from exc
        with self._changed:
            self._home = self._position
            self._set_target(self._home)
            self._streaming = True
        self._wait(lambda: False, cfg.prestream_s)
        # Only the custom-mode flag in param1: PX4 reads no other bit now, and older releases also took its armed
        # and HIL bits as requests, which must not change here.
        self._command(
            MAV.MAV_CMD_DO_SET_MODE,
            MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            OFFBOARD.main,
            OFFBOARD.sub,
            what="DO_SET_MODE OFFBOARD",
        )
        with self._lock:
            self._offboard_since = time.monotonic() + OFFBOARD_SETTLE_S
        self._command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arm (COMPONENT_ARM_DISARM 1)")
        with self._changed:
            climb = world_to_ned((0.0, 0.0, cfg.mission_altitude_m))
            self._set_target(tuple(h + c for h, c in zip(self._home, climb, strict=True)))
        self._wait(
            lambda: math.dist(self._position, self._target) <= cfg.arrival_tolerance_m,
            cfg.climb_timeout_s,
            f"did not reach the mission altitude ({cfg.mission_altitude_m:g} m) within {cfg.climb_timeout_s:g} s",
        )
        with self._changed:
            self._status = "flying"
            self._quiet_since = time.monotonic()
            self._waypoints = [self._target]
            self._changed.notify_all()
        log.info("gateway %d: at %g m in OFFBOARD, following actions", cfg.uav, cfg.mission_altitude_m)

    def _wait(self, predicate: Callable[[], bool], timeout: float, failure: str | None = None) -> None:
        """Wait, holding the lock between checks, until ``predicate()``; on timeout raise ``failure`` (or return if
        None); raise at once if the link is lost or the gateway stopped."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while not predicate():
                if self._status in FINAL_STATUSES:
                    raise GatewayError(self._error or f"gateway {self._status}")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    if failure is None:
                        return
                    raise GatewayError(failure)
                self._changed.wait(remaining)

    # ----------------------------------------------------------------- commands

    def _command(self, command: int, *params: float, what: str) -> None:
        """Send COMMAND_LONG and wait for its ACK, resending on timeout or TEMPORARILY_REJECTED up to
        ``command_retries`` times; GatewayError on any other result or when the tries run out."""
        cfg = self.config
        params7 = (tuple(float(p) for p in params) + (0.0,) * 7)[:7]
        tries = 1 + cfg.command_retries
        with self._command_lock:
            last = ""
            for attempt in range(tries):
                with self._lock:
                    if self._status in FINAL_STATUSES:
                        raise GatewayError(f"{what}: {self._error or 'gateway ' + self._status}")
                    target = self._autopilot
                _drain(self._acks)
                with self._send_lock:
                    # The confirmation field counts resends, as the MAVLink command protocol asks.
                    self._conn.mav.command_long_send(target[0], target[1], command, min(attempt, 255), *params7)
                result = self._await_ack(command)
                if result == MAV.MAV_RESULT_ACCEPTED:
                    log.info("gateway %d: %s accepted", cfg.uav, what)
                    return
                if result is None:
                    with self._lock:
                        self._counters["ack_timeouts"] += 1
                    last = f"no COMMAND_ACK within {cfg.ack_timeout_s:g} s"
                elif result == MAV.MAV_RESULT_TEMPORARILY_REJECTED:
                    last = px4.result_name(result)
                else:
                    raise GatewayError(f"{what} refused by the autopilot: {px4.result_name(result)}")
                if attempt + 1 < tries:
                    with self._lock:
                        self._counters["command_retries"] += 1
                    log.warning("gateway %d: %s: %s, trying again (%d/%d)", cfg.uav, what, last, attempt + 2, tries)
                    if result is not None:
                        self._wait(lambda: False, cfg.retry_delay_s)
            raise GatewayError(f"{what} failed after {tries} tries: {last}")

    def _await_ack(self, command: int) -> int | None:
        deadline = time.monotonic() + self.config.ack_timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                acked, result = self._acks.get(timeout=remaining)
            except queue.Empty:
                return None
            if acked != command:
                continue
            if result == MAV.MAV_RESULT_IN_PROGRESS:
                deadline = time.monotonic() + self.config.ack_timeout_s
                continue
            return result
        return None

    # ----------------------------------------------------------------- targets

    def _set_target(self, ned: Vector) -> None:
        """Make ``ned`` the streamed target, clamped into the geofence (caller holds the lock)."""
        lo = tuple(h + m for h, m in zip(self._home, self.config.geofence_min_ned_m, strict=True))
        hi = tuple(h + m for h, m in zip(self._home, self.config.geofence_max_ned_m, strict=True))
        clamped = tuple(min(max(v, a), b) for v, a, b in zip(ned, lo, hi, strict=True))
        if clamped != tuple(ned):
            self._counters["geofence_clamped"] += 1
            log.warning("gateway %d: target %s is outside the geofence: clamped to %s", self.config.uav, ned, clamped)
        self._target = clamped

    # ----------------------------------------------------------------- threads

    def _read_loop(self) -> None:
        conn = self._conn
        kinds = ["HEARTBEAT", "LOCAL_POSITION_NED", "COMMAND_ACK"]
        while not self._stop.is_set():
            try:
                msg = conn.recv_match(type=kinds, blocking=True, timeout=READ_POLL_S)
            except OSError as exc:
                self._lose_link(f"MAVLink link error: {exc}")
                return
            if msg is not None:
                self._on_message(msg, conn)

    def _on_message(self, msg: Any, conn: Any) -> None:
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = msg.get_type()
        with self._changed:
            if kind == "HEARTBEAT":
                if self._autopilot is None and self._is_autopilot(msg, source, conn):
                    self._autopilot = source
                if source != self._autopilot:
                    return
                self._autopilot_kind = msg.autopilot
                self._armed = bool(msg.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
                self._mode = px4.mode_name(msg.base_mode, msg.custom_mode)
                self._custom_mode = msg.custom_mode
                self._last_heartbeat_at = time.monotonic()
            elif source != self._autopilot:
                return
            elif kind == "LOCAL_POSITION_NED":
                position = (msg.x, msg.y, msg.z)
                if all(math.isfinite(v) for v in position):
                    self._position = position
                else:
                    # No estimate yet: a NaN home or target would make every setpoint invalid to PX4.
                    self._counters["positions_invalid"] += 1
            elif self._ack_is_ours(msg):
                self._acks.put((msg.command, msg.result))
            self._changed.notify_all()

    def _ack_is_ours(self, msg: Any) -> bool:
        """A MAVLink 2 ack names its requester (system and component): one meant for another gateway on the link
        (a PX4 acks FAILED every command addressed to another system) is not ours. A MAVLink 1 ack names nobody."""
        target = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
        if target == (0, 0):
            return True
        return target[0] in (0, self.config.sysid) and target[1] in (0, self.config.compid)

    def _is_autopilot(self, msg: Any, source: tuple[int, int], conn: Any) -> bool:
        cfg = self.config
        if not conn.probably_vehicle_heartbeat(msg) or source[1] != cfg.autopilot_compid:
            return False
        if cfg.autopilot_sysid in (0, source[0]):
            return True
        self._other_autopilots.add(source[0])
        return False

    def _stream_loop(self) -> None:
        cfg = self.config
        period_setpoint, period_heartbeat = 1.0 / cfg.setpoint_hz, 1.0 / cfg.heartbeat_hz
        next_setpoint = next_heartbeat = time.monotonic()
        while not self._stop.wait(max(0.0, min(next_setpoint, next_heartbeat) - time.monotonic())):
            now = time.monotonic()
            with self._lock:
                sending, autopilot = self._sending, self._autopilot
                target = self._target if self._streaming else None
            if now >= next_heartbeat:
                if sending:
                    self._send_heartbeat()
                next_heartbeat = px4.next_tick(next_heartbeat, period_heartbeat, now)
            if now >= next_setpoint:
                if sending and target is not None and autopilot is not None:
                    self._send_setpoint(autopilot, target, now)
                next_setpoint = px4.next_tick(next_setpoint, period_setpoint, now)

    def _send_heartbeat(self) -> None:
        with self._send_lock:
            self._conn.mav.heartbeat_send(
                MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID, 0, 0, MAV.MAV_STATE_ACTIVE
            )

    def _send_setpoint(self, autopilot: tuple[int, int], target: Vector, now: float) -> None:
        yaw = HOLD_YAW_RAD if self.config.hold_yaw else 0.0
        boot_ms = px4.time_boot_ms(self._boot, now)
        unused = (0.0, 0.0, 0.0)  # velocity and acceleration: the type mask tells PX4 to ignore them
        with self._send_lock:
            self._conn.mav.set_position_target_local_ned_send(
                boot_ms, *autopilot, MAV.MAV_FRAME_LOCAL_NED, self.config.type_mask, *target, *unused, *unused, yaw, 0.0
            )
        with self._lock:
            self._counters["setpoints_sent"] += 1
            self._last_setpoint_at = now

    def _watch_loop(self) -> None:
        cfg = self.config
        while not self._stop.wait(1.0 / cfg.telemetry_hz):
            now = time.monotonic()
            land_reason = offboard_lost = None
            with self._changed:
                heard = self._last_heartbeat_at
                if self._status not in FINAL_STATUSES and heard is not None and now - heard > cfg.link_lost_s:
                    self._lose_link_locked(f"autopilot HEARTBEAT lost for {now - heard:.1f} s: stopped sending")
                elif self._left_offboard_locked():
                    offboard_lost = self._mode or f"custom mode {self._custom_mode}"
                elif self._status in ("flying", "hold"):
                    quiet = now - self._quiet_since
                    if quiet > cfg.land_after_s:
                        land_reason = f"no action for {quiet:.1f} s"
                    elif self._status == "flying" and quiet > cfg.action_timeout_s:
                        self._status = "hold"
                        self._counters["holds"] += 1
                        log.warning("gateway %d: no action for %.1f s: holding", cfg.uav, quiet)
                        self._changed.notify_all()
                elif self._status == "returning":
                    self._retrace_locked(now)
                elif self._status in ("done", "returned") and now - self._waiting_since > cfg.return_wait_s:
                    land_reason = f"no next episode after {now - self._waiting_since:.0f} s"
                elif self._status == "landing" and not self._armed:
                    self._status = "landed"
                    log.info("gateway %d: landed and disarmed", cfg.uav)
                    self._changed.notify_all()
            if offboard_lost is not None:
                self._on_offboard_lost(offboard_lost)
            if land_reason is not None:
                self._failsafe_land(land_reason)
            self._publish()

    def _left_offboard_locked(self) -> bool:
        """A HEARTBEAT heard in flight, after OFFBOARD was last accepted, shows another mode."""
        if self._status not in IN_AIR_STATUSES or self._status == "autopilot_hold" or self._custom_mode is None:
            return False
        if self._last_heartbeat_at is None or self._last_heartbeat_at < self._offboard_since:
            return False
        return Px4Mode.from_custom_mode(self._custom_mode) != OFFBOARD

    def _on_offboard_lost(self, mode: str) -> None:
        cfg = self.config
        with self._changed:
            self._offboard_lost = True
            self._offboard_since = math.inf  # one loss at a time: no new one until OFFBOARD is back
            self._counters["offboard_losses"] += 1
            self._error = f"the autopilot left OFFBOARD for {mode}"
            self._changed.notify_all()
        log.warning("gateway %d: the autopilot left OFFBOARD for %s (%s)", cfg.uav, mode, cfg.offboard_lost)
        self._publish()
        if cfg.offboard_lost == "land":
            self._failsafe_land(f"OFFBOARD lost ({mode})")
            return
        if cfg.offboard_lost == "hold":
            try:
                self._command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD.main, HOLD.sub,
                              what="DO_SET_MODE Hold")
            except GatewayError as exc:
                log.error("gateway %d: %s", cfg.uav, exc)
            with self._changed:
                if self._status in IN_AIR_STATUSES:
                    self._status = "autopilot_hold"
                self._changed.notify_all()
            return
        for attempt in range(cfg.offboard_retries):
            try:
                # PX4 takes OFFBOARD only while setpoints arrive: after a stall, wait for the stream to be current.
                self._wait(self._stream_current_locked, STREAM_CURRENT_PERIODS / cfg.setpoint_hz + cfg.ack_timeout_s)
                with self._lock:
                    self._counters["offboard_requests"] += 1
                self._command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, OFFBOARD.main,
                              OFFBOARD.sub, what=f"DO_SET_MODE OFFBOARD again ({attempt + 1}/{cfg.offboard_retries})")
            except GatewayError as exc:
                with self._lock:
                    if self._status not in IN_AIR_STATUSES:
                        return
                log.warning("gateway %d: %s", cfg.uav, exc)
                continue
            with self._changed:
                self._offboard_lost, self._error = False, None
                self._offboard_since = time.monotonic() + OFFBOARD_SETTLE_S
                self._changed.notify_all()
            log.info("gateway %d: back in OFFBOARD", cfg.uav)
            return
        self._failsafe_land(f"OFFBOARD not regained after {cfg.offboard_retries} requests")

    def _stream_current_locked(self) -> bool:
        at = self._last_setpoint_at
        recent = at is not None and time.monotonic() - at < STREAM_CURRENT_PERIODS / self.config.setpoint_hz
        return self._streaming and self._sending and recent

    def _retrace_locked(self, now: float) -> None:
        """One pacing step of the return: the next waypoint once the last one is reached and its time has come."""
        cfg = self.config
        if self._position is None or math.dist(self._position, self._target) > cfg.arrival_tolerance_m:
            return
        if self._route:
            if now >= self._route_next_at:
                self._set_target(self._route.pop(0))
                self._route_next_at = now + cfg.return_step_s
            return
        self._status, self._returned_episode, self._waiting_since = "returned", self._return_episode, now
        self._waypoints = [self._target]
        log.info("gateway %d: back at the start after episode %s", cfg.uav, self._return_episode)
        self._changed.notify_all()

    def _failsafe_land(self, reason: str) -> None:
        log.warning("gateway %d: %s: landing", self.config.uav, reason)
        try:
            self.land()
        except GatewayError as exc:
            with self._changed:
                self._error = str(exc)
                # Keep holding, and try again after another land_after_s.
                self._quiet_since = time.monotonic()
            log.error("gateway %d: %s", self.config.uav, exc)

    def _publish(self) -> None:
        if self._on_telemetry is None:
            return
        try:
            self._on_telemetry(self.telemetry())
        except Exception:
            with self._lock:
                self._counters["telemetry_callback_errors"] += 1
            # The failsafes must outlive a broken publisher; its traceback once is enough.
            if not self._callback_failed_once:
                self._callback_failed_once = True
                log.exception("gateway %d: telemetry callback failed", self.config.uav)

    def _lose_link(self, why: str) -> None:
        with self._changed:
            self._lose_link_locked(why)

    def _lose_link_locked(self, why: str) -> None:
        if self._status in FINAL_STATUSES:
            return
        self._status, self._error, self._sending = "link_lost", why, False
        self._counters["link_losses"] += 1
        log.error("gateway %d: %s", self.config.uav, why)
        self._changed.notify_all()

    def _shut_down(self) -> None:
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=5.0)
        self._threads.clear()
        if self._conn is not None:
            self._conn.close()


def retrace_route(waypoints: Sequence[Vector]) -> list[Vector]:
    """The points to fly, in order, from the last waypoint back to the first along the path they trace, with its
    loops cut out: every leg of the route is a leg of the path flown backwards (so it crosses nothing the path did
    not). Empty when the last waypoint is the first."""
    keys = [tuple(round(v, 2) for v in p) for p in waypoints]
    first: dict[tuple[float, ...], int] = {}
    for i, key in enumerate(keys):
        first.setdefault(key, i)
    route: list[Vector] = []
    k = len(waypoints) - 1
    while k > 0:
        k = first[keys[k]] - 1
        if k >= 0:
            route.append(tuple(waypoints[k]))
    return route


def _is_int(value: object) -> bool:
    """An integer (numpy's included) and not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _drain(acks: queue.Queue) -> None:
    """Forget acks that came after their command's wait ended."""
    while True:
        try:
            acks.get_nowait()
        except queue.Empty:
            return
