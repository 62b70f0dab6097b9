"""Child processes of the swarm: started as `python -m swarm.cli VERB ...`, logged, awaited, stopped by PID.

Every process of the swarm prints one line starting with ``ready:`` once it is connected and serving;
a parent waits for that line instead of sleeping. Output goes to a log file, line by line.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

READY_PREFIX = "ready:"


class Child:
    """One child process: its command, its log, whether it said it is ready, and how to stop it."""

    def __init__(self, name: str, args: list[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.args = list(args)
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._env = env
        self.ready = threading.Event()
        self.ready_line = ""
        self.tail: deque[str] = deque(maxlen=30)
        self.process: subprocess.Popen | None = None
        self.starts = 0

    @property
    def command(self) -> list[str]:
        return [sys.executable, "-u", "-m", "swarm.cli", *self.args]

    def start(self) -> Child:
        self.ready.clear()
        self.ready_line = ""
        env = {**os.environ, **(self._env or {}), "PYTHONUNBUFFERED": "1"}
        log = open(self.log_path, "a", buffering=1)  # noqa: SIM115 - closed by the pump thread
        log.write(f"--- start {self.starts}: {' '.join(self.command)}\n")
        self.process = subprocess.Popen(
            self.command,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            env=env,
            start_new_session=True,
        )
        self.starts += 1
        threading.Thread(target=self._pump, args=(self.process, log), daemon=True, name=f"pump-{self.name}").start()
        return self

    def _pump(self, process: subprocess.Popen, log) -> None:
        with log:
            for line in process.stdout:
                log.write(line)
                line = line.rstrip("\n")
                self.tail.append(line)
                if line.startswith(READY_PREFIX) and not self.ready.is_set():
                    self.ready_line = line
                    self.ready.set()

    def wait_ready(self, timeout_s: float) -> str:
        """The ready line; raises RuntimeError (with the child's last lines) if it exits or times out first."""
        deadline = time.monotonic() + timeout_s
        while not self.ready.wait(0.05):
            if self.process is not None and self.process.poll() is not None:
                raise RuntimeError(f"{self.name} exited with status {self.process.returncode}: {self.last_lines()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{self.name} was not ready after {timeout_s:g} s: {self.last_lines()}")
        return self.ready_line

    def last_lines(self, n: int = 8) -> str:
        return " | ".join(list(self.tail)[-n:])

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def returncode(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def signal(self, signum: int) -> None:
        if self.alive():
            os.kill(self.process.pid, signum)

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL, each after a wait; returns the exit status."""
        if self.process is None:
            return None
        for signum, wait_s in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            if self.process.poll() is not None:
                break
            self.signal(signum)
            try:
                self.process.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                continue
        return self.process.poll()


def install_stop_handlers(stop) -> None:
    """Call ``stop()`` on SIGINT and SIGTERM, so that a process finishes its files and exits cleanly."""

    def handler(signum, frame) -> None:
        stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
