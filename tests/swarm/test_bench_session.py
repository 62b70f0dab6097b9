"""bench.session: the launch-following loop the train, record and view benchmarks share."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from bench.session import follow, steps_per_s


class SteppingLauncher:
    """Stands in for a Launcher: ``run`` advances the world's reported step count, then stops."""

    def __init__(self, counts: list[int], fail: bool = False) -> None:
        self.counts, self.fail = counts, fail
        self.status: dict = {}
        self.started = threading.Event()

    def run(self) -> dict:
        self.started.set()
        for count in self.counts:
            self.status = {"total_steps": count, "state": "running"}
            time.sleep(0.03)
        self.status = {**self.status, "state": "stopped"}
        time.sleep(0.05)
        if self.fail:
            raise RuntimeError("a child failed")
        return {"steps": self.counts[-1]}


def test_follow_samples_each_new_step_count_from_min_steps_on_and_calls_each_on_every_poll():
    launcher = SteppingLauncher([0, 5, 5, 10, 20, 40])
    polls: list[str] = []
    result, samples = follow(launcher, Path("runs/x"), lambda status, seen: polls.append(status.get("state", "")),
                             min_steps=10, poll_s=0.005)
    assert result == {"steps": 40}
    counts = [steps for _, steps in samples]
    assert counts == [10, 20, 40]  # below min_steps nothing is kept; a repeated count is kept once
    times = [t for t, _ in samples]
    assert times == sorted(times) and times[-1] > times[0]
    assert "running" in polls and polls[-1] == "stopped" and len(polls) > len(samples)
    assert steps_per_s(samples, Path("runs/x")) == pytest.approx(30 / (times[-1] - times[0]))


def test_a_launch_that_raised_is_an_error_naming_its_logs_and_too_few_statuses_are_one_too():
    launcher = SteppingLauncher([3, 7], fail=True)
    seen: list[list] = []
    with pytest.raises(RuntimeError, match=r"the launch in runs/x failed; see runs/x/logs") as raised:
        follow(launcher, Path("runs/x"), lambda status, samples: seen.append(list(samples)), poll_s=0.005)
    assert str(raised.value.__cause__) == "a child failed"
    assert [steps for _, steps in seen[-1]] == [3, 7]  # it followed the launch to its end
    with pytest.raises(RuntimeError, match="the session in runs/x reported fewer than two statuses"):
        steps_per_s(seen[-1][:1], Path("runs/x"))
