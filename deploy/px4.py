"""PX4's MAVLink conventions, shared by the gateway and the emulator.

Every number comes from pymavlink (``mavutil.mavlink`` and its ``PX4_CUSTOM_*`` constants); PX4's source
gives their meaning:

- ``HEARTBEAT.custom_mode`` is PX4's ``union px4_custom_mode {uint16 reserved; uint8 main_mode; uint8 sub_mode}``,
  so ``custom_mode = (main << 16) | (sub << 24)``; pymavlink's ``interpret_px4_mode`` decodes it the same way.
- ``MAV_CMD_DO_SET_MODE`` takes ``param1 = base_mode`` (custom modes are used only with
  ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``), ``param2 = main mode``, ``param3 = sub mode``.
- ``SET_POSITION_TARGET_LOCAL_NED.type_mask`` bits say what to ignore; PX4 reads only the frames
  ``MAV_FRAME_LOCAL_NED`` and ``MAV_FRAME_BODY_NED`` (in BODY_NED it drops the position).
- Streams (heartbeats, setpoints, positions) go out on a fixed schedule, stamped with ``time_boot_ms``.
"""

from __future__ import annotations

from typing import NamedTuple

from pymavlink import mavutil

MAV = mavutil.mavlink


class Px4Mode(NamedTuple):
    """A PX4 flight mode as its custom (main, sub) pair."""

    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        """The HEARTBEAT.custom_mode of this mode."""
        return (self.main << 16) | (self.sub << 24)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode:
        return cls((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


OFFBOARD = Px4Mode(mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD)
HOLD = Px4Mode(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER)
LAND = Px4Mode(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND)

_IGNORE_VELOCITY = (
    MAV.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | MAV.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | MAV.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
_IGNORE_ACCELERATION = (
    MAV.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | MAV.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | MAV.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
TYPE_MASK_POSITION_YAW = _IGNORE_VELOCITY | _IGNORE_ACCELERATION | MAV.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
"""Use x, y, z and yaw; ignore velocity, acceleration and yaw rate (2552)."""
TYPE_MASK_POSITION = TYPE_MASK_POSITION_YAW | MAV.POSITION_TARGET_TYPEMASK_YAW_IGNORE
"""Use x, y, z only (3576)."""


def mode_name(base_mode: int, custom_mode: int) -> str:
    """pymavlink's name of a PX4 mode ('OFFBOARD', 'LOITER', 'LAND', ...)."""
    return mavutil.interpret_px4_mode(base_mode, custom_mode)


def result_name(result: int) -> str:
    """'MAV_RESULT_ACCEPTED' and so on, or the number when pymavlink does not know it."""
    entry = MAV.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"


def time_boot_ms(boot: float, now: float) -> int:
    """Milliseconds since ``boot`` (both ``time.monotonic()``), wrapped to MAVLink's uint32."""
    return int((now - boot) * 1000) & 0xFFFFFFFF


def next_tick(scheduled: float, period: float, now: float) -> float:
    """The next time on a fixed schedule; after a stall it restarts from now instead of sending a burst."""
    scheduled += period
    return scheduled if scheduled > now else now + period
