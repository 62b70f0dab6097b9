"""`swarm sweep SPEC.toml`: a grid of trials, each one `swarm train`, `swarm distill`, `swarm launch --mode train` or
`swarm eval` with its own settings, run on Ray, resumable, with one results table at the end.

A spec names the command, the sweep's folder, the settings every trial shares (``[base]``) and the grid
(``[grid]``: every combination of its lists is a trial; ``[[grid]]`` tables: the union of their combinations),
and optionally a greedy evaluation run after each trial (``[eval]``, `swarm eval`'s options)::

    command = "train"                # train | distill | launch | eval
    out = "runs/sweeps/algos-s1"     # the sweep's folder (default: runs/sweeps/<the spec's name>)
    cpus = 1                         # CPUs each trial holds (default 1; a launch trial: its agents + 1)

    [base]                           # the command's long options, without the dashes
    scenario = "s1"
    steps = 200000

    [grid]
    algo = ["c51-duel", "duel", "dqn"]
    seed = [0, 1, 2]

    [eval]
    episodes = 200

Every setting is checked against the command's own options (and its values against their types and choices)
before anything starts; a bad spec is a one-line error.

The sweep's folder holds ``spec.toml`` (the spec last run), ``results.csv`` and ``results.json`` (every trial's
settings and final figures), and one folder per trial, named by its grid settings (``algo-dqn_seed-1``)::

    trial.json   its settings, state (queued, done, failed, interrupted), attempts, figures
    log.txt      what the command printed, every attempt
    run/         the command's run folder (swarm train --out ...), with its checkpoints and TensorBoard events
    eval.json    the final evaluation's swarm eval --json result (an eval trial: its result)

Running the same spec again skips the trials that are done and runs the others again: a train trial resumes from
its run's last checkpoint (`swarm train --resume`), a distill trial from its last iteration (`swarm distill
--resume`); a launch trial starts again (`swarm launch` does not resume a session) and an eval trial is flown
again. A trial that fails is reported with its log's last lines; the others go on.

Each trial is a Ray task holding its CPUs, which runs the command in a child process (`python -m swarm.sweep
child ...`, in its own session, ended with the task that started it: ``PR_SET_PDEATHSIG``). Without ``address``
the sweep starts a local Ray instance and stops it at the end; ``address="auto"`` or ``"HOST:PORT"`` joins a
cluster (`ray start --head` on one machine, `ray start --address HOST:PORT` on the others), whose nodes must see
the sweep's folder at the same path (a shared file system) and have the project installed.

Ctrl-C (SIGINT) or SIGTERM: every running trial is sent SIGINT; `swarm train` finishes its step and checkpoints
there, the others stop at their last checkpoint; trials not yet started are not started. A second Ctrl-C stops
the tasks at once.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.cpu import CpuTimes, busy_total, read_cpu

COMMANDS = ("train", "distill", "launch", "eval")
SPEC_KEYS = {"command", "out", "cpus", "base", "grid", "eval", "description", "seed_key"}
MANAGED = {
    "train": {"out", "resume", "no_progress"},
    "distill": {"out", "resume"},
    "launch": {"out", "overwrite", "mode"},
    "eval": {"json", "run"},
}
"""Options the sweep sets itself (the run folder, resuming, machine-readable output)."""
TRIAL_FILE = "trial.json"
LOG_FILE = "log.txt"
RUN_DIR = "run"
EVAL_FILE = "eval.json"
RESULTS_CSV = "results.csv"
RESULTS_JSON = "results.json"
LOCK_FILE = ".sweep.lock"
STOP_WAIT_S = 120.0
"""How long a trial may take to stop after its SIGINT (a checkpoint with a large replay) before SIGTERM."""
TAIL_LINES = 12
STEP_MARK = "--- sweep command "
ATTEMPT_MARK = "--- sweep attempt "
STOP_FILE = ".stop"
OUTCOME_FILE = "outcome.json"
STARTED_FILE = "started.json"
PR_SET_PDEATHSIG = 1


# --- the spec --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trial:
    """One trial: a command with its settings (option name -> value, as in the spec) in a folder of its own."""

    name: str
    command: str
    settings: dict[str, Any]
    grid: dict[str, Any]
    """The settings the grid gave it (its name), the rest coming from the base."""
    cpus: float
    eval: dict[str, Any] | None
    folder: Path

    @property
    def run_dir(self) -> Path:
        return self.folder / RUN_DIR

    def record(self) -> dict[str, Any]:
        """What identifies the trial's work: a second run of the sweep must find the same."""
        return {"command": self.command, "settings": self.settings, "eval": self.eval}


@dataclass
class Spec:
    path: Path
    command: str
    out: Path
    trials: list[Trial]
    seed_key: str = "seed"
    text: str = ""


def load_spec(path: Path, out: Path | None = None) -> Spec:
    """The trials of a spec file, every setting checked against the command's options; ``out`` overrides the
    spec's folder. Raises ValueError (one line) or FileNotFoundError."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: give a sweep spec (TOML)")
    text = path.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path} is not TOML: {exc}") from None
    unknown = sorted(set(data) - SPEC_KEYS)
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {', '.join(unknown)}: a spec has {', '.join(sorted(SPEC_KEYS))}")
    command = data.get("command")
    if command not in COMMANDS:
        raise ValueError(f"{path}: command = {command!r} is unknown: one of {', '.join(COMMANDS)}")
    base = data.get("base", {})
    if not isinstance(base, dict):
        raise ValueError(f"{path}: [base] must be a table of settings")
    grids = data.get("grid")
    if isinstance(grids, dict):
        grids = [grids]
    if not grids or not isinstance(grids, list) or not all(isinstance(g, dict) for g in grids) or not any(grids):
        raise ValueError(f"{path}: the grid is empty: give [grid] with at least one setting and its values, "
                         "e.g. seed = [0, 1, 2]")
    folder = Path(out if out is not None else data.get("out", Path("runs") / "sweeps" / path.stem)).absolute()
    evaluation = data.get("eval")
    if evaluation is not None and (not isinstance(evaluation, dict) or command == "eval"):
        raise ValueError(f"{path}: [eval] must be a table of swarm eval options, after a train, distill or launch "
                         "trial")
    parser = _command_parser(command)
    if evaluation is not None:
        _argv(_command_parser("eval"), "eval", {"source": "RUN", **evaluation}, f"{path}: [eval]")
    cpus_given = data.get("cpus")
    if cpus_given is not None and (isinstance(cpus_given, bool) or not isinstance(cpus_given, (int, float))
                                   or cpus_given <= 0):
        raise ValueError(f"{path}: cpus = {cpus_given!r} must be a number above 0")
    trials: dict[str, Trial] = {}
    for number, grid in enumerate(grids):
        for key, values in grid.items():
            if not isinstance(values, list) or not values:
                raise ValueError(f"{path}: grid setting {key} = {values!r} must be a non-empty list of values")
        keys = list(grid)
        for combination in itertools.product(*(grid[k] for k in keys)):
            chosen = dict(zip(keys, combination, strict=True))
            settings = {**base, **chosen}
            name = trial_name(chosen)
            label = f"{path}: trial {name}"
            _argv(parser, command, settings, label)  # every setting and value, as the command would read it
            cpus = float(cpus_given) if cpus_given is not None else _default_cpus(command, settings)
            trial = Trial(name, command, settings, chosen, cpus, evaluation, folder / name)
            if name in trials and trials[name].settings != settings:
                raise ValueError(f"{path}: two trials are named {name} with different settings (grid table "
                                 f"{number + 1}): give their grids a setting that tells them apart")
            trials.setdefault(name, trial)
    seed_key = str(data.get("seed_key", "seed"))
    return Spec(path.absolute(), command, folder, list(trials.values()), seed_key, text)


def trial_name(grid: dict[str, Any]) -> str:
    """A folder name from a trial's grid settings: ``algo-dqn_seed-1``."""
    parts = []
    for key, value in grid.items():
        shown = json.dumps(value) if isinstance(value, (list, dict)) else str(value).lower() if isinstance(
            value, bool) else str(value)
        shown = re.sub(r"[^A-Za-z0-9.+=-]+", "-", Path(shown).name if "/" in shown else shown).strip("-")
        parts.append(f"{key.replace('_', '-')}-{shown or 'x'}")
    return "_".join(parts)


def _default_cpus(command: str, settings: dict[str, Any]) -> float:
    if command != "launch":
        return 1.0
    agents = 1 if settings.get("policy") == "sp" else int(settings.get("agents", 3))
    return float(agents + 1 + bool(settings.get("router")))  # the agents, the world, a separate router


def _command_parser(command: str) -> argparse.ArgumentParser:
    from swarm.cli import build_parser

    parser = build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[command]
    raise RuntimeError("the swarm command line has no sub-commands")  # pragma: no cover


def _argv(parser: argparse.ArgumentParser, command: str, settings: dict[str, Any], label: str) -> list[str]:
    """The command-line options of ``settings``, parsed by the command's own parser (so that an unknown option,
    a bad type or a value outside the choices is an error here, before anything runs)."""
    by_dest = {a.dest: a for a in parser._actions}
    argv: list[str] = []
    positional: list[str] = []
    for key, value in settings.items():
        dest = key.replace("-", "_")
        if command == "eval" and dest == "source":
            positional.append(str(value))
            continue
        action = by_dest.get(dest)
        if action is None or not action.option_strings or dest == "help":
            raise ValueError(f"{label}: {key!r} is not an option of swarm {command} (swarm {command} --help lists "
                             "them)")
        if dest in MANAGED[command]:
            if command == "launch" and dest == "mode" and value == "train":
                continue
            raise ValueError(f"{label}: {key!r} is set by the sweep itself (each trial's run folder, resuming, "
                             f"{'only --mode train' if dest == 'mode' else 'its output'})")
        option = max(action.option_strings, key=len)
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
            if not isinstance(value, bool):
                raise ValueError(f"{label}: {key} = {value!r}: a switch takes true or false")
            if value == isinstance(action, argparse._StoreTrueAction):
                argv.append(option)
            continue
        values = value if isinstance(action, argparse._AppendAction) and isinstance(value, list) else [value]
        for one in values:
            if isinstance(one, (list, dict)) or (isinstance(one, bool) and action.type is not None):
                raise ValueError(f"{label}: {key} = {one!r}: swarm {command} {option} takes one value")
            argv += [option, str(one).lower() if isinstance(one, bool) else str(one)]
    full = positional + argv

    def fail(message: str) -> None:
        raise ValueError(f"{label}: {message}")

    previous = parser.error
    parser.error = fail  # type: ignore[method-assign]
    try:
        parser.parse_args(full)
    finally:
        parser.error = previous  # type: ignore[method-assign]
    return full


# --- one trial -------------------------------------------------------------------------------------------


def read_trial(trial: Trial) -> dict[str, Any] | None:
    path = trial.folder / TRIAL_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None


def write_trial(trial: Trial, state: dict[str, Any]) -> None:
    trial.folder.mkdir(parents=True, exist_ok=True)
    _write_atomic(trial.folder / TRIAL_FILE, json.dumps(state, indent=1, sort_keys=True, default=str))


def _write_atomic(path: Path, text: str) -> None:
    """Write a small file by renaming a complete temporary one over it (training.checkpoint's does the same, but
    importing it imports torch, seconds in a process that needs none)."""
    temp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temp.write_text(text)
    os.replace(temp, path)


def plan(trial: Trial) -> dict[str, Any]:
    """How to run a trial now: its command line(s) for the child process, and how it starts (new, resumed from a
    checkpoint, or started again)."""
    run, s = trial.run_dir, trial.settings
    eval_argv = None
    if trial.eval is not None:
        source = run / "final" if trial.command == "launch" else run
        eval_argv = ["eval", *_argv(_command_parser("eval"), "eval", {"source": str(source), **trial.eval},
                                    trial.name), "--json"]
    parser = _command_parser(trial.command)
    how, argv = "new", None
    if trial.command == "train":
        if (run / "checkpoint.json").is_file() and (run / "config.toml").is_file():
            step = _json(run / "checkpoint.json").get("step", 0)
            how = f"resumed from its checkpoint at step {step}"
            argv = ["train", "--resume", str(run), "--no-progress"]
            for key in ("steps", "snapshot-every"):
                value = s.get(key, s.get(key.replace("-", "_")))
                if value is not None:
                    argv += [f"--{key}", str(value)]
        else:
            argv = ["train", *_argv(parser, "train", s, trial.name), "--out", str(run), "--no-progress"]
    elif trial.command == "distill":
        state = _json(run / "checkpoint.json").get("distilled", {}).get("state") if (
            run / "checkpoint.json").is_file() else None
        if state is not None:
            iterations = s.get("iterations", _json_toml(run / "distill.toml").get("iterations", 10))
            how = f"resumed from its checkpoint after iteration {state['iteration']}"
            if state["iteration"] >= int(iterations):
                how, argv = f"complete ({state['iteration']} iterations)", None
            else:
                argv = ["distill", "--resume", str(run)] + (["--iterations", str(s["iterations"])]
                                                           if "iterations" in s else [])
        else:
            argv = ["distill", *_argv(parser, "distill", s, trial.name), "--out", str(run)]
    elif trial.command == "launch":
        if run.exists():
            how = "started again (swarm launch does not resume a session)"
        argv = ["launch", *_argv(parser, "launch", s, trial.name), "--mode", "train", "--out", str(run)]
    else:
        argv = ["eval", *_argv(parser, "eval", s, trial.name), "--json"]
    return {"how": how, "argv": argv, "eval_argv": eval_argv}


def _json(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return value if isinstance(value, dict) else {}


def _json_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return {}


def prepare(trial: Trial, how: str) -> None:
    """Clear what a trial that starts anew must not find: a run folder without a checkpoint to resume from, an
    earlier evaluation."""
    if (how == "new" or how.startswith("started again")) and trial.run_dir.exists():
        shutil.rmtree(trial.run_dir)
    (trial.folder / EVAL_FILE).unlink(missing_ok=True)


def run_child(commands: list[dict[str, Any]], log: Path, cwd: Path, stop: Callable[[], bool], *,
              stop_wait_s: float = STOP_WAIT_S, pid_file: Path | None = None) -> tuple[int, bool, int]:
    """Run swarm commands one after the other in one child process (``commands``: ``{"argv": [...], "stdout":
    path or None}``; its own session; it gets SIGTERM if this thread dies), their output appended to ``log`` (a
    command's stdout to its ``stdout`` file where given); ``stop()`` is polled: once true, the child is sent SIGINT,
    then SIGTERM after ``stop_wait_s``, then SIGKILL. Returns (exit status, whether it was stopped, the index of the
    command it ended in)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as out:
        child = subprocess.Popen(
            [sys.executable, "-u", "-m", "swarm.sweep", "child", str(os.getpid()), json.dumps(commands)],
            stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=str(cwd) if cwd.is_dir() else None,
            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    if pid_file is not None:
        pid_file.write_text(f"{child.pid}\n")
    stopped = False
    while child.poll() is None:
        if not stopped and stop():
            stopped = True
            _stop_child(child, stop_wait_s)
            break
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.wait(timeout=0.25)
    code = child.wait()
    ended_in = 0
    for line in tail(log, 400).splitlines():
        if line.startswith(STEP_MARK):
            ended_in = int(line[len(STEP_MARK):].split()[0])
    return code, stopped, ended_in


def _stop_child(child: subprocess.Popen, wait_s: float) -> None:
    for signum, wait in ((signal.SIGINT, wait_s), (signal.SIGTERM, 10.0), (signal.SIGKILL, 10.0)):
        if child.poll() is not None:
            return
        child.send_signal(signum)
        try:
            child.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def tail(log: Path, lines: int = TAIL_LINES) -> str:
    """The last lines of a trial's latest attempt in its log."""
    try:
        text = Path(log).read_text(errors="replace")
    except OSError:
        return ""
    start = text.rfind(ATTEMPT_MARK)
    attempt = text[start:] if start >= 0 else text
    return "\n".join(attempt.replace("\r", "\n").strip().splitlines()[-lines:])


def progress_of(trial: dict[str, Any], since: float = 0.0) -> dict[str, Any]:
    """Where a running trial is: units done, of how many, at what rate (per second), from its run folder; a rate
    logged before ``since`` (an earlier attempt's) is not taken."""
    run, command = Path(trial["run_dir"]), trial["command"]
    if command == "train":
        rows = _csv_rows(run / "metrics.csv")
        total = _json_toml(run / "config.toml").get("steps")
        done = max([int(float(r["step"])) for r in rows] + [int(_json(run / "checkpoint.json").get("step", 0))])
        rate = float(rows[-1]["steps_per_s"]) if rows and _mtime(run / "metrics.csv") >= since else math.nan
        return {"unit": "step", "done": done, "total": total, "rate": rate}
    if command == "distill":
        rows = _csv_rows(run / "distill.csv")
        total = trial["settings"].get("iterations", _json_toml(run / "distill.toml").get("iterations", 10))
        fresh = rows and float(rows[-1]["seconds"]) > 0 and _mtime(run / "distill.csv") >= since
        rate = 1.0 / float(rows[-1]["seconds"]) if fresh else math.nan
        return {"unit": "iteration", "done": len(rows), "total": total, "rate": rate}
    if command == "launch":
        found = re.findall(r"(\d+)/(\d+) \[[^\]]*?([\d.]+)(?:step|it)/s", tail(Path(trial["log"]), 4))
        if found:
            done, total, rate = found[-1]
            return {"unit": "step", "done": int(done), "total": int(total), "rate": float(rate)}
        return {"unit": "step", "done": 0, "total": trial["settings"].get("steps"), "rate": math.nan}
    return {"unit": "trial", "done": 0, "total": 1, "rate": math.nan}


def remaining_work(trial: Trial) -> float:
    """How much of a trial is left to run, in its command's units (steps, iterations), from its run folder;
    infinite where its size is not known. The sweep starts the largest first, so that the last trials to end
    are short ones and the cores stay busy to the end."""
    p = progress_of({"run_dir": str(trial.run_dir), "command": trial.command, "settings": trial.settings,
                     "log": str(trial.folder / LOG_FILE)})
    total = p["total"] if p["total"] is not None else trial.settings.get("steps")
    if total is None:
        return math.inf
    return max(float(total) - float(p["done"]), 0.0)


def start_order(trials: list[Trial], left: dict[str, float] | None = None) -> list[Trial]:
    """The order in which the sweep submits its trials: the most work left first (``left``: each trial's
    ``remaining_work``, read here where not given), the spec's order among equals (Ray starts tasks that ask for
    the same resources in the order they were submitted)."""
    work = left if left is not None else {t.name: remaining_work(t) for t in trials}
    return sorted(trials, key=lambda t: -work[t.name])


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


def _csv_rows(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="") as stream:
            return [row for row in csv.DictReader(stream) if row]
    except (OSError, csv.Error):
        return []


def figures(trial: dict[str, Any]) -> dict[str, Any]:
    """A finished trial's final figures: how far it ran and how fast, its last training window, and its
    evaluation (success with its 95% interval)."""
    run, command = Path(trial["run_dir"]), trial["command"]
    out: dict[str, Any] = {}
    if command == "train":
        rows = _csv_rows(run / "metrics.csv")
        out["steps"] = int(_json(run / "checkpoint.json").get("step", 0))
        if rows:
            rates = [float(r["steps_per_s"]) for r in rows if r.get("steps_per_s") not in (None, "", "nan")]
            out["steps_per_s"] = float(sorted(rates)[len(rates) // 2]) if rates else math.nan
            out["train_success"] = float(rows[-1]["success_rate"])
            out["train_reward"] = float(rows[-1]["mean_reward"])
    elif command == "distill":
        rows = _csv_rows(run / "distill.csv")
        if rows:
            last = rows[-1]
            seconds = sum(float(r["seconds"]) for r in rows)
            if seconds > 0:
                out["steps_per_s"] = float(last["env_steps"]) / seconds
            out.update(steps=int(float(last["env_steps"])), iterations=len(rows),
                       train_success=float(last["success_rate"]), teacher_agreement=float(last["teacher_agreement"]),
                       loss=float(last["loss"]))
    elif command == "launch":
        said = re.findall(r"launch: (\d+) episodes, (\d+) successes, (\d+) agent restarts, ([\d.]+) s",
                          tail(Path(trial["log"]), 40))
        if said:
            episodes, successes, restarts, wall = said[-1]
            out.update(episodes=int(episodes), train_success=int(successes) / max(int(episodes), 1),
                       restarts=int(restarts), session_s=float(wall))
        steps = _json_toml(run / "train.toml").get("steps")
        if steps:
            out["steps"] = int(steps)
        rate = progress_of(trial)["rate"]  # the world's last rate on the session's progress line
        if math.isfinite(rate):
            out["steps_per_s"] = rate
    result = _json(Path(trial["folder"]) / EVAL_FILE)
    if result:
        episodes = int(result.get("episodes", 0))
        low, high = (list(result.get("success_ci95") or []) + [math.nan, math.nan])[:2]
        out.update(eval_success=float(result.get("success_rate", math.nan)), eval_ci95_low=low, eval_ci95_high=high,
                   eval_episodes=episodes, eval_successes=int(round(float(result.get("success_rate", 0)) * episodes)),
                   eval_reward=float(result.get("mean_reward", math.nan)), eval_scenario=result.get("scenario"))
    return out


def _trial_task(payload: dict[str, Any]) -> dict[str, Any]:
    """A trial, as a Ray task: its command (resumed where it can be), then its final evaluation, in one child
    process; what came of it, also kept in the trial's outcome file (so that a trial that ended while the driver
    was being stopped is not run again). The sweep's stop file (written by the driver on Ctrl-C) stops it; its
    started file tells the driver it runs (a blocking Ray call here would hand the task's CPUs back to the
    scheduler while it waits)."""
    outcome = _run_trial(payload)
    if outcome["state"] != "not started":
        _write_atomic(Path(payload["folder"]) / OUTCOME_FILE,
                      json.dumps({**outcome, "attempt": payload.get("attempt", 1)}, default=str))
    return outcome


def _run_trial(payload: dict[str, Any]) -> dict[str, Any]:
    stop_file, folder, log = Path(payload["stop_file"]), Path(payload["folder"]), Path(payload["log"])
    if stop_file.exists():
        return {"state": "not started"}
    started = time.monotonic()
    (folder / STARTED_FILE).write_text(json.dumps({"pid": os.getpid(), "host": os.uname().nodename,
                                                   "at": time.time()}))
    checked = {"at": 0.0, "stop": False}

    def stop() -> bool:
        now = time.monotonic()
        if not checked["stop"] and now - checked["at"] > 0.5:
            checked["at"], checked["stop"] = now, stop_file.exists()
        return checked["stop"]

    commands = []
    if payload["argv"] is not None:
        commands.append({"argv": payload["argv"],
                         "stdout": str(folder / EVAL_FILE) if payload["command"] == "eval" else None})
    if payload["eval_argv"] is not None:
        commands.append({"argv": payload["eval_argv"], "stdout": str(folder / EVAL_FILE),
                         "final_learners": payload["run_dir"] if payload["command"] == "launch" else None})
    with open(log, "a") as out:
        out.write(f"{ATTEMPT_MARK}{payload.get('attempt', 1)} {time.strftime('%Y-%m-%d %H:%M:%S')} on "
                  f"{os.uname().nodename}\n")
    code, stopped, ended_in = run_child(commands, log, Path(payload["cwd"]), stop,
                                        stop_wait_s=payload.get("stop_wait_s", STOP_WAIT_S),
                                        pid_file=folder / "child.pid")
    wall = time.monotonic() - started
    (folder / "child.pid").unlink(missing_ok=True)
    is_eval = payload["eval_argv"] is not None and ended_in == len(commands) - 1 and len(commands) > 1
    if stopped and not (code == 0 and payload["command"] != "launch"):
        return {"state": "interrupted", "returncode": code, "wall_s": wall}
    if code != 0:
        return {"state": "failed", "returncode": code, "tail": tail(log), "wall_s": wall,
                "during": "evaluation" if is_eval else None}
    if payload["command"] == "eval":  # TensorBoard sees an eval trial in its own folder too (run/)
        from training.tensorboard import eval_board_of, write_eval

        source = next((a for a in payload["argv"][1:] if not a.startswith("-")), None)
        found = eval_board_of(Path(source)) if source and Path(source).is_dir() else None
        write_eval(Path(payload["run_dir"]), found[1] if found else 0, _json(folder / EVAL_FILE))
    return {"state": "done", "returncode": 0, "figures": figures(payload), "wall_s": wall}


def _final_learners(run: Path) -> None:
    """A launched session's learners as a snapshot folder (``run/final/learner_<i>.pt``, links to the agents'
    checkpoints), which `swarm eval` flies."""
    final = run / "final"
    final.mkdir(exist_ok=True)
    agents = sorted((run / "agents").glob("*/learner.pt"))
    central = [p for p in agents if p.parent.name == "central"]
    ordered = central or sorted(agents, key=lambda p: int(re.sub(r"\D", "", p.parent.name) or 0))
    for i, path in enumerate(ordered):
        target = final / f"learner_{i}.pt"
        target.unlink(missing_ok=True)
        try:
            os.link(path, target)
        except OSError:
            shutil.copyfile(path, target)


# --- the sweep -------------------------------------------------------------------------------------------


@dataclass
class _Stop:
    """SIGINT/SIGTERM in the driver: the first stops the trials cleanly, the second at once."""

    count: int = 0
    previous: dict[int, Any] = field(default_factory=dict)

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for signum in (signal.SIGINT, signal.SIGTERM):
            self.previous[signum] = signal.signal(signum, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        self.count += 1

    def restore(self) -> None:
        for signum, previous in self.previous.items():
            signal.signal(signum, previous if previous is not None else signal.SIG_DFL)
        self.previous.clear()


def check_trials(spec: Spec) -> dict[str, dict[str, Any] | None]:
    """Each trial's saved state; a trial folder that holds another trial's work is an error."""
    saved = {}
    for trial in spec.trials:
        state = read_trial(trial)
        if state is not None and state.get("record") != json.loads(json.dumps(trial.record(), default=str)):
            before = state.get("record", {})
            changed = sorted(k for k in set(before.get("settings", {})) | set(trial.settings)
                             if before.get("settings", {}).get(k) != trial.settings.get(k))
            what = ", ".join(f"{k} {before.get('settings', {}).get(k)!r} -> {trial.settings.get(k)!r}"
                             for k in changed) or "its evaluation or command"
            raise ValueError(f"trial {trial.name} in {spec.out} ran with other settings ({what}): give the sweep "
                             "another folder (out = ... or --out) or remove that trial's folder")
        outcome = _json(trial.folder / OUTCOME_FILE)
        if state is not None and state.get("state") != "done" and outcome.get("state") == "done" and outcome.get(
                "attempt") == state.get("attempts"):
            # It ended while the driver was stopped before it could record it.
            state.update(state="done", figures=outcome.get("figures", {}), wall_s=outcome.get("wall_s"),
                         returncode=0)
            write_trial(trial, state)
        saved[trial.name] = state
    return saved


def run_sweep(spec: Spec, *, address: str | None = None, cpus: int | None = None, say: Callable[[str], None] = print,
              progress_every_s: float = 30.0, stop_wait_s: float = STOP_WAIT_S) -> dict[str, Any]:
    """Run the spec's unfinished trials on Ray (a local instance unless ``address``; an instance already
    initialised in this process is used as it is) and write the results table; returns a summary."""
    spec.out.mkdir(parents=True, exist_ok=True)
    _lock(spec.out)
    try:
        saved = check_trials(spec)
        todo = [t for t in spec.trials if (saved[t.name] or {}).get("state") != "done"]
        (spec.out / "spec.toml").write_text(spec.text)
        say(f"sweep {spec.out}: {len(spec.trials)} trials of swarm {spec.command}, {len(spec.trials) - len(todo)} "
            f"done before, {len(todo)} to run")
        if not todo:
            return finish(spec, say, interrupted=False)
        before = _cpu_ticks()
        summary = _run_on_ray(spec, todo, saved, address, cpus, say, progress_every_s, stop_wait_s)
        busy = _busy(before, _cpu_ticks())
        if busy is not None:
            summary["cpu_busy"] = busy
            table = spec.out / RESULTS_JSON
            table.write_text(json.dumps({**json.loads(table.read_text()), "cpu_busy": busy}, indent=1,
                                        sort_keys=True) + "\n")
            say(f"this machine's cores were busy {busy['share']:.1%} of the sweep's {_clock(busy['wall_s'])} "
                f"({busy['cores']} cores, /proc/stat: every process, not only the sweep's)")
        return summary
    finally:
        (spec.out / LOCK_FILE).unlink(missing_ok=True)


def _cpu_ticks() -> tuple[float, CpuTimes | None]:
    """The time and /proc/stat's counters (``bench.cpu.read_cpu``; None where there is none)."""
    return time.monotonic(), read_cpu()


def _busy(before: tuple[float, CpuTimes | None], after: tuple[float, CpuTimes | None]) -> dict[str, Any] | None:
    """The share of the cores' time that was not idle between two ``_cpu_ticks``, or None."""
    share = busy_total(before[1], after[1])
    if share is None:
        return None
    return {"share": share, "wall_s": after[0] - before[0], "cores": os.cpu_count()}


def _lock(folder: Path) -> None:
    lock = folder / LOCK_FILE
    if lock.is_file():
        try:
            pid = int(lock.read_text().split()[0])
            os.kill(pid, 0)
        except (ValueError, IndexError, ProcessLookupError, PermissionError, OSError):
            pass
        else:
            if pid != os.getpid():
                raise ValueError(f"{folder} is being run by another swarm sweep (pid {pid}): wait for it, or stop it")
    lock.write_text(f"{os.getpid()}\n")


def _run_on_ray(spec: Spec, todo: list[Trial], saved: dict[str, Any], address: str | None, cpus: int | None,
                say: Callable[[str], None], progress_every_s: float, stop_wait_s: float) -> dict[str, Any]:
    import logging

    try:
        import ray
    except ImportError:
        raise ValueError("swarm sweep runs its trials on Ray, which is not installed here: pip install ray") from None

    own = not ray.is_initialized()
    if own:
        if address:
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
        else:
            # A worker that exits leaves its trial's child to its PR_SET_PDEATHSIG (SIGTERM: a training run
            # checkpoints at the step it reached) instead of killing it outright.
            # address="local": a new instance even where a `ray start` cluster runs on this machine.
            ray.init(address="local", num_cpus=cpus or os.cpu_count() or 1, include_dashboard=False,
                     logging_level=logging.WARNING, log_to_driver=False, object_store_memory=128 * 2**20,
                     _system_config={"kill_child_processes_on_worker_exit": False})
    stop = _Stop()
    interrupted = False
    try:
        total_cpus = float(ray.cluster_resources().get("CPU", 0))
        for trial in todo:
            if trial.cpus > total_cpus:
                raise ValueError(f"trial {trial.name} needs {trial.cpus:g} CPUs, the Ray cluster has {total_cpus:g}: "
                                 "set cpus = ... in the spec, or --cpus for a local instance")
        say(f"ray: {'local instance' if own and not address else 'cluster ' + str(address or 'already joined')}, "
            f"{total_cpus:g} CPUs; {len(todo)} trials of {todo[0].cpus:g} CPU(s) each")
        stop_file = spec.out / STOP_FILE
        stop_file.unlink(missing_ok=True)
        task = ray.remote(_trial_task)
        pending: dict[Any, Trial] = {}
        payloads: dict[str, dict[str, Any]] = {}
        left = {trial.name: remaining_work(trial) for trial in todo}  # the order, and a waiting trial's ETA
        for trial in start_order(todo, left):
            how = plan(trial)
            prepare(trial, how["how"])
            before = saved[trial.name] or {}
            state = {"name": trial.name, "record": trial.record(), "state": "queued",
                     "attempts": int(before.get("attempts", 0)) + 1, "how": how["how"], "argv": how["argv"],
                     "eval_argv": how["eval_argv"], "queued_at": time.time()}
            write_trial(trial, state)
            (trial.folder / STARTED_FILE).unlink(missing_ok=True)
            (trial.folder / OUTCOME_FILE).unlink(missing_ok=True)
            if how["how"] != "new":
                say(f"  {trial.name}: {how['how']}")
            payload = {"name": trial.name, "command": trial.command, "settings": trial.settings,
                       "folder": str(trial.folder), "run_dir": str(trial.run_dir), "log": str(trial.folder / LOG_FILE),
                       "cwd": os.getcwd(), "argv": how["argv"], "eval_argv": how["eval_argv"],
                       "stop_file": str(stop_file), "attempt": state["attempts"], "stop_wait_s": stop_wait_s}
            payloads[trial.name] = payload
            ref = task.options(num_cpus=trial.cpus, max_retries=0, name=f"sweep:{trial.name}").remote(payload)
            pending[ref] = trial
        stop.install()
        started, last_shown = time.monotonic(), 0.0
        durations: list[float] = []
        counts = {"done": 0, "failed": 0, "interrupted": 0}
        forced = False
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0.5)
            for ref in ready:
                trial = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as exc:  # the task's worker died, or it was cancelled
                    outcome = {"state": "interrupted" if stop.count else "failed",
                               "tail": f"{type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc) else ''}"}
                _record(trial, outcome, say, counts, durations)
            if stop.count and not interrupted:
                interrupted = True
                say(f"stopping: {len(pending)} trial(s) asked to stop at a checkpoint (Ctrl-C again: at once)")
                stop_file.write_text(f"{os.getpid()}\n")
            if stop.count > 1 and not forced:
                forced = True
                say("stopping the trials at once")
                for ref in pending:
                    ray.cancel(ref, force=True)
            now = time.monotonic()
            if pending and now - last_shown >= progress_every_s:
                last_shown = now
                say(_progress_line(_running(pending, payloads), pending, counts, durations, now - started,
                                   total_cpus, left, evaluates=any(p["eval_argv"] for p in payloads.values())))
    finally:
        stop.restore()
        (spec.out / STOP_FILE).unlink(missing_ok=True)
        if own:
            ray.shutdown()
    return finish(spec, say, interrupted=interrupted)


def _record(trial: Trial, outcome: dict[str, Any], say: Callable[[str], None], counts: dict[str, int],
            durations: list[float]) -> None:
    state = read_trial(trial) or {"name": trial.name, "record": trial.record(), "attempts": 1}
    result = outcome.get("state", "failed")
    if result == "not started":
        state["state"] = "interrupted"
        write_trial(trial, state)
        counts["interrupted"] += 1
        return
    state.update(state=result, returncode=outcome.get("returncode"), ended_at=time.time(),
                 wall_s=outcome.get("wall_s"))
    if result == "done":
        state["figures"] = outcome.get("figures", {})
        state.pop("error", None)
        counts["done"] += 1
        if outcome.get("wall_s"):
            durations.append(float(outcome["wall_s"]))
        say(f"  {trial.name}: done in {_clock(outcome.get('wall_s') or 0)}{_figure_text(state['figures'])}")
    elif result == "failed":
        state["error"] = outcome.get("tail", "")
        counts["failed"] += 1
        during = f" during its {outcome['during']}" if outcome.get("during") else ""
        say(f"  {trial.name}: FAILED{during} (exit status {outcome.get('returncode')}); the last lines of "
            f"{trial.folder / LOG_FILE}:\n" + "\n".join(f"      {line}" for line in state["error"].splitlines()))
    else:
        counts["interrupted"] += 1
        say(f"  {trial.name}: stopped (exit status {outcome.get('returncode')}); the next swarm sweep goes on from "
            "its checkpoint")
    write_trial(trial, state)


def _figure_text(values: dict[str, Any]) -> str:
    parts = []
    if "steps_per_s" in values and math.isfinite(values["steps_per_s"]):
        parts.append(f"{values['steps_per_s']:.0f} steps/s")
    if "train_success" in values and math.isfinite(values["train_success"]):
        parts.append(f"training success {values['train_success']:.2f}")
    if "eval_success" in values:
        parts.append(f"greedy success {values['eval_success']:.3f} ({values['eval_ci95_low']:.3f} .. "
                     f"{values['eval_ci95_high']:.3f}, {values['eval_episodes']} episodes)")
    return ": " + ", ".join(parts) if parts else ""


def _running(pending: dict[Any, Trial], payloads: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The progress of each pending trial that has started (its started file is there)."""
    found = {}
    for trial in pending.values():
        started = _json(trial.folder / STARTED_FILE)
        if started:
            payload = payloads[trial.name]
            p = progress_of(payload, since=started["at"])
            # Its steps all done and a swarm eval to follow: it is being evaluated, and its last rate is stale.
            evaluating = bool(payload.get("eval_argv")) and bool(p.get("total")) and p["done"] >= float(p["total"])
            found[trial.name] = {**p, "elapsed_s": time.time() - started["at"], "evaluating": evaluating}
    return found


def _progress_line(progress: dict[str, dict[str, Any]], pending: dict[Any, Trial],
                   counts: dict[str, int], durations: list[float], elapsed: float, total_cpus: float,
                   left: dict[str, float] | None = None, evaluates: bool = False) -> str:
    """The sweep's progress: trials done, running, failed and waiting, the running trials' summed rate, and an ETA.

    A running trial's time left is its units left over its rate. A waiting trial's is its units left (``left``,
    from its checkpoint: a resumed trial has less to run than a new one) over the running trials' mean rate, or,
    where its size or a rate is not known, a whole trial's time (a finished trial's, else a running one's).
    A trial being evaluated has no training left and its rate is not counted; with ``evaluates`` (the sweep's
    trials are evaluated after training) the ETA says that it leaves the evaluations out."""
    names = [t.name for t in pending.values()]
    running = [n for n in names if n in progress]
    waiting = len(names) - len(running)
    rates: list[float] = []
    remaining: dict[str, float] = {}  # seconds of training left, of the running trials where it is known
    unit = None
    evaluating = 0
    for name in running:
        p = progress[name]
        unit = p.get("unit") or unit
        if p.get("evaluating"):
            evaluating += 1
            remaining[name] = 0.0
            continue
        rate, done, total = p.get("rate"), p.get("done") or 0, p.get("total")
        if rate and math.isfinite(rate) and rate > 0:
            rates.append(rate)
            if total:
                remaining[name] = max(0.0, (float(total) - done) / rate)
    per_trial = (sum(durations) / len(durations)) if durations else None
    if per_trial is None and remaining:
        per_trial = max(r + progress[n].get("elapsed_s", 0.0) for n, r in remaining.items())
    mean_rate = sum(rates) / len(rates) if rates else None
    waiting_s = []
    for name in (n for n in names if n not in progress):
        units = (left or {}).get(name, math.inf)
        waiting_s.append(units / mean_rate if mean_rate and math.isfinite(units) else per_trial)
    cpus_each = min(t.cpus for t in pending.values())
    slots = max(1, int(total_cpus // cpus_each))
    eta = "-"
    unknown = len(running) - len(remaining)  # running trials with no rate yet: half a trial each
    if None not in waiting_s and (remaining or not running) and (not unknown or per_trial is not None):
        work = sum(remaining.values()) + sum(waiting_s) + unknown * (per_trial or 0.0) / 2
        eta = _clock(max(max(remaining.values(), default=0.0), work / max(1, min(slots, len(names)))))
    rate_text = f"{sum(rates):.0f} {unit or 'step'}s/s" if rates else "- steps/s"
    if evaluates and eta != "-":
        eta += " + evaluation"
    running_text = f"{len(running)} running" + (f" ({evaluating} evaluating)" if evaluating else "")
    return (f"[{_clock(elapsed)}] {counts['done']} done, {running_text}, {counts['failed']} failed, "
            f"{waiting} waiting | {rate_text} | ETA {eta}")


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


# --- the table -------------------------------------------------------------------------------------------


FIGURE_COLUMNS = ("steps", "steps_per_s", "train_success", "train_reward", "iterations", "teacher_agreement", "loss",
                  "episodes", "restarts", "eval_success", "eval_ci95_low", "eval_ci95_high", "eval_successes",
                  "eval_episodes", "eval_reward", "eval_scenario")


def collect(spec: Spec) -> list[dict[str, Any]]:
    """Every trial of the spec as a row: its name, state, settings and final figures."""
    rows = []
    for trial in spec.trials:
        state = read_trial(trial) or {}
        rows.append({"trial": trial.name, "state": state.get("state", "not run"), "command": trial.command,
                     "settings": trial.settings, "grid": trial.grid, "cpus": trial.cpus,
                     "attempts": state.get("attempts", 0), "wall_s": state.get("wall_s"),
                     "figures": state.get("figures", {}), "error": state.get("error"),
                     "folder": str(trial.folder), "run_dir": str(trial.run_dir), "log": str(trial.folder / LOG_FILE)})
    return rows


def write_results(spec: Spec, rows: list[dict[str, Any]]) -> tuple[Path, Path]:
    keys = list(dict.fromkeys(k for row in rows for k in row["settings"]))
    figure_keys = [k for k in FIGURE_COLUMNS if any(k in row["figures"] for row in rows)]
    csv_path, json_path = spec.out / RESULTS_CSV, spec.out / RESULTS_JSON
    with open(csv_path, "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["trial", "state", *keys, *figure_keys, "wall_s", "attempts", "error"])
        for row in rows:
            error = (row["error"] or "").strip().splitlines()
            writer.writerow([row["trial"], row["state"], *[_cell(row["settings"].get(k)) for k in keys],
                             *[_cell(row["figures"].get(k)) for k in figure_keys], _cell(row["wall_s"]),
                             row["attempts"], error[-1] if error else ""])
    json_path.write_text(json.dumps({"sweep": str(spec.out), "spec": str(spec.path), "command": spec.command,
                                     "seed_key": spec.seed_key, "trials": rows}, indent=1, sort_keys=True,
                                    default=str) + "\n")
    return csv_path, json_path


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return value


def finish(spec: Spec, say: Callable[[str], None], *, interrupted: bool) -> dict[str, Any]:
    rows = collect(spec)
    csv_path, json_path = write_results(spec, rows)
    for line in table_lines(rows):
        say(line)
    states = [row["state"] for row in rows]
    say(f"results: {csv_path} and {json_path}")
    summary = {"sweep": str(spec.out), "trials": len(rows), "done": states.count("done"),
               "failed": states.count("failed"), "unfinished": len(rows) - states.count("done") - states.count(
                   "failed"), "interrupted": interrupted, "results_csv": str(csv_path), "results_json": str(json_path)}
    if interrupted:
        say(f"stopped: {summary['unfinished']} trial(s) unfinished; run the same swarm sweep again to go on")
    return summary


def table_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The results as a fixed-width table: trial, state, steps, steps/s, training success, greedy success."""
    header = ["trial", "state", "steps", "steps/s", "train succ", "greedy success (95% interval)"]
    body = []
    for row in rows:
        f = row["figures"]
        greedy = ""
        if "eval_success" in f:
            greedy = (f"{f['eval_success']:.3f} ({f['eval_ci95_low']:.3f} .. {f['eval_ci95_high']:.3f}, "
                      f"n={f['eval_episodes']})")
        body.append([row["trial"], row["state"], _number(f.get("steps"), "{:d}"),
                     _number(f.get("steps_per_s"), "{:.0f}"), _number(f.get("train_success"), "{:.3f}"), greedy])
    widths = [max(len(str(r[i])) for r in [header, *body]) for i in range(len(header))]
    return ["  ".join(str(cell).ljust(width) for cell, width in zip(r, widths, strict=True)).rstrip()
            for r in [header, *body]]


def _number(value: Any, form: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return form.format(int(value) if form == "{:d}" else value)


# --- the child process -----------------------------------------------------------------------------------


def _child(argv: list[str]) -> int:
    """``python -m swarm.sweep child PARENT_PID COMMANDS_JSON``: run swarm commands one after the other (each
    ``{"argv": [...], "stdout": FILE or None}``), ended (SIGTERM: a training run checkpoints) if the Ray task that
    started it dies; the exit status of the first that fails, else 0."""
    parent, commands = int(argv[0]), json.loads(argv[1])
    # A Ray worker blocks or ignores SIGINT, and a child inherits both (an ignored SIGINT through exec, so that
    # Python does not install its handler): put back what a process started from a shell has.
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for signum in (signal.SIGTERM, signal.SIGQUIT):
        signal.signal(signum, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the task died before the signal was set
        return 143
    from swarm.cli import main

    for index, command in enumerate(commands):
        print(f"{STEP_MARK}{index} {time.strftime('%H:%M:%S')}: swarm {' '.join(command['argv'])}", flush=True)
        if command.get("final_learners"):
            _final_learners(Path(command["final_learners"]))
        if command.get("stdout"):
            with open(command["stdout"], "w") as out, contextlib.redirect_stdout(out):
                code = main(command["argv"])
        else:
            code = main(command["argv"])
        sys.stdout.flush()
        if code:
            return code
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "child":
        sys.exit(_child(sys.argv[2:]))
    sys.exit("usage: python -m swarm.sweep child PARENT_PID COMMANDS_JSON")
