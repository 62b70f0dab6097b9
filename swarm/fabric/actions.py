"""The discrete action set that every process agrees on: its names, its order, its moves.

The world moves its UAVs by these, the learners pick among them, the wire carries their index, the gateway
turns them into PX4 setpoints and exported policies list them in their manifest. Axes are the world's:
front is +x (the direction every camera looks), left is +y, up is +z.
"""

from __future__ import annotations

ACTION_NAMES = ("up", "down", "front", "back", "left", "right", "hover")
"""Action names, in the order of their index."""
N_ACTIONS = len(ACTION_NAMES)
HOVER = ACTION_NAMES.index("hover")

ACTION_AXES = ((0, 0, 1), (0, 0, -1), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 0))
"""Unit direction of each action: horizontal moves scale by the horizontal step, vertical ones by the vertical."""


def action_deltas(step_horizontal_m: float, step_vertical_m: float) -> tuple[tuple[float, float, float], ...]:
    """Displacement of each action in one step, in world axes (x front, y left, z up)."""
    h, v = float(step_horizontal_m), float(step_vertical_m)
    return tuple((ax * h, ay * h, az * v) for ax, ay, az in ACTION_AXES)
