"""bench.cpu: the arithmetic of paired, alternated repeats, and the cores' busy fractions from /proc/stat."""

from __future__ import annotations

import os
import time

import pytest

from bench.cpu import (
    CpuMeter,
    WindowMeter,
    arm_order,
    busy,
    busy_total,
    format_busy,
    median_busy,
    paired,
    parse_proc_stat,
    read_cpu,
    repeats_note,
)

STAT_BEFORE = """cpu  100 10 50 800 20 5 5 10 0 0
cpu0 60 10 20 400 10 0 0 0 0 0
cpu1 40 0 30 400 10 5 5 10 0 0
intr 12345 0 0
ctxt 999
"""
STAT_AFTER = """cpu  190 10 60 840 20 5 5 10 0 0
cpu0 140 10 20 410 10 0 0 0 0 0
cpu1 50 0 40 430 10 5 5 10 0 0
intr 12400 0 0
"""


def test_paired_ratios_are_each_repeat_over_its_own_baseline():
    figures = paired([120.0, 90.0, 150.0, 100.0, 80.0], [100.0, 60.0, 100.0, 100.0, 100.0])
    assert figures["ratios"] == [1.2, 1.5, 1.5, 1.0, 0.8]
    assert figures["median"] == 1.2  # the median of the ratios, not 100 / 100 (the ratio of the medians)
    assert (figures["min"], figures["max"]) == (0.8, 1.5)
    assert paired([3.0, 1.0], [2.0, 1.0])["median"] == 1.25  # an even count: the mean of the middle two
    with pytest.raises(ValueError):
        paired([1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        paired([], [])


def test_arms_alternate_so_that_none_always_goes_first():
    assert [arm_order(("a", "b"), r) for r in range(4)] == [("a", "b"), ("b", "a"), ("a", "b"), ("b", "a")]
    orders = [arm_order(("s", "p", "d"), r) for r in range(6)]
    assert orders[:2] == [("s", "p", "d"), ("d", "p", "s")]
    for arm in "spd":  # over an even number of repeats every arm's mean position is the middle
        assert sum(order.index(arm) for order in orders) == 6
    assert repeats_note(5) is None and "smoke" in repeats_note(3)


def test_busy_fractions_from_proc_stat_text():
    before, after = parse_proc_stat(STAT_BEFORE), parse_proc_stat(STAT_AFTER)
    assert before.cores == ((90, 500), (90, 500)) and before.total == (180, 1000)
    # cpu0: 80 busy jiffies of 90; cpu1: 20 of 50 (idle and iowait are idle, steal and irq busy).
    assert busy(before, after) == [0.889, 0.4]
    assert busy_total(before, after) == pytest.approx(100 / 140)
    assert busy(None, after) is None and busy_total(before, None) is None
    assert median_busy([[0.5, 0.9], None, [0.7, 0.1], [0.6, 0.2]]) == [0.6, 0.2]
    assert median_busy([None]) is None
    assert format_busy([0.889, 0.4]) == "cores busy 89%/40%" and format_busy(None) == "cores busy unknown"


@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="no /proc/stat here")
def test_busy_fractions_of_this_machine_s_cores(tmp_path):
    first = read_cpu()
    assert first is not None and len(first.cores) >= 1
    meter = CpuMeter()
    meter.start()
    end = time.process_time() + 0.05
    while time.process_time() < end:  # keep one core busy for a while: the counters move
        pass
    cores = meter.stop()
    assert cores is not None and len(cores) == len(first.cores)
    assert all(0.0 <= c <= 1.0 for c in cores)
    assert sum(cores) > 0  # this process ran on some core
    window = WindowMeter()
    window({}, [(0.0, 1)])
    window({}, [(0.0, 1)])  # no new sample: not read again
    assert window.cores is None
    end = time.process_time() + 0.05
    while time.process_time() < end:
        pass
    window({}, [(0.0, 1), (1.0, 2)])
    assert window.cores is not None and len(window.cores) == len(first.cores)
    assert read_cpu(tmp_path / "no-such-stat") is None
