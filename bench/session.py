"""A launch run for a benchmark: the launcher on its own thread, its world's step count sampled as it goes.

``follow`` is what ``bench train``, ``bench record`` and ``bench view`` share: it runs ``Launcher.run`` on a
thread, and while it runs keeps ``(time, total_steps)`` each time the world's status reports a new step count
(from ``min_steps`` on), calling ``each(status, samples)`` on every poll for what a benchmark does on the side
(start a client, read a child's CPU time, stop the recorder). ``steps_per_s`` is the rate between the first
and last sample.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

Samples = list[tuple[float, int]]


def follow(
    launcher: Any,
    out: Path,
    each: Callable[[dict, Samples], None] | None = None,
    *,
    min_steps: int = 1,
    poll_s: float = 0.02,
) -> tuple[dict, Samples]:
    """Run ``launcher`` (its run folder ``out``) to its end; returns what its ``run`` returned and the samples.

    Where ``run`` raises, so does this, once the launch has ended: a RuntimeError that names the run's logs.
    """
    result: list[dict] = []
    failed: list[BaseException] = []

    def run() -> None:
        try:
            result.append(launcher.run())
        except BaseException as exc:  # handed to the caller's thread below
            failed.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    samples: Samples = []
    while thread.is_alive():
        status = launcher.status
        steps = int(status.get("total_steps") or 0)
        if steps >= min_steps and (not samples or samples[-1][1] != steps):
            samples.append((time.monotonic(), steps))
        if each is not None:
            each(status, samples)
        thread.join(poll_s)
    if failed or not result:
        raise RuntimeError(f"the launch in {out} failed; see {out / 'logs'}") from (failed[0] if failed else None)
    return result[0], samples


def wait_for(condition: Callable[[], bool], timeout_s: float, what: str, thread: threading.Thread, out: Path,
             each: Callable[[], None] | None = None) -> None:
    """Poll ``condition`` until it holds while a launch runs on ``thread`` (its run folder ``out``), calling
    ``each`` on every poll; a RuntimeError that names the run's logs if the launch ends or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if not thread.is_alive():
            raise RuntimeError(f"the session ended while waiting for {what}; see {out / 'logs'}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}; see {out / 'logs'}")
        if each is not None:
            each()
        time.sleep(0.05)


def steps_per_s(samples: Samples, out: Path, what: str = "session") -> float:
    """World steps a second between the first and the last sample; an error names the run folder."""
    if len(samples) < 2:
        raise RuntimeError(f"the {what} in {out} reported fewer than two statuses; raise --steps")
    (t0, s0), (t1, s1) = samples[0], samples[-1]
    return (s1 - s0) / (t1 - t0)


def cpu_s(child: Any) -> float:
    """CPU seconds (user and system) a child process has used so far."""
    import psutil

    times = psutil.Process(child.pid).cpu_times()
    return times.user + times.system
