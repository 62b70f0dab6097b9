"""The world in a child process, behind the environment's own interface (``reset``, ``step``, ``agents``).

PyBullet keeps Python's global interpreter lock while it renders, so threads of the same process (a
pipelined learner's update threads) stall while the world steps. Stepped in a child process, the world
renders on its own core while the parent waits on a pipe, which releases the lock. The child makes the same
calls on the same environment as an in-process one would, so its frames are the same bytes.

A step's frames stream: the child moves the UAVs (``advance``), sends the rewards and flags at once, then
renders and sends each camera in UAV order, so the parent acts for uav_0 while the child renders uav_1.
``step`` returns the observations as a mapping that receives each frame when it is first looked up.
"""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
from collections.abc import Iterator, Mapping
from multiprocessing.connection import Connection
from typing import Any

import numpy as np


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
        self._frames: StreamedFrames | None = None
        self.possible_agents, self.agents = self._reply()

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        return self._call("reset", seed=seed, options=options)

    def step(self, actions: dict[str, int]) -> tuple[Mapping, dict, dict, dict, dict]:
        """As ``UavCityEnv.step``; the observations arrive as they are rendered, when first looked up."""
        acted, rewards, terminations, truncations, infos = self._call("advance", actions)
        self._frames = StreamedFrames(self._conn, acted)
        return self._frames, rewards, terminations, truncations, infos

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
        if self._frames is not None:  # the last step's frames not looked up are still on their way
            self._frames.receive_all()
            self._frames = None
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


class StreamedFrames(Mapping):
    """A step's observations, each received from the child when it is first looked up (all before it come too)."""

    def __init__(self, conn: Connection, agents: list[str]) -> None:
        self._conn = conn
        self._order = list(agents)
        self._got: dict[str, np.ndarray] = {}

    def __getitem__(self, agent: str) -> np.ndarray:
        if agent not in self._order:
            raise KeyError(agent)
        while agent not in self._got:
            self._receive_next()
        return self._got[agent]

    def __iter__(self) -> Iterator[str]:
        return iter(self._order)

    def __len__(self) -> int:
        return len(self._order)

    def receive_all(self) -> None:
        while len(self._got) < len(self._order):
            self._receive_next()

    def _receive_next(self) -> None:
        agent = self._order[len(self._got)]
        frame = self._conn.recv()
        if isinstance(frame, tuple):  # ("error", text): rendering failed in the child
            raise RuntimeError(f"the world process failed: {frame[1]}")
        self._got[agent] = frame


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
            if name == "advance":  # then each camera, in order, as soon as it is rendered
                for agent in result[0]:
                    try:
                        conn.send(env.observe(agent))
                    except Exception as exc:
                        conn.send(("error", f"{type(exc).__name__}: {exc}"))
                        raise
    except EOFError:
        pass
    finally:
        env.close()
        with contextlib.suppress(OSError):
            conn.send(("ok", (None, [])))


if __name__ == "__main__":
    import signal

    # Ctrl-C reaches the whole process group: the parent stops (a training run checkpoints first) and closes the
    # pipe, which ends this child; were the child to end first, the parent's next step would fail.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _serve(Connection(int(sys.argv[1])), sys.argv[2], json.loads(sys.argv[3]))
