"""The world in a child process, behind the environment's own interface (``reset``, ``step``, ``agents``).

PyBullet keeps Python's global interpreter lock while it renders, so threads of the same process (a
pipelined learner's update threads) stall while the world steps. Stepped in a child process, the world
renders on its own core while the parent waits on a pipe, which releases the lock. The child makes the same
calls on the same environment as an in-process one would, so its frames are the same bytes.
"""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from typing import Any


class RemoteEnv:
    """``make_env(scenario, **overrides)`` run in a child process; close it (or use ``with``) when done."""

    def __init__(self, scenario: str, **overrides: Any) -> None:
        # A fresh interpreter (not a fork): the parent's threads and loaded libraries are not carried over.
        mine, theirs = socket.socketpair()
        self._process = subprocess.Popen(
            [sys.executable, "-m", "world.remote", str(theirs.fileno()), scenario, json.dumps(overrides)],
            pass_fds=(theirs.fileno(),),
        )
        theirs.close()
        self._conn = Connection(mine.detach())
        self.possible_agents, self.agents = self._reply()

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        return self._call("reset", seed=seed, options=options)

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        return self._call("step", actions)

    def close(self) -> None:
        if self._process.poll() is None:
            with contextlib.suppress(EOFError, OSError):
                self._conn.send(("close", (), {}))
                self._conn.recv()
            try:
                self._process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        self._conn.close()

    def __enter__(self) -> RemoteEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        self._conn.send((name, args, kwargs))
        result, self.agents = self._reply()
        return result

    def _reply(self) -> tuple[Any, list[str]]:
        try:
            kind, value = self._conn.recv()
        except EOFError:
            raise RuntimeError(f"the world process exited with status {self._process.wait()}") from None
        if kind == "error":
            raise RuntimeError(f"the world process failed: {value}")
        return value


def _serve(conn: Any, scenario: str, overrides: dict) -> None:
    from world import make_env

    try:
        env = make_env(scenario, **overrides)
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ok", (list(env.possible_agents), list(env.agents))))
    try:
        while True:
            name, args, kwargs = conn.recv()
            if name == "close":
                break
            try:
                result = getattr(env, name)(*args, **kwargs)
            except Exception as exc:
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
                continue
            conn.send(("ok", (result, list(env.agents))))
    except EOFError:
        pass
    finally:
        env.close()
        with contextlib.suppress(OSError):
            conn.send(("ok", (None, [])))


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1])), sys.argv[2], json.loads(sys.argv[3]))
