"""Flight levels: each UAV keeps an altitude of its own, by a rule around its policy, so that no two UAVs meet.

Two UAVs flown by independent policies meet where their paths cross at the same moment, and no rule on one
UAV's own pose rules that out in the plane. Above the plane it can: with flight levels K, UAV number i first
climbs ``i * K`` vertical steps at take-off, and then flies level, its network choosing among the horizontal
moves and hover only (its vertical moves are never chosen). The level is a fixed part of each UAV's own
policy, as its index is; no UAV sees or hears another. Levels one vertical step apart (1.6 m) are clear of
each other: two UAVs touch within twice the UAV's radius (1.4 m).

The rule needs only the episode's step, which every process that flies a policy knows (the world's
observations carry it). ``swarm distill --flight-levels K`` teaches each UAV's network at its own level,
``swarm export`` writes each UAV's climb into its policy file, and ``swarm eval``, ``swarm agent --mode fly``
and ``swarm launch --mode fly`` fly it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from swarm.fabric.actions import ACTION_NAMES

UP = ACTION_NAMES.index("up")
DOWN = ACTION_NAMES.index("down")
VERTICAL = (UP, DOWN)
MAX_FLIGHT_LEVELS = 8
"""Most vertical steps between two UAVs' levels that ``flight_levels`` takes."""


def check_flight_levels(value: object) -> int:
    """``value`` as a number of vertical steps between levels, or a one-line error."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_FLIGHT_LEVELS:
        raise ValueError(f"flight_levels = {value!r} is out of range: an integer 0 .. {MAX_FLIGHT_LEVELS}")
    return value


def climb_steps(flight_levels: int, uav: int) -> int | None:
    """How many vertical steps UAV number ``uav`` climbs at take-off with ``flight_levels`` between levels
    (None for 0: no flight levels)."""
    return check_flight_levels(flight_levels) * int(uav) if flight_levels else None


LEVEL_KEY = "climb_steps"
"""The key of a policy file's metadata (``swarm export``) that holds its UAV's climb at take-off; the onboard
flier (``agents.levels``, which needs only torch) reads the same key."""


def check_climb(value: object, where: str) -> int | None:
    """A policy's climb as its metadata holds it (None: no flight level), or a one-line error naming ``where``."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{where}: {LEVEL_KEY} = {value!r} is not a number of steps (an integer >= 0)")
    return value


RULE_KEY = "rule"
"""The key of a policy file's metadata that names its flier's rule (``agents.levels.RULE_KEY``, the onboard
copy: ``none`` or ``flight-level``)."""
RULES = ("none", "flight-level")


def policy_climb(info: object, where: str) -> int | None:
    """The climb of the flight level a policy file's metadata ``info`` says its flier keeps (None: no rule), or
    a one-line error for a rule that is not known or not carried: the onboard ``agents.levels.policy_climb``,
    kept apart as ``level_action`` is (``tests/training/test_flight_levels.py`` holds the two to each other)."""
    info = info if isinstance(info, dict) else {}
    rule = info.get(RULE_KEY, "flight-level" if LEVEL_KEY in info else "none")
    if rule not in RULES:
        raise ValueError(f"{where} needs the rule {rule!r}, which this flier does not know (it keeps "
                         f"{' or '.join(repr(r) for r in RULES)})")
    if rule == "none":
        if LEVEL_KEY in info:
            raise ValueError(f"{where}: rule 'none' with {LEVEL_KEY} = {info[LEVEL_KEY]!r}: a file carries a "
                             "climb only for the rule 'flight-level'")
        return None
    if LEVEL_KEY not in info:
        raise ValueError(f"{where} needs the rule 'flight-level' but does not carry its climb ({LEVEL_KEY})")
    return check_climb(info[LEVEL_KEY], where)


_LEVEL_MOVES = torch.tensor([a not in VERTICAL for a in range(len(ACTION_NAMES))])


def level_action(q: torch.Tensor | np.ndarray, step: int | None, climb: int | None) -> int:
    """The move of a UAV that climbs ``climb`` steps at take-off and then flies level, at episode step ``step``,
    from its policy's scores ``q`` (actions,) or (1, actions); with ``climb`` None (no flight level), simply
    the best-scored move. Once level (at once for ``climb`` 0), the best-scored move that is neither up nor
    down. The onboard flier's rule is the same (``agents.levels``, kept apart so that it imports no training
    code; ``tests/training/test_flight_levels.py`` holds the two to each other).
    """
    scores = torch.as_tensor(q).reshape(-1)
    if climb is None:
        return int(scores.argmax().item())
    if step is None:
        raise ValueError(f"a policy that climbs {climb} steps at take-off needs the episode's step to fly")
    if step < climb:
        return UP
    return int(torch.where(_LEVEL_MOVES, scores, torch.full_like(scores, -torch.inf)).argmax().item())


def run_flight_levels(source: Path) -> int:
    """The flight levels a run was taught with (``swarm distill --flight-levels``; 0 for any other run), from
    a run folder or one of its snapshot folders (``RUN/snapshots/<step>``)."""
    source = Path(source)
    for run in (source, source.parent.parent):
        record_file = run / "checkpoint.json"
        if record_file.is_file():
            try:
                record = json.loads(record_file.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"{record_file} is not a run record: {exc}") from None
            distilled = record.get("distilled") if isinstance(record, dict) else None
            config = distilled.get("config", {}) if isinstance(distilled, dict) else {}
            return check_flight_levels(config.get("flight_levels", 0))
    return 0


__all__ = ["MAX_FLIGHT_LEVELS", "LEVEL_KEY", "RULE_KEY", "RULES", "VERTICAL", "check_climb", "check_flight_levels",
           "climb_steps", "level_action", "policy_climb", "run_flight_levels", "INPUTS_KEY", "INPUTS",
           "policy_takes_last_move"]


INPUTS_KEY = "inputs"
"""The key of a policy file's metadata that names what its network takes: ``frame`` (the camera's frame), and
``last_move`` (its UAV's move of the previous step, none at an episode's first step). A file without the key
takes the frame alone."""
INPUTS = ("frame", "last_move")


def policy_takes_last_move(info: object, where: str) -> bool:
    """Whether a policy file's metadata ``info`` says its network also takes its UAV's last move, or a one-line
    error naming ``where`` for an input this flier does not give. The onboard flier reads the key with its own
    copy (``agents.levels``), which imports no training code."""
    info = info if isinstance(info, dict) else {}
    inputs = info.get(INPUTS_KEY, ["frame"])
    if not isinstance(inputs, list) or "frame" not in inputs:
        raise ValueError(f"{where}: {INPUTS_KEY} = {inputs!r} is not a list of inputs that holds 'frame'")
    unknown = [name for name in inputs if name not in INPUTS]
    if unknown:
        raise ValueError(f"{where} needs the input {unknown[0]!r}, which this flier does not give (it gives "
                         f"{' and '.join(repr(name) for name in INPUTS)})")
    return "last_move" in inputs
