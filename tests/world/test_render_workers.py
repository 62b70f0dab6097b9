"""Render workers: replicas of the world's env in other processes give the very bytes the world renders."""

from __future__ import annotations

import numpy as np
import pytest

from world import episode_seed, make_env
from world.motion import ACTION_NAMES, HOVER, N_ACTIONS
from world.render_workers import RenderWorkers


def test_replicas_render_the_worlds_own_frames_across_steps_and_resets():
    env = make_env("s1")
    reference = make_env("s1")  # renders every camera itself, for the comparison
    workers = RenderWorkers("s1", {}, 2)
    rng = np.random.default_rng(0)
    try:
        episode, compared, from_workers = 0, 0, 0
        for env_ in (env, reference):
            env_.reset(seed=episode_seed(5, episode))
        workers.reset(episode_seed(5, episode))
        workers.settle(env)
        for _ in range(120):
            actions = {agent: int(rng.integers(N_ACTIONS)) for agent in env.agents}
            workers.advance(actions)
            acted = env.advance(actions)[0]
            expected = reference.step(actions)[0]
            got = dict(workers.frames(env, acted))
            assert sorted(got) == sorted(acted) == sorted(expected)
            for agent, frame in got.items():
                assert np.array_equal(frame, expected[agent]), agent
            compared += len(got)
            from_workers += sum(1 for k in range(len(acted)) if (k + 1) % workers.slots)
            if not env.agents:
                episode += 1
                for env_ in (env, reference):
                    env_.reset(seed=episode_seed(5, episode))
                workers.reset(episode_seed(5, episode))
                workers.settle(env)
        assert episode >= 1 and from_workers > 0 and compared > from_workers
    finally:
        workers.close()
        env.close()
        reference.close()


def test_a_replica_that_was_not_given_the_same_step_stops_the_run():
    env = make_env("tiny")
    workers = RenderWorkers("tiny", {}, 1)
    try:
        env.reset(seed=1)
        workers.reset(1)
        workers.settle(env)
        agent = env.agents[0]
        workers.advance({agent: HOVER})
        acted = env.advance({agent: ACTION_NAMES.index("front")})[0]  # not the replica's action: it is elsewhere
        with pytest.raises(RuntimeError, match="no longer in the server's state"):
            list(workers.frames(env, acted))  # owing no frame, the worker may report a step late: by the reset
            workers.settle(env)
    finally:
        workers.close()
        env.close()


def test_the_worker_count_is_checked():
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError):
            RenderWorkers("tiny", {}, bad)
