"""`swarm launch` from the command line: it runs, ends, and leaves no process behind, also on Ctrl-C."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import pytest


def pids_in(text: str) -> list[int]:
    return [int(p) for p in re.findall(r"\(pid (\d+)\)", text)]


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # A child that exited but was not reaped yet is a zombie: it is stopped too.
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().split()[2] == "Z"


def launch(tmp_path, *extra: str) -> subprocess.Popen:
    command = [sys.executable, "-m", "swarm.cli", "launch", "--scenario", "tiny", "--agents", "1", "--run", "cli",
               "--out", str(tmp_path / "run"), *extra]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


# One hop (default): the world is the router; --router: a separate router process the world joins.
HOPS = pytest.mark.parametrize(
    ("flags", "processes"),
    [((), ["world", "uav0"]), (("--router",), ["router", "uav0", "world"])],
    ids=["one-hop", "separate-router"],
)


def names_in(text: str) -> list[str]:
    return re.findall(r"^(\w+) \(pid \d+\)", text, flags=re.MULTILINE)


@HOPS
def test_launch_trains_to_the_end_and_stops_everything(tmp_path, flags, processes):
    process = launch(tmp_path, "--steps", "150", *flags)
    out, _ = process.communicate(timeout=180)
    assert process.returncode == 0, out
    pids = pids_in(out)
    assert names_in(out) == processes  # in the order they started
    assert all(gone(pid) for pid in pids)
    assert re.search(r"launch: \d+ episodes", out)
    assert (tmp_path / "run" / "agents" / "uav0" / "learner.pt").exists()  # the agent checkpointed on its way out


@HOPS
def test_ctrl_c_stops_every_process_and_exits_0(tmp_path, flags, processes):
    process = launch(tmp_path, "--steps", "1000000", *flags)
    lines = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        lines.append(line)
        if line.startswith(f"{processes[-1]} (pid"):
            break
    process.send_signal(signal.SIGINT)
    out, _ = process.communicate(timeout=60)
    text = "".join(lines) + out
    assert process.returncode == 0, text
    pids = pids_in(text)
    assert len(pids) == len(processes) and all(gone(pid) for pid in pids)


def test_agent_count_must_match_the_scenario(tmp_path):
    process = launch(tmp_path, "--agents", "2", "--steps", "10")
    out, _ = process.communicate(timeout=60)
    assert process.returncode == 2
    assert "scenario 'tiny' has 1 UAVs, but --agents is 2" in out


def test_a_used_run_folder_is_refused(tmp_path):
    (tmp_path / "run" / "agents").mkdir(parents=True)
    process = launch(tmp_path, "--steps", "10")
    out, _ = process.communicate(timeout=60)
    assert process.returncode == 2 and "already holds a training session" in out
