"""Early release: frames released before their step is complete are those of strict lockstep, byte for byte."""

from __future__ import annotations

import numpy as np

from world import episode_seed, make_env
from world.motion import ACTION_NAMES, N_ACTIONS
from world.release import BODY_RADIUS_M, EarlyRelease
from world.scene import CAMERA_AHEAD_M

CLOSE = {
    # uav_1 flies 12 m ahead of uav_0 (in its view), uav_2 and uav_3 side by side 2.5 m apart (within contact),
    # the s1 city otherwise: both the early and the waiting path are taken.
    "starts": ((8.0, 40.0, 10.0), (20.0, 42.0, 10.0), (8.0, 100.0, 10.0), (8.0, 102.5, 10.0)),
    "start_jitter_m": 0.0,
    "max_steps": 40,
}
WEIGHTS = np.array([1, 1, 6, 0.5, 2, 2, 1], dtype=np.float64)
"""Mostly forward (the city lies east of the starts), often sideways: UAVs meet and part."""


def biased_actions(rng: np.random.Generator, agents: list[str]) -> dict[str, int]:
    return {agent: int(rng.choice(N_ACTIONS, p=WEIGHTS / WEIGHTS.sum())) for agent in agents}


def test_a_body_outside_the_widened_frustum_leaves_a_frame_unchanged():
    env = make_env("s1")
    try:
        env.reset(seed=3)
        release = EarlyRelease(env)
        viewer = env.possible_agents[0]
        here = env.positions[0].copy()
        eye = here + np.array([CAMERA_AHEAD_M, 0.0, 0.0])
        hidden = {k: (0.0, 0.0, -1000.0) for k in range(1, env.config.n_uavs)}
        alone = env.observe_as_if(viewer, hidden)
        rng = np.random.default_rng(1)
        outside = inside_changed = 0
        for _ in range(160):
            # Around the camera, most of them near the frustum's sides, behind it or just beyond its near plane.
            centre = eye + rng.uniform([-6.0, -14.0, -8.0], [14.0, 14.0, 8.0])
            frame = env.observe_as_if(viewer, {**hidden, 1: centre})
            if not release._in_view(eye, centre, BODY_RADIUS_M):
                outside += 1
                assert np.array_equal(frame, alone), centre
            elif not np.array_equal(frame, alone):
                inside_changed += 1
        assert outside >= 40 and inside_changed >= 20  # the test can fail both ways
    finally:
        env.close()


def test_early_release_gives_the_frames_rewards_and_outcomes_of_strict_lockstep():
    """Two worlds on the same seeds and actions: one in strict lockstep, one releasing each UAV's frame as its own
    action arrives (arrival orders drawn at random) where the dependency test allows, the rest after the step."""
    strict, early = make_env("s1", **CLOSE), make_env("s1", **CLOSE)
    release = EarlyRelease(early)
    rng, order_rng = np.random.default_rng(7), np.random.default_rng(8)
    outcomes: set[str] = set()
    waited = episodes = 0
    try:
        for env in (strict, early):
            env.reset(seed=episode_seed(11, 0))
        for _ in range(160):
            key = (early.episode, early.step_count)
            actions = biased_actions(rng, strict.agents)
            frames = {}
            for agent in order_rng.permutation(early.agents):
                out = release.offer(key, str(agent), actions[str(agent)])
                if out is not None:
                    frames[str(agent)] = out
            observations, rewards, terms, truncs, infos = strict.step(actions)
            acted, e_rewards, e_terms, e_truncs, e_infos = early.advance(actions)
            pending = release.check(key, acted, e_rewards, e_terms, e_truncs)
            waited += len(pending)
            for agent in pending:
                frames[agent] = (early.observe(agent), e_rewards[agent], e_terms[agent], e_truncs[agent])
            assert sorted(frames) == sorted(observations)
            for agent, (frame, reward, term, trunc) in frames.items():
                assert np.array_equal(frame, observations[agent]), (key, agent)
                assert (reward, term, trunc) == (rewards[agent], terms[agent], truncs[agent]), (key, agent)
                assert e_infos[agent] == infos[agent]
                outcomes.add(infos[agent].get("outcome", ""))
                if "collided_with" in infos[agent]:
                    outcomes.add(infos[agent]["collided_with"])
            assert strict.positions.tobytes() == early.positions.tobytes()
            if not strict.agents:
                episodes += 1
                for env in (strict, early):
                    env.reset()
                assert np.array_equal(strict.observe("uav_0"), early.observe("uav_0"))
        assert release.early >= 50 and waited >= 50, (release.early, waited)
        assert episodes >= 2 and "uav" in outcomes, outcomes
    finally:
        strict.close()
        early.close()


def test_a_uav_within_reach_of_another_waits_and_one_far_from_all_goes_early():
    env = make_env("s1", **CLOSE)
    try:
        env.reset(seed=0)
        release = EarlyRelease(env)
        key = (env.episode, env.step_count)
        front = ACTION_NAMES.index("front")
        assert release.offer(key, "uav_0", front) is None  # uav_1 is 12 m ahead of its camera
        assert release.offer(key, "uav_1", front) is not None  # uav_0 is behind it, out of contact
        assert release.offer(key, "uav_2", front) is None  # uav_3 is 2.5 m away
        assert release.offer(key, "uav_1", front) is None  # once a step
        assert release.early == 1
    finally:
        env.close()
