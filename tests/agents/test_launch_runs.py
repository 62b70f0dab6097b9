"""`swarm launch` checks every argument before it starts a process, gives each launch its own run folder
(runs/latest points at the newest), refuses to reuse a folder unless --overwrite, and reports a recorder that
exited and what the recording holds of the session."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from swarm.recording.inspection import inspect_recording
from tests.agents.test_fly_cli import moving_policy
from tests.agents.test_launch_cli import gone, pids_in


def launch(cwd: Path, *args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "swarm.cli", "launch", "--scenario", "tiny", "--agents", "1", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, cwd=cwd)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--mode", "fly", "--steps", "-5"], "steps=-5 is out of range"),
        (["--mode", "fly", "--episodes", "-1"], "episodes=-1 is out of range"),
        (["--mode", "fly", "--episodes", "0"], "episodes=0 is out of range"),
        (["--mode", "train", "--steps", "0"], "steps=0 is out of range"),
        (["--mode", "fly", "--lockstep-timeout-s", "0"], "lockstep_timeout_s=0.0 is out of range"),
        (["--mode", "fly", "--rate", "-1"], "rate_hz=-1.0 is out of range"),
        (["--mode", "fly", "--rate", "nan"], "rate_hz=nan is out of range"),
        (["--mode", "train", "--checkpoint-every", "0"], "checkpoint_every=0 is out of range"),
        (["--mode", "fly", "--port", "70000"], "port=70000 is out of range"),
        (["--mode", "fly", "--run", "a/b"], "run name 'a/b' contains /"),
        (["--mode", "train", "--run", ".."], "run name '..' cannot be used as a folder name"),
    ],
)
def test_bad_arguments_are_refused_before_anything_starts_or_is_written(tmp_path, flags, message):
    previous = tmp_path / "runs" / "swarm-20250101-000000"
    previous.mkdir(parents=True)
    (previous / "session.mcap").write_bytes(b"a good session")
    done = launch(tmp_path, *flags, timeout=60)
    assert done.returncode == 2, done.stdout + done.stderr
    assert message in done.stderr
    assert "(pid" not in done.stdout + done.stderr
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == [previous.name]
    assert (previous / "session.mcap").read_bytes() == b"a good session"


def test_each_launch_gets_its_own_folder_and_a_used_one_is_refused(tmp_path):
    policies = moving_policy(tmp_path / "policies")
    other = tmp_path / "runs" / "gen-other"
    other.mkdir(parents=True)
    (other / "metrics.csv").write_text("step\n")
    fly = ["--mode", "fly", "--policy-dir", str(policies), "--episodes", "1"]
    first = launch(tmp_path, *fly)
    assert first.returncode == 0, first.stdout + first.stderr
    second = launch(tmp_path, *fly)
    assert second.returncode == 0, second.stdout + second.stderr

    runs = tmp_path / "runs"
    folders = sorted(p for p in runs.iterdir() if p.name.startswith("swarm-"))
    assert len(folders) == 2
    for folder in folders:
        assert re.fullmatch(r"swarm-\d{8}-\d{6}(-\d+)?", folder.name)
        assert inspect_recording(folder / "session.mcap").finished
        assert (folder / "paths.png").exists()
    latest = runs / "latest"
    assert latest.is_symlink() and latest.resolve() == folders[-1].resolve()
    assert (other / "metrics.csv").read_text() == "step\n"
    assert str(folders[-1].relative_to(tmp_path)) in second.stdout

    # Naming a folder that holds a session: refused before anything starts, unless --overwrite.
    before = (folders[0] / "session.mcap").read_bytes()
    again = launch(tmp_path, *fly, "--out", str(folders[0]), timeout=60)
    assert again.returncode == 2 and "already holds a session" in again.stderr and "(pid" not in again.stdout
    assert (folders[0] / "session.mcap").read_bytes() == before
    replaced = launch(tmp_path, *fly, "--out", str(folders[0]), "--overwrite")
    assert replaced.returncode == 0, replaced.stdout + replaced.stderr
    assert inspect_recording(folders[0] / "session.mcap").finished


def test_a_recorder_that_exits_is_reported_with_the_recordings_coverage(tmp_path):
    policies = moving_policy(tmp_path / "policies")
    command = [sys.executable, "-m", "swarm.cli", "launch", "--scenario", "tiny", "--agents", "1", "--mode", "fly",
               "--policy-dir", str(policies), "--episodes", "30", "--out", str(tmp_path / "run")]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines = []
    recorder = None
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        lines.append(line)
        found = re.match(r"recorder \(pid (\d+)\)", line)
        if found:
            recorder = int(found.group(1))
        if line.startswith("episode 1:"):
            break
    assert recorder is not None, "".join(lines)
    os.kill(recorder, signal.SIGKILL)
    out, _ = process.communicate(timeout=180)
    text = "".join(lines) + out
    assert process.returncode == 0, text
    assert all(gone(pid) for pid in pids_in(text))
    assert re.search(r"recorder exited with status -9 during episode \d+", text), text
    coverage = re.search(r"recording \S+session.mcap: (\d+) of (\d+) episodes recorded; NOT finished", text)
    assert coverage, text
    recorded, ran = map(int, coverage.groups())
    assert ran == 30 and recorded < ran
    assert "the recorder exited early with status -9" in text


def test_no_record_says_why_there_is_no_paths_picture(tmp_path):
    policies = moving_policy(tmp_path / "policies")
    done = launch(tmp_path, "--mode", "fly", "--policy-dir", str(policies), "--episodes", "1", "--no-record",
                  "--out", str(tmp_path / "run"))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "no paths picture: --no-record" in done.stdout
    assert not (tmp_path / "run" / "paths.png").exists()


def test_the_progress_bar_has_a_total_an_eta_and_one_rate(tmp_path):
    from swarm.launcher import progress_plan

    assert progress_plan(500, None) == (500, "step") and progress_plan(500, 3) == (500, "step")
    assert progress_plan(None, 3) == (3, "episode") and progress_plan(None, None) == (None, "step")
    policies = moving_policy(tmp_path / "policies")
    done = launch(tmp_path, "--mode", "fly", "--policy-dir", str(policies), "--episodes", "3", "--no-record",
                  "--out", str(tmp_path / "run"))
    assert done.returncode == 0, done.stdout + done.stderr
    bar = done.stderr.replace("\r", "\n").splitlines()
    final = [line for line in bar if re.search(r"\b3/3 \[\d\d:\d\d<\d\d:\d\d, ", line)]
    assert final, done.stderr
    assert all(line.count("/s") <= 1 for line in bar), done.stderr
    assert "steps/s" not in done.stderr
    trained = launch(tmp_path, "--mode", "train", "--steps", "60", "--out", str(tmp_path / "train"))
    assert trained.returncode == 0, trained.stdout + trained.stderr
    assert re.search(r"\b60/60 \[", trained.stderr.replace("\r", "\n")), trained.stderr
