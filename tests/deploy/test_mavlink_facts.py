"""The MAVLink and PX4 numbers the deploy code relies on, checked against pymavlink; the world/NED axis mapping;
and the folder's rule: nothing in deploy/ imports pybullet (nor the world, which does)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from deploy import px4
from deploy.gateway_config import GatewayConfig, action_deltas_world, ned_to_world, world_to_ned
from deploy.px4 import HOLD, LAND, OFFBOARD, Px4Mode
from swarm.fabric.actions import ACTION_NAMES

MAV = mavutil.mavlink
DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_standard_mavlink_numbers():
    # The values PROTOCOLS.md marks [STD], read from pymavlink rather than trusted.
    assert (MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_CMD_COMPONENT_ARM_DISARM) == (176, 400)
    assert (MAV.MAV_CMD_NAV_LAND, MAV.MAV_CMD_NAV_TAKEOFF) == (21, 22)
    results = ("ACCEPTED", "TEMPORARILY_REJECTED", "DENIED", "UNSUPPORTED", "FAILED", "IN_PROGRESS")
    assert [getattr(MAV, f"MAV_RESULT_{name}") for name in results] == [0, 1, 2, 3, 4, 5]
    assert px4.result_name(1) == "MAV_RESULT_TEMPORARILY_REJECTED"
    frames = ("LOCAL_NED", "LOCAL_OFFSET_NED", "BODY_NED", "BODY_OFFSET_NED")
    assert [getattr(MAV, f"MAV_FRAME_{name}") for name in frames] == [1, 7, 8, 9]
    assert (MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV.MAV_MODE_FLAG_SAFETY_ARMED) == (1, 128)
    assert MAV.MAV_COMP_ID_ONBOARD_COMPUTER == GatewayConfig().compid == 191
    bits = ("X_IGNORE", "Y_IGNORE", "Z_IGNORE", "VX_IGNORE", "VY_IGNORE", "VZ_IGNORE", "AX_IGNORE", "AY_IGNORE")
    bits += ("AZ_IGNORE", "FORCE_SET", "YAW_IGNORE", "YAW_RATE_IGNORE")
    assert [getattr(MAV, f"POSITION_TARGET_TYPEMASK_{b}") for b in bits] == [2**i for i in range(12)]


def test_px4_custom_modes_and_type_masks():
    assert [tuple(m) for m in (OFFBOARD, HOLD, LAND)] == [(6, 0), (4, 3), (4, 6)]
    assert OFFBOARD.custom_mode == 0x00060000 == 393216
    assert LAND.custom_mode == 0x06040000 == 100925440
    assert Px4Mode.from_custom_mode(HOLD.custom_mode) == HOLD
    auto = MAV.MAV_MODE_FLAG_AUTO_ENABLED | MAV.MAV_MODE_FLAG_STABILIZE_ENABLED | MAV.MAV_MODE_FLAG_GUIDED_ENABLED
    base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | auto
    assert [px4.mode_name(base, m.custom_mode) for m in (OFFBOARD, HOLD, LAND)] == ["OFFBOARD", "LOITER", "LAND"]
    assert px4.TYPE_MASK_POSITION == 3576 == 0x0DF8
    assert px4.TYPE_MASK_POSITION_YAW == 2552 == 0x09F8
    assert GatewayConfig().type_mask == 2552
    assert GatewayConfig(hold_yaw=False).type_mask == 3576


def test_actions_and_axes_match_the_world():
    from world import ACTION_NAMES as WORLD_ACTIONS
    from world import WorldConfig
    from world.motion import action_deltas

    assert ACTION_NAMES == WORLD_ACTIONS
    world = WorldConfig()
    deltas = action_deltas_world(world.step_horizontal_m, world.step_vertical_m)
    np.testing.assert_array_equal(np.array(deltas, dtype=float), action_deltas(world))
    # World x east, y north, z up; NED north, east, down.
    assert GatewayConfig().action_deltas_ned == (
        (0.0, 0.0, -1.6),  # up
        (0.0, 0.0, 1.6),  # down
        (0.0, 4.0, 0.0),  # front: east
        (0.0, -4.0, 0.0),  # back: west
        (4.0, 0.0, 0.0),  # left: north
        (-4.0, 0.0, 0.0),  # right: south
        (0.0, 0.0, 0.0),  # hover
    )
    assert ned_to_world(world_to_ned((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)


def test_deploy_imports_no_pybullet():
    code = (
        "import sys, deploy.gateway, deploy.px4_emulator, deploy.gateway_zenoh, swarm.commands.deploy_cmd; "
        "sys.exit('pybullet' in sys.modules or 'world' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
    for path in DEPLOY.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            assert not any(n.split(".")[0] in ("pybullet", "world") for n in names), f"{path.name}: {names}"
