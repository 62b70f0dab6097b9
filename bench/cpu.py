"""What every A/B benchmark shares: the cores' busy fraction from /proc/stat, and paired, alternated repeats.

- ``read_cpu()`` reads the jiffy counters of /proc/stat (the machine's line and each core's);
  ``busy(before, after)`` is the share of each core's time that was not idle between two reads, over every
  process on the machine (not only the benchmark's). Idle is /proc/stat's idle and iowait columns; user,
  nice, system, irq, softirq and steal count as busy. Where there is no /proc/stat, both give None.
- ``arm_order(arms, repeat)`` is the order of a repeat's arms: as given in even repeats, reversed in odd
  ones (A-B, B-A, ...; with three, A-B-C, C-B-A), so that neither arm always goes first and a drift of the
  machine's speed favours none.
- ``CpuMeter`` (around a timed loop) and ``WindowMeter`` (over a launch's status samples) measure the busy
  fraction of each core over an arm's timed window; ``median_busy`` is its median over repeats.
- ``paired(numerators, denominators)`` is the median of the repeats' paired ratios (each repeat's arm over
  its own baseline, measured minutes apart at most), with the spread: min, max, and every ratio.
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

PROC_STAT = Path("/proc/stat")
CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
"""Jiffies a second, the unit of /proc's CPU times."""
MIN_REPEATS = 5
"""Fewer repeats than this give a smoke figure: the spread of one repeat on a shared machine is larger than
the gaps the benchmarks judge."""


@dataclass(frozen=True)
class CpuTimes:
    """Jiffy counters read at one time: ``total`` (busy, all) of the whole machine and of each core."""

    total: tuple[int, int]
    cores: tuple[tuple[int, int], ...]


def parse_proc_stat(text: str) -> CpuTimes:
    """(busy, all) jiffies of the ``cpu`` line and of each ``cpuN`` line of /proc/stat's text."""
    total = (0, 0)
    cores = []
    for line in text.splitlines():
        name, *fields = line.split()
        if not name.startswith("cpu"):
            continue
        # user nice system idle iowait irq softirq steal (guest and guest_nice are already in user and nice)
        values = [int(v) for v in fields[:8]]
        idle = values[3] + (values[4] if len(values) > 4 else 0)
        pair = (sum(values) - idle, sum(values))
        if name == "cpu":
            total = pair
        else:
            cores.append(pair)
    return CpuTimes(total, tuple(cores))


def read_cpu(path: Path = PROC_STAT) -> CpuTimes | None:
    """The counters now, or None where /proc/stat cannot be read."""
    try:
        return parse_proc_stat(path.read_text())
    except (OSError, ValueError, IndexError):
        return None


def stat_cpu_s(path: Path) -> float:
    """User + system CPU seconds from a process's or a thread's stat file (/proc/PID/stat,
    /proc/PID/task/TID/stat); OSError where it cannot be read."""
    fields = path.read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # fields 14 and 15 of proc(5), after pid and comm


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` (all its threads), None once it is gone."""
    try:
        return stat_cpu_s(Path(f"/proc/{pid}/stat"))
    except (OSError, IndexError, ValueError):
        return None


def busy(before: CpuTimes | None, after: CpuTimes | None) -> list[float] | None:
    """The busy fraction of each core between two reads (0..1, rounded to 0.001), or None."""
    if before is None or after is None or len(before.cores) != len(after.cores):
        return None
    return [round(_share(b, a), 3) for b, a in zip(before.cores, after.cores, strict=True)]


def busy_total(before: CpuTimes | None, after: CpuTimes | None) -> float | None:
    """The busy fraction of all the cores together between two reads, or None (also where no time passed)."""
    if before is None or after is None or after.total[1] <= before.total[1]:
        return None
    return _share(before.total, after.total)


def _share(before: tuple[int, int], after: tuple[int, int]) -> float:
    return (after[0] - before[0]) / max(1, after[1] - before[1])


class CpuMeter:
    """Reads /proc/stat at ``start()`` and ``stop()``; ``cores`` is the busy fraction of each core between."""

    def __init__(self) -> None:
        self._before: CpuTimes | None = None
        self.cores: list[float] | None = None

    def start(self) -> None:
        self._before = read_cpu()

    def stop(self) -> list[float] | None:
        self.cores = busy(self._before, read_cpu())
        return self.cores


class WindowMeter:
    """For ``bench.session.follow``'s ``each``: reads /proc/stat at the first sample of the world's steps and at
    each new one after, so that ``cores`` is the busy fraction of each core over the window the rate spans."""

    def __init__(self) -> None:
        self._first: CpuTimes | None = None
        self._last: CpuTimes | None = None
        self._seen = 0

    def __call__(self, status: dict, samples: Sequence) -> None:
        if len(samples) == self._seen:
            return
        self._seen = len(samples)
        now = read_cpu()
        if self._first is None:
            self._first = now
        else:
            self._last = now

    @property
    def cores(self) -> list[float] | None:
        return busy(self._first, self._last)


def median_busy(per_repeat: Sequence[list[float] | None]) -> list[float] | None:
    """The median busy fraction of each core over repeats (None where /proc/stat was never read)."""
    known = [cores for cores in per_repeat if cores is not None]
    if not known or len({len(cores) for cores in known}) != 1:
        return None
    return [round(statistics.median(core), 3) for core in zip(*known, strict=True)]


def arm_order(arms: Sequence[str], repeat: int) -> tuple[str, ...]:
    """The arms in the order repeat ``repeat`` runs them: as given in even repeats, reversed in odd ones."""
    return tuple(arms) if repeat % 2 == 0 else tuple(reversed(arms))


def paired(numerators: Sequence[float], denominators: Sequence[float], digits: int = 3) -> dict[str, Any]:
    """The repeats' paired ratios (numerator i over denominator i), their median and spread."""
    if not numerators or len(numerators) != len(denominators):
        raise ValueError("paired ratios need one baseline per measurement, and at least one pair")
    ratios = [a / b for a, b in zip(numerators, denominators, strict=True)]
    return {
        "median": round(statistics.median(ratios), digits),
        "min": round(min(ratios), digits),
        "max": round(max(ratios), digits),
        "ratios": [round(r, digits) for r in ratios],
    }


def ratio_figures(name: str, pairs: dict[str, Any]) -> dict[str, Any]:
    """A `paired` result as a benchmark's figures: ``NAME_ratio`` (the median), ``NAME_ratio_min``,
    ``NAME_ratio_max`` and ``NAME_ratios`` (every repeat's)."""
    return {f"{name}_ratio": pairs["median"], f"{name}_ratio_min": pairs["min"], f"{name}_ratio_max": pairs["max"],
            f"{name}_ratios": pairs["ratios"]}


def arm_figures(rates: dict[str, list[float]], busy: dict[str, list[list[float] | None]],
                arms: Sequence[str], repeats: int) -> dict[str, Any]:
    """Every arm's rate per repeat, its cores' busy fractions (per repeat and their median) and the order the
    arms ran in each repeat (`arm_order`)."""
    return {
        "rates": {arm: [round(r, 1) for r in rates[arm]] for arm in arms},
        "cpu_busy": busy,
        "cpu_busy_median": {arm: median_busy(busy[arm]) for arm in arms},
        "order": [list(arm_order(arms, repeat)) for repeat in range(repeats)],
    }


def format_busy(cores: list[float] | None) -> str:
    """``cores busy 97%/91%``, or ``cores busy unknown``."""
    if cores is None:
        return "cores busy unknown"
    return "cores busy " + "/".join(f"{100 * c:.0f}%" for c in cores)


def repeats_note(repeats: int) -> str | None:
    """A line to print where fewer repeats than ``MIN_REPEATS`` ran, else None."""
    if repeats >= MIN_REPEATS:
        return None
    return f"note: {repeats} repeat(s), fewer than {MIN_REPEATS}: a smoke figure, not one to quote"
