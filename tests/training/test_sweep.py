"""swarm sweep: a grid of tiny trials on Ray that completes, tabulates, skips what is done, reports a failing
trial, stops cleanly on Ctrl-C, and resumes after its driver was killed without running a finished trial again."""

from __future__ import annotations

import csv
import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from swarm.cli import main
from swarm.sweep import _progress_line, load_spec, remaining_work, run_sweep, start_order
from training.tensorboard import read_scalars


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[str]:
    """One local Ray instance of two CPUs for the module's sweeps (which use it as it is), shut down after them."""
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
             object_store_memory=128 * 2**20, _system_config={"kill_child_processes_on_worker_exit": False})
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
    assert not ray.is_initialized()


def _spec(tmp_path: Path, text: str, name: str = "spec") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'out = "{tmp_path / name}"\n' + text)
    return path


def _state(folder: Path) -> dict:
    return json.loads((folder / "trial.json").read_text())


def _wait(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


GRID = """command = "train"
[base]
scenario = "tiny"
steps = 200
log-every = 100
[grid]
algo = ["dqn", "duel"]
seed = [0, 1]
[eval]
episodes = 2
"""


def test_two_by_two_sweep_completes_tabulates_and_skips_what_is_done(tmp_path: Path, ray_cluster: str,
                                                                     capsys: pytest.CaptureFixture) -> None:
    path = _spec(tmp_path, GRID)
    assert main(["sweep", str(path), "--check"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed[0].endswith("4 trials of swarm train, 0 done, 4 to run") and "swarm train" in listed[1]
    spec = load_spec(path)
    said: list[str] = []
    summary = run_sweep(spec, say=said.append, progress_every_s=1.0)
    assert summary["done"] == 4 and summary["failed"] == 0 and not summary["interrupted"], said
    names = ["algo-dqn_seed-0", "algo-dqn_seed-1", "algo-duel_seed-0", "algo-duel_seed-1"]
    assert [t.name for t in spec.trials] == names
    table = _rows(spec.out / "results.csv")
    assert [r["trial"] for r in table] == names and {r["state"] for r in table} == {"done"}
    assert [(r["algo"], r["seed"]) for r in table] == [("dqn", "0"), ("dqn", "1"), ("duel", "0"), ("duel", "1")]
    for row in table:
        assert row["steps"] == "200" and row["eval_episodes"] == "2"
        assert 0.0 <= float(row["eval_success"]) <= 1.0 and float(row["steps_per_s"]) > 0
    trials = json.loads((spec.out / "results.json").read_text())["trials"]
    assert [t["settings"] for t in trials][1] == {"scenario": "tiny", "steps": 200, "log-every": 100, "algo": "dqn",
                                                   "seed": 1}
    for name in names:
        folder = spec.out / name
        assert [r["step"] for r in _rows(folder / "run" / "metrics.csv")] == ["100", "200"]
        assert json.loads((folder / "eval.json").read_text())["episodes"] == 2
        assert read_scalars(folder / "run")["mission/success_rate"]  # TensorBoard sees every trial's run
    assert any(line.startswith("[") and "done" in line and "ETA" in line for line in said)  # a progress line

    logs = {name: (spec.out / name / "log.txt").read_text() for name in names}
    again: list[str] = []
    summary = run_sweep(load_spec(_spec(tmp_path, GRID)), say=again.append)
    assert summary["done"] == 4 and "4 done before, 0 to run" in again[0]
    assert {name: (spec.out / name / "log.txt").read_text() for name in names} == logs  # nothing ran again
    assert all(_state(spec.out / name)["attempts"] == 1 for name in names)
    capsys.readouterr()
    assert main(["sweep", str(path), "--check"]) == 0  # --check says so too
    listed = capsys.readouterr().out.splitlines()
    assert listed[0].endswith("4 trials of swarm train, 4 done, 0 to run")
    assert listed[1:] == [f"  {name} (1 CPUs): done, skipped" for name in names]


def test_a_failing_trial_is_reported_and_the_others_finish(tmp_path: Path, ray_cluster: str) -> None:
    spec = load_spec(_spec(tmp_path, """command = "train"
[base]
steps = 100
log-every = 100
algo = "dqn"
[grid]
scenario = ["tiny", "no-such-scenario"]
"""))
    said: list[str] = []
    summary = run_sweep(spec, say=said.append)
    assert summary["done"] == 1 and summary["failed"] == 1
    failed = _state(spec.out / "scenario-no-such-scenario")
    assert failed["state"] == "failed" and failed["returncode"] == 2 and "no-such-scenario" in failed["error"]
    report = "\n".join(said)
    assert "scenario-no-such-scenario: FAILED (exit status 2)" in report and "no-such-scenario" in report.split(
        "FAILED")[1]
    assert _state(spec.out / "scenario-tiny")["state"] == "done"
    assert [r["state"] for r in _rows(spec.out / "results.csv")] == ["done", "failed"]


STOPPED = """command = "train"
[base]
scenario = "tiny"
algo = "dqn"
log-every = 250
[[grid]]
steps = [200]
seed = [0]
[[grid]]
steps = [3000]
seed = [1]
"""


def test_ctrl_c_stops_at_a_checkpoint_and_a_killed_sweep_resumes(tmp_path: Path, ray_cluster: str) -> None:
    path = _spec(tmp_path, STOPPED)
    spec = load_spec(path)
    short, long = spec.out / "steps-200_seed-0", spec.out / "steps-3000_seed-1"

    def sweep() -> subprocess.Popen:  # swarm sweep joining the module's Ray instance
        return subprocess.Popen([sys.executable, "-m", "swarm.cli", "sweep", str(path), "--address", ray_cluster,
                                 "--progress-every", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def done(folder: Path) -> bool:
        return (folder / "trial.json").is_file() and _state(folder)["state"] == "done"

    # Ctrl-C: the running trial finishes its step and checkpoints there; the command exits with 130.
    driver = sweep()
    try:
        _wait(lambda: done(short) and len(_rows(long / "run" / "metrics.csv")) >= 1, 60, "the first trial and a row")
        driver.send_signal(signal.SIGINT)
        out, _ = driver.communicate(timeout=60)
    finally:
        driver.kill()
    assert driver.returncode == 130, out
    assert _state(long)["state"] == "interrupted"
    stopped_at = json.loads((long / "run" / "checkpoint.json").read_text())["step"]
    assert f"SIGINT: stopped at step {stopped_at}, checkpointed" in (long / "log.txt").read_text()
    assert 250 <= stopped_at < 3000

    # Killed (SIGKILL) while the resumed trial runs: its process still stops at a checkpoint (SIGTERM, from its
    # Ray task's end), and nothing is left running.
    driver = sweep()
    try:
        _wait(lambda: (long / "log.txt").read_text().count("--- sweep attempt") == 2 and (long / "child.pid").is_file()
              and len(_rows(long / "run" / "metrics.csv")) > stopped_at // 250, 60, "the resumed trial to run on")
        child = int((long / "child.pid").read_text())
        driver.kill()
        driver.wait(timeout=10)
    finally:
        driver.kill()
    _wait(lambda: not _alive(child), 30, "the killed sweep's trial process to end")
    log = (long / "log.txt").read_text()
    assert "SIGTERM: stopped at step" in log and f"swarm train --resume {long / 'run'}" in log

    # Run again: the finished trial is not run again, the interrupted one resumes from its checkpoint.
    said: list[str] = []
    summary = run_sweep(load_spec(path), say=said.append)
    assert summary["done"] == 2, said
    assert _state(short)["attempts"] == 1 and (short / "log.txt").read_text().count("--- sweep attempt") == 1
    assert _state(long)["attempts"] == 3
    assert [int(r["step"]) for r in _rows(long / "run" / "metrics.csv")] == list(range(250, 3001, 250))
    assert any("resumed from its checkpoint at step" in line for line in said)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone too
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("text, message", [
    ('command = "fly"\n[grid]\nseed = [0]\n', "command = 'fly' is unknown: one of train, distill, launch, eval"),
    ('command = "train"\n', "the grid is empty"),
    ('command = "train"\n[grid]\n', "the grid is empty"),
    ('command = "train"\n[grid]\nseed = []\n', "must be a non-empty list"),
    ('command = "train"\n[grid]\nlearning-rate = [0.1]\n', "'learning-rate' is not an option of swarm train"),
    ('command = "train"\n[grid]\nalgo = ["c52"]\n', "argument --algo: invalid choice: 'c52'"),
    ('command = "train"\n[grid]\nsteps = ["many"]\n', "argument --steps: invalid int value: 'many'"),
    ('command = "train"\n[base]\nout = "x"\n[grid]\nseed = [0]\n', "'out' is set by the sweep itself"),
    ('command = "eval"\n[grid]\nepisodes = [1]\n[base]\nsource = "x"\njson = true\n', "'json' is set by the sweep"),
    ('command = "train"\n[grid]\nseed = [0]\n[eval]\nepisode = 3\n', "'episode' is not an option of swarm eval"),
    ('command = "train"\nworkers = 3\n[grid]\nseed = [0]\n', "unknown key(s) workers"),
])
def test_bad_specs_are_one_line_errors_before_anything_starts(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                               text: str, message: str) -> None:
    path = _spec(tmp_path, text)
    with pytest.raises(ValueError, match=None) as error:
        load_spec(path)
    assert message in str(error.value) and "\n" not in str(error.value)
    assert main(["sweep", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm sweep: error: ") and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "spec").exists()  # no folder, no trial


def test_a_trial_folder_with_other_settings_is_refused(tmp_path: Path) -> None:
    spec = load_spec(_spec(tmp_path, GRID))
    folder = spec.out / spec.trials[0].name
    folder.mkdir(parents=True)
    record = {**spec.trials[0].record(), "settings": {**spec.trials[0].settings, "steps": 100}}
    (folder / "trial.json").write_text(json.dumps({"record": record, "state": "done", "attempts": 1}))
    with pytest.raises(ValueError, match="ran with other settings \\(steps 100 -> 200\\)"):
        run_sweep(spec, say=lambda line: None)


def test_the_largest_remaining_trials_start_first(tmp_path: Path) -> None:
    """A resumed trial that is nearly done goes after those with the most left to run (steps, from its
    checkpoint), so that a sweep's last trials are short and its cores stay busy to the end."""
    spec = load_spec(_spec(tmp_path, GRID))
    nearly, half = spec.trials[0], spec.trials[1]
    for trial, step in ((nearly, 180), (half, 100)):
        trial.run_dir.mkdir(parents=True)
        (trial.run_dir / "config.toml").write_text("steps = 200\n")
        (trial.run_dir / "checkpoint.json").write_text(json.dumps({"step": step}))
    assert [remaining_work(t) for t in spec.trials] == [20.0, 100.0, 200.0, 200.0]
    order = [t.name for t in start_order(spec.trials)]
    assert order == [spec.trials[2].name, spec.trials[3].name, half.name, nearly.name]


def test_the_eta_counts_a_waiting_trials_steps_left_from_its_checkpoint(tmp_path: Path) -> None:
    """Two trials run at 10 steps/s with 100 steps left each; of the two waiting on two cores, one resumes with
    20 steps left and one is new with 200: 10 s + (20 + 200) / 10 s over two cores is 0:00:21, not four whole
    trials' time."""
    spec = load_spec(_spec(tmp_path, GRID))
    pending = {i: trial for i, trial in enumerate(spec.trials)}
    running = {t.name: {"unit": "step", "done": 100, "total": 200, "rate": 10.0, "elapsed_s": 10.0}
               for t in spec.trials[:2]}
    counts = {"done": 0, "failed": 0, "interrupted": 0}
    left = {spec.trials[2].name: 20.0, spec.trials[3].name: 200.0}
    line = _progress_line(running, pending, counts, [], 30.0, 2.0, left)
    assert line == "[0:00:30] 0 done, 2 running, 0 failed, 2 waiting | 20 steps/s | ETA 0:00:21", line
    # Without the waiting trials' sizes each counts as a whole trial (20 s): (10 + 10 + 20 + 20) / 2 = 30 s.
    assert _progress_line(running, pending, counts, [], 30.0, 2.0).endswith("ETA 0:00:30")


def test_a_trial_being_evaluated_is_shown_so_and_its_stale_rate_is_not_counted(tmp_path: Path) -> None:
    """A trial whose steps are all done and whose swarm eval runs: its last training rate is not summed, it has
    no training left, and the ETA says it leaves the evaluations out."""
    spec = load_spec(_spec(tmp_path, GRID))
    pending = {i: trial for i, trial in enumerate(spec.trials[:2])}
    running = {spec.trials[0].name: {"unit": "step", "done": 200, "total": 200, "rate": 50.0, "elapsed_s": 9.0,
                                     "evaluating": True},
               spec.trials[1].name: {"unit": "step", "done": 100, "total": 200, "rate": 10.0, "elapsed_s": 10.0}}
    counts = {"done": 0, "failed": 0, "interrupted": 0}
    line = _progress_line(running, pending, counts, [], 12.0, 2.0, {}, evaluates=True)
    assert line == ("[0:00:12] 0 done, 2 running (1 evaluating), 0 failed, 0 waiting | 10 steps/s | "
                    "ETA 0:00:10 + evaluation"), line
