"""`swarm launch --mode fly` from the command line: it flies the given (or shipped) policies over Zenoh, records
the session, draws and prints the last episode's paths, and refuses a scenario with no policies before starting
anything."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from swarm.recording.inspection import inspect_recording
from tests.agents.test_launch_cli import gone, pids_in


def moving_policy(folder: Path) -> Path:
    """An untrained learner checkpoint whose first greedy action on `tiny` is front: its UAV leaves the start."""
    from training.checkpoint import save_learner
    from training.config import make_config
    from training.learner import Learner
    from world import ACTION_NAMES, make_env

    env = make_env("tiny")
    frame = env.reset(seed=0)[0]["uav_0"]
    env.close()
    config = make_config("c51-duel", "cpu", buffer_size=64, batch_size=8, learning_starts=10)
    front = ACTION_NAMES.index("front")
    learner = next(ln for ln in (Learner(config, seed=s) for s in range(200)) if ln.greedy_action(frame) == front)
    folder.mkdir(parents=True)
    save_learner(learner, folder / "uav0.pt", run_dir=folder, frames_dir=Path("replay"), segments=[])
    return folder


def fly(tmp_path: Path, *extra: str, timeout: float = 180) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "swarm.cli", "launch", "--scenario", "tiny", "--agents", "1", "--mode", "fly",
               "--run", "flycli", "--out", str(tmp_path / "run"), *extra]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout)


def test_fly_records_the_session_and_prints_and_draws_the_paths(tmp_path):
    policies = moving_policy(tmp_path / "policies")
    done = fly(tmp_path, "--policy-dir", str(policies), "--episodes", "2")
    out = done.stdout + done.stderr
    assert done.returncode == 0, out
    pids = pids_in(out)
    assert len(pids) == 3 and all(gone(pid) for pid in pids)  # the world (the run's router), recorder, agent
    assert "launch: 2 episodes" in out
    assert len(re.findall(r"^episode \d+: (success|failure) in \d+ steps", out, re.MULTILINE)) == 2

    recording = tmp_path / "run" / "session.mcap"
    found = inspect_recording(recording)
    assert found.finished and len(found.ended_episodes) == 2

    picture = tmp_path / "run" / "paths.png"
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "paths of episode 1 (" in out and str(picture) in out
    line = re.search(r"^  uav_0: (\w+) after (\d+) steps, (\d+) m: (.*)$", out, re.MULTILINE)
    assert line, out
    outcome, steps, metres, corners = line.groups()
    assert outcome in ("arrived", "collision", "out_of_bounds", "time_limit")
    first = re.match(r"\((\d+),(\d+)\)", corners)
    assert first and abs(int(first.group(1)) - 4) <= 1 and abs(int(first.group(2)) - 12) <= 1  # tiny's start
    assert int(steps) >= 1 and int(metres) >= 4  # it moved: its first action is front


def test_no_record_flies_without_a_recording(tmp_path):
    policies = moving_policy(tmp_path / "policies")
    done = fly(tmp_path, "--policy-dir", str(policies), "--episodes", "1", "--no-record")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "recorder (pid" not in done.stdout
    assert not (tmp_path / "run" / "session.mcap").exists() and not (tmp_path / "run" / "paths.png").exists()


def test_a_scenario_without_shipped_policies_is_refused_before_anything_starts(tmp_path):
    done = fly(tmp_path, timeout=60)
    assert done.returncode == 2
    assert "no shipped policies for scenario 'tiny'" in done.stderr
    assert "(pid" not in done.stdout + done.stderr


def test_record_and_no_record_together_are_refused(tmp_path):
    done = fly(tmp_path, "--record", str(tmp_path / "x.mcap"), "--no-record", timeout=60)
    assert done.returncode == 2
    assert "--record and --no-record contradict each other" in done.stderr
    assert "(pid" not in done.stdout + done.stderr
