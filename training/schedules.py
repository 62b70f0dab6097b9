"""Exploration schedule."""

from __future__ import annotations


def linear_epsilon(step: int, start: float, final: float, duration: int) -> float:
    """Epsilon at ``step``: falls linearly from ``start`` at step 0 to ``final`` at ``duration``, then stays."""
    fraction = min(1.0, max(0, step) / duration)
    return start + fraction * (final - start)
