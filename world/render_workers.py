"""Render workers: replicas of the world server's env, in processes of their own, that render some cameras.

PyBullet holds the GIL while it renders, so a second camera can be rendered at the same time only in another
process. Each worker holds its own `UavCityEnv`, made from the same scenario and overrides, and repeats every
reset and step of the server's env with the same seeds and the same actions, so it is in exactly the same
state: its frames are the bytes the server would have rendered. Of the UAVs that acted in a step, the k-th is
rendered by renderer ``(k + 1) % (workers + 1)``, renderer 0 being the server itself (which also steps the
world and publishes, so with one worker it draws one of three); the server publishes each
frame as soon as it has it. After each step a worker reports where its UAVs are and which acted, and the
server checks that against its own env: a replica that ever differed would stop the run, not change it.

With early release (`world.release`) a UAV's frame of the next step may be rendered before its step is
complete: the server asks the renderer of UAV number i (``i % (workers + 1)``) for it with `ahead`, at once
when the UAV's action is in, and that renderer draws it from its replica as the step left it, as the server's
own `UavCityEnv.observe_ahead` would. A thread per worker reads what the worker sends, hands such a frame to the
server's callback as soon as it is in, and keeps the rest for `frames`. The step's own frames are then rendered
only for the UAVs whose frame is not out yet (``skip`` of `advance`). A worker's report of a step may come in
a step late (``lag``), so the server need not wait for a worker that owes it no frame; at a reset it waits for
every report, so each frame drawn in an episode is out before the next episode's first.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing
import queue
import threading
from collections.abc import Callable, Iterator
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
    """A worker's loop: ('reset', seed, episode), ('advance', actions, skip), ('ahead', agent, position, ended)
    or ('stop',) in; frames and reports out."""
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
            if command[0] == "ahead":  # a frame of the coming step, the replica still at this one
                _, agent, position, ended = command
                conn.send(("ahead", agent, env.observe_ahead(agent, np.asarray(position), ended)))
                continue
            if command[0] == "reset":
                if command[2] is not None:
                    env.episode = command[2] - 1  # the server's index (a restarted world goes on from its own)
                env.reset(seed=command[1])
            else:
                acted = env.advance(command[1])[0]
                todo = [agent for agent in acted if agent not in command[2]]
                for k, agent in enumerate(todo):
                    if (k + 1) % slots == slot:
                        conn.send(("frame", agent, env.observe(agent)))
            conn.send(("state", _state(env)))
    finally:
        env.close()


class RenderWorkers:
    """``count`` replica processes of the server's env; `reset` and `advance` mirror the server's own calls."""

    def __init__(self, scenario: str, overrides: dict[str, Any], count: int,
                 on_ahead: Callable[[str, np.ndarray], None] | None = None) -> None:
        """``on_ahead(agent, frame)`` gets each frame asked for with `ahead`, from a reader thread, as soon as it
        is in."""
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
        self.on_ahead = on_ahead
        self.ahead_frames = 0
        """Frames asked for with `ahead` so far."""
        self._inbox: list[queue.Queue] = [queue.Queue() for _ in self._conns]
        self._expect: list[collections.deque] = [collections.deque() for _ in self._conns]
        """Per worker: the server's state after each call it mirrored whose report has not come in yet."""
        self._readers = [threading.Thread(target=self._read, args=(w,), name=f"render-reader-{w + 1}", daemon=True)
                         for w in range(len(self._conns))]
        for reader in self._readers:
            reader.start()
        self._started = False

    def _read(self, w: int) -> None:
        """Worker ``w``'s messages: a frame asked for with `ahead` to ``on_ahead`` at once, the rest to its inbox."""
        conn, inbox = self._conns[w], self._inbox[w]
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                inbox.put(("exited",))
                return
            if message[0] == "ahead" and self.on_ahead is not None:
                self.on_ahead(message[1], message[2])
            else:
                inbox.put(message)

    def _recv(self, w: int, timeout_s: float, block: bool = True) -> tuple | None:
        try:
            message = self._inbox[w].get(timeout=timeout_s) if block else self._inbox[w].get_nowait()
        except queue.Empty:
            if not block:
                return None
            raise RuntimeError(f"a render worker did not answer within {timeout_s:g} s") from None
        if message[0] == "exited":
            self._inbox[w].put(message)  # it stays gone
            raise RuntimeError("a render worker exited")
        return message

    def _send(self, command: tuple, to: list[int] | None = None) -> None:
        if not self._started:
            for w in range(len(self._conns)):
                if self._recv(w, _START_S)[0] != "up":
                    raise RuntimeError("a render worker did not start")
            self._started = True
        for w in range(len(self._conns)) if to is None else to:
            self._conns[w].send(command)

    def renderer(self, index: int) -> int:
        """Which renderer draws UAV number ``index``'s frames asked for with `ahead`: 0 the server, k worker k."""
        return index % self.slots

    def ahead(self, index: int, agent: str, position: np.ndarray, ended: bool) -> None:
        """Ask UAV ``agent``'s renderer (``renderer(index)``, a worker) for its frame of the coming step, its body
        at ``position`` (hidden if ``ended``): `on_ahead` gets it. Call before the step's `advance`."""
        slot = self.renderer(index)
        if slot == 0:
            raise ValueError(f"UAV {index}'s frames ahead are the server's own to render")
        self._send(("ahead", agent, np.asarray(position, dtype=np.float64), bool(ended)), to=[slot - 1])
        self.ahead_frames += 1

    def reset(self, seed: int, episode: int | None = None) -> None:
        """Reset every replica (for episode ``episode``, else their next); call before the server's own
        ``env.reset(seed=seed)`` (they run meanwhile)."""
        self._send(("reset", seed, episode))

    def advance(self, actions: dict[str, int], skip: frozenset[str] | set[str] = frozenset()) -> None:
        """Step every replica; call before the server's own ``env.advance(actions)`` (they run meanwhile). The
        UAVs in ``skip`` have their frame of the coming step out already: none is rendered for them."""
        self._send(("advance", dict(actions), frozenset(skip)))

    def frames(self, env: Any, acted: list[str], lag: int = 1) -> Iterator[tuple[str, np.ndarray]]:
        """Each acted UAV's frame, in the order they are ready: the server's own renders, and the workers' as they
        come in between. ``acted``: the UAVs that acted, less the ``skip`` of the step's `advance`.

        Every replica's report of where it is after the call just mirrored is checked against the server's env
        (``_state`` now) when it comes in: a worker with no frame to send for this step may report up to ``lag``
        steps later, so the server steps on while it finishes (its reports come in order, each checked against
        the state of its own step)."""
        mine = _state(env)
        for expected in self._expect:
            expected.append(mine)
        ready: dict[str, np.ndarray] = {}
        owed = [0] * len(self._conns)  # frames each worker still has to send for this step
        for k in range(len(acted)):
            if (k + 1) % self.slots:
                owed[(k + 1) % self.slots - 1] += 1

        def take(w: int, block: bool) -> bool:
            message = self._recv(w, _ANSWER_S, block)
            if message is None:
                return False
            if message[0] == "frame":
                ready[message[1]] = message[2]
                owed[w] -= message[1] in acted
            elif message[0] == "state":
                self._check(w, message[1])
            else:
                raise RuntimeError(f"a render worker sent {message[0]!r} where a frame or a report was due")
            return True

        for k, agent in enumerate(acted):
            if (k + 1) % self.slots == 0:
                yield agent, env.observe(agent)
            for w in range(len(self._conns)):
                while take(w, block=False):
                    pass
            for other in [a for a in ready if a in acted]:
                yield other, ready.pop(other)
        for w in range(len(self._conns)):
            while owed[w] > 0 or len(self._expect[w]) > lag:
                take(w, block=True)
                for other in [a for a in ready if a in acted]:
                    yield other, ready.pop(other)

    def _check(self, w: int, state: tuple) -> None:
        expected = self._expect[w].popleft()
        if state != expected:
            raise RuntimeError(f"render worker {w + 1} is no longer in the server's state: episode/step "
                               f"{state[:2]} against {expected[:2]} (a replica must repeat every call)")

    def drain(self) -> None:
        """Wait for every report still due (and so for every frame asked for before it): at the end of a run."""
        for w in range(len(self._conns)):
            while self._expect[w]:
                message = self._recv(w, _ANSWER_S)
                if message[0] == "state":
                    self._check(w, message[1])

    def settle(self, env: Any) -> None:
        """After a reset: wait for every replica's report (those still due of earlier steps too) and check them
        against the server's env; every frame a worker drew before is then in (and out, for `ahead`)."""
        for _ in self.frames(env, [], lag=0):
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
        for reader in self._readers:
            reader.join(timeout=5.0)  # a worker gone closes its end: the reader sees EOF
        for conn in self._conns:
            conn.close()
