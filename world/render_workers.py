"""Render workers: replicas of the world server's env, in processes of their own, that render some cameras.

PyBullet holds the GIL while it renders, so a second camera can be rendered at the same time only in another
process. Each worker holds its own `UavCityEnv`, made from the same scenario and overrides, and repeats every
reset and step of the server's env with the same seeds and the same actions, so it is in exactly the same
state: its frames are the bytes the server would have rendered. Of the UAVs that acted in a step, the k-th is
rendered by renderer ``k % (workers + 1)``, renderer 0 being the server itself; the server publishes each
frame as soon as it has it. After each step a worker reports where its UAVs are and which acted, and the
server checks that against its own env: a replica that ever differed would stop the run, not change it.
"""

from __future__ import annotations

import contextlib
import multiprocessing
from collections.abc import Iterator
from typing import Any

import numpy as np

_START_S = 120.0
"""Longest wait for a worker's first answer (it imports PyBullet and builds the city first)."""
_ANSWER_S = 60.0
"""Longest wait for a worker's frame or report once it runs."""


def _state(env: Any) -> tuple[int, int, list[str], bytes, bytes]:
    """What must be the same in the server's env and in a replica after a step or a reset."""
    target = np.asarray(env.target_xy, dtype=np.float64)
    return env.episode, env.step_count, list(env.agents), env.positions.tobytes(), target.tobytes()


def _serve(conn: Any, scenario: str, overrides: dict[str, Any], slot: int, slots: int) -> None:
    """A worker's loop: ('reset', seed, episode), ('advance', actions) or ('stop',) in; frames and reports out."""
    from world.env import make_env

    env = make_env(scenario, **overrides)
    try:
        conn.send(("up",))
        while True:
            try:
                command = conn.recv()
            except (EOFError, OSError):
                return  # the server is gone (killed): nothing left to render for
            if command[0] == "stop":
                return
            if command[0] == "reset":
                if command[2] is not None:
                    env.episode = command[2] - 1  # the server's index (a restarted world goes on from its own)
                env.reset(seed=command[1])
            else:
                acted = env.advance(command[1])[0]
                for k, agent in enumerate(acted):
                    if k % slots == slot:
                        conn.send(("frame", agent, env.observe(agent)))
            conn.send(("state", _state(env)))
    finally:
        env.close()


class RenderWorkers:
    """``count`` replica processes of the server's env; `reset` and `advance` mirror the server's own calls."""

    def __init__(self, scenario: str, overrides: dict[str, Any], count: int) -> None:
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"render workers must be an integer >= 1, got {count!r}")
        # Spawned, not forked: the server may already run Zenoh's threads, which a fork would not carry over.
        context = multiprocessing.get_context("spawn")
        self.slots = count + 1
        self._conns: list[Any] = []
        self._procs: list[Any] = []
        for slot in range(1, self.slots):
            parent, child = context.Pipe()
            process = context.Process(target=_serve, args=(child, scenario, dict(overrides), slot, self.slots),
                                      name=f"render-worker-{slot}", daemon=True)
            process.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(process)
        self._started = False

    def _recv(self, conn: Any, timeout_s: float) -> tuple:
        if not conn.poll(timeout_s):
            raise RuntimeError(f"a render worker did not answer within {timeout_s:g} s")
        try:
            return conn.recv()
        except EOFError:
            raise RuntimeError("a render worker exited") from None

    def _send(self, command: tuple) -> None:
        if not self._started:
            for conn in self._conns:
                if self._recv(conn, _START_S)[0] != "up":
                    raise RuntimeError("a render worker did not start")
            self._started = True
        for conn in self._conns:
            conn.send(command)

    def reset(self, seed: int, episode: int | None = None) -> None:
        """Reset every replica (for episode ``episode``, else their next); call before the server's own
        ``env.reset(seed=seed)`` (they run meanwhile)."""
        self._send(("reset", seed, episode))

    def advance(self, actions: dict[str, int]) -> None:
        """Step every replica; call before the server's own ``env.advance(actions)`` (they run meanwhile)."""
        self._send(("advance", dict(actions)))

    def frames(self, env: Any, acted: list[str]) -> Iterator[tuple[str, np.ndarray]]:
        """Each acted UAV's frame, in the order they are ready: the server's own renders, and the workers' as they
        come in between; then the check that every replica is where the server's env is."""
        ready: dict[str, np.ndarray] = {}
        states: dict[int, tuple] = {}

        def collect(block: bool) -> None:
            for w, conn in enumerate(self._conns):
                while w not in states and (block or conn.poll()):
                    message = self._recv(conn, _ANSWER_S)
                    if message[0] == "frame":
                        ready[message[1]] = message[2]
                    else:
                        states[w] = message[1]

        for k, agent in enumerate(acted):
            if k % self.slots == 0:
                yield agent, env.observe(agent)
            collect(block=False)
            for other in [a for a in ready if a in acted]:
                yield other, ready.pop(other)
        collect(block=True)
        for other in [a for a in ready if a in acted]:
            yield other, ready.pop(other)
        mine = _state(env)
        for w, state in sorted(states.items()):
            if state != mine:
                raise RuntimeError(f"render worker {w + 1} is no longer in the server's state: episode/step "
                                   f"{state[:2]} against {mine[:2]} (a replica must repeat every call)")

    def settle(self, env: Any) -> None:
        """After a reset: wait for every replica's report and check it against the server's env."""
        for _ in self.frames(env, []):
            pass

    def close(self) -> None:
        for conn in self._conns:
            with contextlib.suppress(OSError, ValueError):  # a worker already gone
                conn.send(("stop",))
        for process in self._procs:
            process.join(timeout=5.0)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5.0)
        for conn in self._conns:
            conn.close()
