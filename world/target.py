"""The moving target: a beacon that goes back and forth along the long side of the green zone."""

from __future__ import annotations

import numpy as np


class MovingTarget:
    """Triangle-wave motion at a constant speed, turning at the zone's ends; its phase is drawn at reset."""

    def __init__(self, zone: tuple[float, float, float, float], speed_mps: float, step_s: float) -> None:
        x0, y0, x1, y1 = zone
        self.zone = zone
        self.speed = speed_mps
        self.step_s = step_s
        self.axis = 1 if (y1 - y0) >= (x1 - x0) else 0
        self.low = (x0, y0)[self.axis]
        self.length = (x1 - x0, y1 - y0)[self.axis]
        self.centre = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
        self._travel = 0.0

    def reset(self, rng: np.random.Generator) -> None:
        """Start somewhere on the round trip, going either way."""
        self._travel = float(rng.uniform(0.0, 2.0 * self.length))

    def advance(self) -> None:
        self._travel = (self._travel + self.speed * self.step_s) % (2.0 * self.length)

    @property
    def position_xy(self) -> np.ndarray:
        offset = self._travel if self._travel <= self.length else 2.0 * self.length - self._travel
        xy = self.centre.copy()
        xy[self.axis] = self.low + offset
        return xy
