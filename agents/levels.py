"""A flight level as an onboard flier flies a policy file: climb at take-off, then never up or down.

The rule of ``training.levels``, kept free of the training code and of the fabric, so that an onboard flier
needs only torch: the file's own metadata says how far its UAV climbs (``climb_steps``) and which of its
actions go up and down (``action_names``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

LEVEL_KEY = "climb_steps"
"""The key of a policy file's metadata (``swarm export``) that holds its UAV's climb at take-off."""


def check_climb(value: object, where: str) -> int | None:
    """A policy's climb as its metadata holds it (None: no flight level), or a one-line error naming ``where``."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{where}: {LEVEL_KEY} = {value!r} is not a number of steps (an integer >= 0)")
    return value


RULE_KEY = "rule"
"""The key of a policy file's metadata that names the rule its flier keeps around the network: ``none`` (the
network's move as it is) or ``flight-level`` (climb ``climb_steps`` at take-off, then level). A file written
before the key existed has a flight level where it holds ``climb_steps``, and no rule otherwise."""
RULES = ("none", "flight-level")


def policy_climb(info: object, where: str) -> int | None:
    """The climb of the flight level that a policy file's metadata ``info`` says its flier keeps (None: no rule),
    or a one-line error naming ``where`` for a rule this flier does not know or one the file does not carry."""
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


def vertical_moves(action_names: Sequence[str]) -> tuple[int, int]:
    """The indices of ``up`` and ``down`` among a policy's action names."""
    names = list(action_names)
    missing = [name for name in ("up", "down") if name not in names]
    if missing:
        raise ValueError(f"a flight level needs the actions up and down; these actions lack {', '.join(missing)}")
    return names.index("up"), names.index("down")


def level_action(q: torch.Tensor | np.ndarray, step: int | None, climb: int | None, up: int, down: int) -> int:
    """The move of a UAV that climbs ``climb`` steps at take-off and then flies level, at episode step ``step``,
    from its policy's scores ``q`` (actions,) or (1, actions); with ``climb`` None (no flight level), simply
    the best-scored move. Once level (at once for ``climb`` 0), the best-scored move that is neither ``up``
    nor ``down``.
    """
    scores = torch.as_tensor(q).reshape(-1)
    if climb is None:
        return int(scores.argmax().item())
    if step is None:
        raise ValueError(f"a policy that climbs {climb} steps at take-off needs the episode's step to fly")
    if step < climb:
        return up
    level = torch.ones_like(scores, dtype=torch.bool)
    level[[up, down]] = False
    return int(torch.where(level, scores, torch.full_like(scores, -torch.inf)).argmax().item())


__all__ = ["LEVEL_KEY", "RULE_KEY", "RULES", "check_climb", "level_action", "policy_climb", "vertical_moves"]


INPUTS_KEY = "inputs"
"""The key of a policy file's metadata that names what its network takes: ``frame`` (the camera's frame), and
``last_move`` (its UAV's move of the previous step, none at an episode's first step). A file without the key
takes the frame alone."""
INPUTS = ("frame", "last_move")


def policy_takes_last_move(info: object, where: str) -> bool:
    """Whether a policy file's metadata ``info`` says its network also takes its UAV's last move, or a one-line
    error naming ``where`` for an input this flier does not give."""
    info = info if isinstance(info, dict) else {}
    inputs = info.get(INPUTS_KEY, ["frame"])
    if not isinstance(inputs, list) or "frame" not in inputs:
        raise ValueError(f"{where}: {INPUTS_KEY} = {inputs!r} is not a list of inputs that holds 'frame'")
    unknown = [name for name in inputs if name not in INPUTS]
    if unknown:
        raise ValueError(f"{where} needs the input {unknown[0]!r}, which this flier does not give (it gives "
                         f"{' and '.join(repr(name) for name in INPUTS)})")
    return "last_move" in inputs
