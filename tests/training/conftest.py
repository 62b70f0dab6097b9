"""Settings every training test runs with, and a small deterministic stand-in for the world."""

from __future__ import annotations

import numpy as np
import pytest

from training.runtime import configure_torch


@pytest.fixture(autouse=True, scope="session")
def _deterministic_torch():
    configure_torch(1)


class GridWorld:
    """A ParallelEnv-shaped world whose frames are a pure function of its state (PyBullet's are not quite).

    One UAV on a 10 x 7 grid flies toward a cell; the frame paints the UAV's and the target's cells.
    Same seed and actions give bit-identical frames, whatever was rendered before.
    """

    possible_agents = ["uav_0"]
    moves = {0: (0, 0), 1: (0, 0), 2: (1, 0), 3: (-1, 0), 4: (0, 1), 5: (0, -1), 6: (0, 0)}

    def __init__(self, max_steps: int = 25) -> None:
        self.max_steps = max_steps
        self.agents: list[str] = []

    def reset(self, seed: int | None = None, options: dict | None = None):
        rng = np.random.default_rng(seed)
        self.position = np.array([0, int(rng.integers(0, 7))])
        self.target = np.array([8, int(rng.integers(0, 7))])
        self.steps, self.path = 0, 0.0
        self.agents = list(self.possible_agents)
        return {"uav_0": self._frame()}, {"uav_0": {}}

    def step(self, actions: dict[str, int]):
        before = np.linalg.norm(self.target - self.position)
        move = np.array(self.moves[int(actions["uav_0"])])
        self.position = self.position + move
        self.path += 4.0 * float(np.abs(move).sum())
        self.steps += 1
        info = {"path_length_m": self.path}
        terminated, truncated = False, False
        if (self.position == self.target).all():
            reward, terminated, info["outcome"] = 20.0, True, "arrived"
        elif not (0 <= self.position[0] < 10 and 0 <= self.position[1] < 7):
            reward, terminated, info["outcome"], info["collided_with"] = -20.0, True, "out_of_bounds", "out_of_bounds"
        else:
            reward = float(before - np.linalg.norm(self.target - self.position))
            if self.steps >= self.max_steps:
                truncated, info["outcome"] = True, "time_limit"
        frame = self._frame()
        if terminated or truncated:
            self.agents = []
        return {"uav_0": frame}, {"uav_0": reward}, {"uav_0": terminated}, {"uav_0": truncated}, {"uav_0": info}

    def close(self) -> None:
        pass

    def _frame(self) -> np.ndarray:
        frame = np.zeros((84, 84, 3), np.uint8)
        for (x, y), channel in ((self.target, 0), (self.position, 1)):
            if 0 <= x < 10 and 0 <= y < 7:
                frame[8 * y : 8 * y + 8, 8 * x : 8 * x + 8, channel] = 255
        return frame


@pytest.fixture
def grid_world():
    return GridWorld
