"""A privileged teacher's labels on a policy's own flights: where a student agrees with its teacher, and why its
failing flights ended.

``swarm eval SOURCE --label-with TEACHER`` flies the source's policies as ever; beside every move, the teacher
(``training.teacher``, planned for each UAV at take-off as ``swarm distill`` plans it) says which moves it would
take from there, and why where it says so (``LookTeacher.REASONS``). It is told the move flown, as a DAgger
iteration tells it, so that a teacher with memory (a held slide) follows the UAV. Nothing of it reaches the
policies: the flights are the ones ``swarm eval`` flies without it.

What it reports: the share of moves the label holds, by the teacher's reason; and for each flight that did not
arrive, the reason at its last move and whether that move was one the label held.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

UNSTATED = "unstated"
"""The reason of a teacher that gives none (every teacher but ``look``)."""


class TeacherLabels:
    """Labels the moves of one environment's UAVs with teacher ``name`` (a layer of ``layer_steps`` per UAV)."""

    def __init__(self, env: Any, name: str, layer_steps: int = 0) -> None:
        from training.teacher import LAYERED, check_teacher

        self.layer_steps = layer_steps if name in LAYERED else 0
        check_teacher(name, layer_steps=self.layer_steps)
        self.env, self.name = env, name
        self.agents = list(env.possible_agents)
        self.teachers: dict[str, Any] = {}
        self.starts: Counter[str] = Counter()
        """How many episodes each UAV has begun: the index of its current one, plus 1."""
        self.last: list[dict[str, tuple[str, bool]]] = []
        """Per episode, each UAV's last labelled move: (the teacher's reason, whether the move was in the label)."""
        self.moves: Counter[str] = Counter()
        self.agreeing: Counter[str] = Counter()

    def wrap(self, agent: str, actor: Callable[..., int]) -> Callable[..., int]:
        """``actor`` for UAV ``agent``, each of its moves labelled on the way (its ``last`` move handed on)."""

        def act(frame: np.ndarray, last: int | None = None) -> int:
            from training.teacher import make_teacher

            index = self.agents.index(agent)
            position = self.env.positions[index]
            if self.env.step_count == 0:
                self.teachers[agent] = make_teacher(self.name, self.env.config, self.env.city, position,
                                                    layer_steps=self.layer_steps, index=index)
                self.starts[agent] += 1
            teacher = self.teachers[agent]
            said = teacher.actions(position, self.env.target_xy)
            reason = getattr(teacher, "reason", "") or UNSTATED
            move = actor(frame, last=last)
            if hasattr(teacher, "flown"):
                teacher.flown(move)
            agreed = move in said
            self.moves[reason] += 1
            self.agreeing[reason] += agreed
            episode = self.starts[agent] - 1
            while len(self.last) <= episode:
                self.last.append({})
            self.last[episode][agent] = (reason, agreed)
            return move

        return act

    def failures(self, flown: list[tuple[Any, int]]) -> tuple[Counter[tuple[str, str]], int]:
        """For the episodes ``flown`` ((tally, city) each, in order, as ``run_episodes`` gives them): the failing
        flights counted by (how they ended, the reason at their last move), and how many of those last moves the
        label did not hold."""
        ends: Counter[tuple[str, str]] = Counter()
        against = 0
        for k, (tally, _) in enumerate(flown):
            for agent, outcome in tally.outcomes.items():
                if outcome == "arrived" or agent not in (self.last[k] if k < len(self.last) else {}):
                    continue
                reason, agreed = self.last[k][agent]
                ends[(tally.collided_with.get(agent, outcome), reason)] += 1
                against += not agreed
        return ends, against


def summarise_labels(name: str, layer_steps: int, labellers: list[tuple[TeacherLabels, list]]) -> dict[str, Any]:
    """The labels of every condition's episodes together: ``labellers`` pairs each ``TeacherLabels`` with the
    episodes it labelled."""
    moves, agreeing, ends, against = Counter(), Counter(), Counter(), 0
    for labeller, flown in labellers:
        moves.update(labeller.moves)
        agreeing.update(labeller.agreeing)
        more, more_against = labeller.failures(flown)
        ends.update(more)
        against += more_against
    total = sum(moves.values())
    by_end: dict[str, dict[str, int]] = {}
    for (end, reason), count in sorted(ends.items()):
        by_end.setdefault(end, {})[reason] = count
    return {
        "teacher": name,
        "layer_steps": layer_steps,
        "moves": total,
        "agreement": agreeing.total() / total if total else float("nan"),
        "by_reason": {reason: {"moves": moves[reason], "agreement": agreeing[reason] / moves[reason]}
                      for reason in sorted(moves, key=lambda r: -moves[r])},
        "failed_flights": sum(ends.values()),
        "last_move_against_label": against,
        "last_move_reasons": by_end,
    }


__all__ = ["UNSTATED", "TeacherLabels", "summarise_labels"]
