"""Early release in the lockstep world: a UAV's next frame goes out as soon as its own action is in, where no
other UAV's action can change that frame or its outcome.

In strict lockstep the world renders the frames of step t+1 once every action of step t has arrived. With early
release, when UAV i's action of step t arrives the world checks, against every other live UAV j, that whatever j
does during the step

- j cannot come within contact of i: their centres are more than ``2 * reach + 2 * radius`` (plus a margin) apart
  at step t, ``reach`` being the longest move of one step; so i's move, contact, reward, termination and
  truncation are those of i moving alone (`UavCityEnv.move_alone`);
- j's body cannot show in i's camera at step t+1: the ball of radius ``reach + BODY_RADIUS_M`` (plus a margin)
  around j's position at step t, which holds j's body at step t and wherever it can be at step t+1, lies wholly
  outside i's view frustum from i's position at step t+1, its field of view widened by ``MARGIN_DEG``.

If both hold for every j, the world renders i's frame of step t+1 at once, with its own body and the beacon where
they will be, and publishes it with i's reward and end flags: the other bodies are where they are, at step t or
already at step t+1, and outside the picture either way. Otherwise i waits for the whole step, as in strict
lockstep. Once the step is complete the world steps its env with every action exactly as before and checks each
early frame's position, reward and flags against the step's own (`EarlyRelease.check`); a difference stops the
run. The frames, rewards and outcomes are those of strict lockstep, byte for byte.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from world.scene import CAMERA_AHEAD_M, FAR_M, NEAR_M

BODY_RADIUS_M = 1.0
"""Radius of a ball around a UAV's centre that holds its whole body as the cameras see it (`Scene._uav_body`:
its farthest point, a rotor's rim, is 0.92 m from the centre)."""
MARGIN_M = 0.5
"""Added to every distance the test compares."""
MARGIN_DEG = 2.0
"""Added to each half-angle of the camera's field of view (about 4 pixels of an 84-pixel frame at 90 degrees)."""


def reach_m(env: Any) -> float:
    """The longest move a UAV makes in one step."""
    return float(np.linalg.norm(env._deltas, axis=1).max())


@dataclass
class Early:
    """A frame released before its step was complete, and what it said."""

    position: np.ndarray
    reward: float
    terminated: bool
    truncated: bool


class EarlyRelease:
    """Decides, renders and checks the early frames of one lockstep world, and counts them."""

    def __init__(self, env: Any) -> None:
        self.env = env
        config = env.config
        self.reach = reach_m(env)
        self.contact_m = 2.0 * self.reach + 2.0 * config.uav_radius_m + MARGIN_M
        self.ball_m = self.reach + BODY_RADIUS_M + MARGIN_M
        half_v = math.radians(config.fov_deg / 2.0)
        half_h = math.atan(math.tan(half_v))  # the projection's aspect ratio is 1 (`Scene`)
        self._planes = []  # (sin, cos, axis, sign) of each side plane of the widened frustum
        for half, axis in ((half_h, 1), (half_v, 2)):
            widened = min(half + math.radians(MARGIN_DEG), math.radians(89.9))
            for sign in (1.0, -1.0):
                self._planes.append((math.sin(widened), math.cos(widened), axis, sign))
        self.early = 0
        """Frames published before every action of their step had arrived."""
        self._released: dict[str, Early] = {}
        self._key: tuple[int, int] | None = None

    @property
    def released(self) -> set[str]:
        """Agents whose frame of the coming step is already out."""
        return set(self._released)

    def in_view(self, eye: np.ndarray, centre: np.ndarray, radius: float) -> bool:
        """Whether a ball may meet the widened view frustum of a camera at ``eye`` looking along +x."""
        v = centre - eye
        if v[0] + radius < NEAR_M or v[0] - radius > FAR_M:
            return False
        return all(-s * v[0] + c * sign * v[axis] <= radius for s, c, axis, sign in self._planes)

    def alone(self, agent: str, position: np.ndarray) -> bool:
        """Whether no other live UAV, whatever its action, can touch ``agent`` during the step or show in its camera
        at ``position`` (its position at the next step)."""
        env = self.env
        i = env.possible_agents.index(agent)
        here = env.positions[i]
        eye = np.array([position[0] + CAMERA_AHEAD_M, position[1], position[2]])
        for other in env.agents:
            j = env.possible_agents.index(other)
            if j == i:
                continue
            there = env.positions[j]
            if np.linalg.norm(there - here) <= self.contact_m or self.in_view(eye, there, self.ball_m):
                return False
        return True

    def offer(self, key: tuple[int, int], agent: str, action: int) -> tuple[np.ndarray, float, bool, bool] | None:
        """UAV ``agent``'s action of step ``key`` is in: its frame of the next step and that step's reward and end
        flags if it can go out now, else None (it waits for the whole step)."""
        early = self.decide(key, agent, action)
        if early is None:
            return None
        frame = self.env.observe_ahead(agent, early.position, early.terminated or early.truncated)
        return frame, early.reward, early.terminated, early.truncated

    def decide(self, key: tuple[int, int], agent: str, action: int) -> Early | None:
        """`offer` without the frame: where UAV ``agent``'s frame of the next step can go out now, where it will
        be and what the step says of it (counted as released; whoever renders it draws it with
        `UavCityEnv.observe_ahead` before the step is taken), else None."""
        env = self.env
        if key != self._key:
            self._key, self._released = key, {}
        if agent not in env.agents or agent in self._released:
            return None
        position, reward, terminated, truncated = env.move_alone(agent, action)
        if not self.alone(agent, position):
            return None
        early = self._released[agent] = Early(position, reward, terminated, truncated)
        self.early += 1
        return early

    def released_at(self, key: tuple[int, int]) -> set[str]:
        """Agents whose frame of the step after ``key`` is out already."""
        return set(self._released) if key == self._key else set()

    def check(self, key: tuple[int, int], acted: list[str], rewards: dict, terms: dict, truncs: dict) -> list[str]:
        """After the step ``key``: the agents whose frame is still to be rendered. Raises if an early frame said
        anything other than the step itself."""
        env = self.env
        released = self._released if key == self._key else {}
        for agent, early in released.items():
            i = env.possible_agents.index(agent)
            said = (early.position.tobytes(), early.reward, early.terminated, early.truncated)
            got = (env.positions[i].tobytes(), rewards[agent], terms[agent], truncs[agent])
            if said != got:
                raise RuntimeError(f"early release of {agent} at step {key} said position, reward and flags "
                                   f"{said[1:]} at {early.position.tolist()}, but the step gave {got[1:]} at "
                                   f"{env.positions[i].tolist()}: a dependency the test missed")
        self._key, self._released = None, {}
        return [agent for agent in acted if agent not in released]
