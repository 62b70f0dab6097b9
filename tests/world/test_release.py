"""Early release: frames released before their step is complete are those of strict lockstep, byte for byte."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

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
SEED = 6
"""A run seed of the world server test whose actions bring uav_2 and uav_3 into contact three times."""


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
            if not release.in_view(eye, centre, BODY_RADIUS_M):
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
        for _ in range(120):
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


def _serve_close_run(tmp_path, early_release: bool, steps: int, render_workers: int = 0, state=None,
                     resume: str | None = None, name: str = "") -> tuple[dict, list[str], list[dict], object]:
    """A one-hop world server on 127.0.0.1 (a thread of this process, with ``render_workers``, its checkpoint in
    ``state``, resumed from it with ``resume``) in the CLOSE world, and one client per UAV that answers each frame
    with an action drawn from (uav, episode, step): what each UAV saw, the world's trace, its events, its stats and
    the server."""
    import queue
    import threading
    import time

    import zenoh

    from swarm.fabric import codec, keyspace, open_session
    from tests.fabric.router_harness import free_port
    from world.server import ServerConfig, WorldServer

    run = "release"
    folder = tmp_path / (("early" if early_release else "strict") + (f"-w{render_workers}" if render_workers else "")
                         + name)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    n = len(CLOSE["starts"])
    config = ServerConfig(run=run, scenario="s1", seed=SEED, steps=steps, listen=(endpoint,), linger_s=0.0,
                          creds_dir=folder / "creds", world_overrides=CLOSE, trace=folder / "trace.jsonl",
                          wait_agents_s=60.0, lockstep_timeout_s=30.0, early_release=early_release,
                          render_workers=render_workers, state=state, resume=resume)
    lines: queue.Queue[str] = queue.Queue()
    server = WorldServer(config, announce=lines.put)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    seen: dict[int, list[tuple]] = {i: [] for i in range(n)}
    events: list[dict] = []
    sessions, handles = [], []  # a declared subscriber or token lives as long as its handle
    try:
        while not lines.get(timeout=30.0).startswith("ready: world router"):
            pass
        reliable = {"congestion_control": zenoh.CongestionControl.BLOCK}
        recorder = open_session("recorder", run, [endpoint], config.creds_dir)
        sessions.append(recorder)
        handles.append(recorder.declare_subscriber(keyspace.world_key(run, "events"), lambda s: events.append(
            codec.decode_json_message(s.payload.to_bytes(), run=run).body)))
        for i in range(n):
            session = open_session(f"uav{i}", run, [endpoint], config.creds_dir)
            sessions.append(session)
            publisher = session.declare_publisher(keyspace.action_key(run, i), **reliable)
            seq = itertools.count(1)

            def answer(sample, i=i, publisher=publisher, seq=seq) -> None:
                msg = codec.decode_observation(sample.payload.to_bytes())
                seen[i].append((msg.episode, msg.step, msg.run_step, msg.reward, msg.terminated, msg.truncated,
                                msg.applied, msg.frame.tobytes(), msg.resent))
                if not (msg.terminated or msg.truncated):
                    rng = np.random.default_rng([SEED, i, msg.episode, msg.step])
                    action = int(rng.choice(N_ACTIONS, p=WEIGHTS / WEIGHTS.sum()))
                    publisher.put(codec.encode_action(codec.Action(run, 1, msg.episode, msg.step, next(seq), action)))

            handles.append(session.declare_subscriber(keyspace.obs_key(run, i), answer))
            handles.append(session.liveliness().declare_token(keyspace.presence_key(run, i)))
        thread.join(60.0)
        assert not thread.is_alive(), "the world did not finish its steps"
        deadline = time.monotonic() + 30.0  # every frame the world put reaches its client
        while any(len(seen[i]) < server._obs_seq.get(i, 0) for i in range(n)) and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        server.stop()
        thread.join(30.0)
        for session in sessions:
            session.close()
    trace = (folder / "trace.jsonl").read_text().splitlines()
    # Each server's stream id is its own draw; everything else must match.
    events = [{k: v for k, v in e.items() if k != "stream"} for e in events if e.get("event") != "world_start"]
    return seen, trace, events, server.stats, server


def test_a_world_with_early_release_publishes_what_strict_lockstep_does(tmp_path):
    """Over Zenoh, step by step: the same frames, rewards, end flags and applied actions on every UAV's key, the
    same trace of actions and rewards and the same events (outcomes, collisions, episode ends); some frames went
    out early and some waited."""
    steps = 100
    early = _serve_close_run(tmp_path, True, steps)
    strict = _serve_close_run(tmp_path, False, steps)
    for i in early[0]:
        assert len(early[0][i]) == len(strict[0][i]) > 0
        for got, want in zip(early[0][i], strict[0][i], strict=True):
            assert got == want, (i, got[:7], want[:7])
    assert early[1] == strict[1] and len(early[1]) == steps
    assert early[2] == strict[2] and any(e.get("collided_with") == "uav" for e in early[2])
    stats, strict_stats = early[3], strict[3]
    assert stats.early_frames > 0 and stats.lockstep_frames > 0, (stats.early_frames, stats.lockstep_frames)
    assert stats.early_frames + stats.lockstep_frames == strict_stats.lockstep_frames
    assert strict_stats.early_frames == 0 and stats.missed_actions == strict_stats.missed_actions == 0


def test_early_release_with_a_render_worker_publishes_what_strict_lockstep_does(tmp_path):
    """With a render worker drawing the early frames of half the UAVs (and its share of the step's frames), the
    same frames, rewards, flags, applied actions, trace and events as strict lockstep with none."""
    steps = 60
    early = _serve_close_run(tmp_path, True, steps, render_workers=1)
    strict = _serve_close_run(tmp_path, False, steps)
    for i in early[0]:
        assert len(early[0][i]) == len(strict[0][i]) > 0
        for got, want in zip(early[0][i], strict[0][i], strict=True):
            assert got == want, (i, got[:7], want[:7])
    assert early[1] == strict[1] and early[2] == strict[2]
    stats = early[3]
    assert stats.early_frames > 0 and stats.lockstep_frames > 0, (stats.early_frames, stats.lockstep_frames)
    assert stats.early_frames + stats.lockstep_frames == strict[3].lockstep_frames
    assert 0 < early[4]._workers.ahead_frames < stats.early_frames  # the worker drew some early frames, not all


RESUMED_RUN_STEPS = 40


@pytest.fixture(scope="module")
def whole_run(tmp_path_factory):
    """A run of the CLOSE world with early release that never died, and its checkpoint file."""
    folder = tmp_path_factory.mktemp("whole")
    state = folder / "state.jsonl"
    return _serve_close_run(folder, True, RESUMED_RUN_STEPS, state=state, name="-whole"), state


@pytest.mark.parametrize("workers", [0, 1])
def test_a_world_restarted_after_early_frames_went_out_takes_their_actions_from_its_checkpoint(
    tmp_path, workers, whole_run
):
    """A world killed while a step was not yet whole, some UAVs' frames of the next step already out early: the
    restarted world (with ``workers`` render workers) takes those UAVs' actions from its checkpoint, sends them
    that next frame again (not the step's), asks the others again, and goes on as the world that never died."""
    import json

    steps = RESUMED_RUN_STEPS
    whole, state = whole_run
    lines = state.read_text().splitlines()
    records = [json.loads(line) for line in lines]
    # The last step with early records of some UAVs but not all of those flying: cut the journal just before
    # that step's line, as a world killed then leaves it.
    cut = None
    for k, record in enumerate(records):
        if record["kind"] == "step":
            early = {r["agent"] for r in records[:k] if r["kind"] == "early" and r["step"] == record["step"]}
            if 0 < len(early) < len(record["actions"]) and record["step"] >= 1:
                cut, at, released = k, record["step"], early
    assert cut is not None, "no step of the run had some early frames and some waiting"
    episode = records[0]["episode"]
    resumed_state = tmp_path / "resumed.jsonl"
    resumed_state.write_text("".join(line + "\n" for line in lines[:cut]))
    again = _serve_close_run(tmp_path, True, steps, render_workers=workers, state=resumed_state, resume="step",
                             name="-resumed")

    names = [f"uav_{i}" for i in range(len(CLOSE["starts"]))]
    assert again[3].world_restarts == 1 and again[3].missed_actions == 0  # no UAV was waited for in vain
    assert all(again[0][names.index(agent)] for agent in released)  # each UAV whose frame was out early flies on
    for i, agent in enumerate(names):
        theirs = {m[:2]: m for m in whole[0][i]}
        mine = again[0][i]
        if not mine:
            continue  # a UAV whose episode had ended gets nothing more
        first = mine[0]
        # The next step's frame to a UAV that had it early, the step's own to the others; flagged resent.
        assert first[:2] == (episode, at + 1 if agent in released else at) and first[8] is True, (agent, first[:2])
        for got in mine:
            assert got[:8] == theirs[got[:2]][:8], (agent, got[:2])
    # From the step it resumed at on, the trace is the whole run's.
    tail = [json.loads(line) for line in whole[1]]
    tail = [r for r in tail if (r["episode"], r["step"]) >= (episode, at)]
    assert [json.loads(line) for line in again[1]] == tail and tail


def test_a_uavs_body_lies_within_the_radius_the_test_allows_for_it():
    from world.bullet import pb

    env = make_env("tiny")
    try:
        scene = env._scene
        farthest = 0.0
        for shape in pb.getVisualShapeData(scene.uavs[0], physicsClientId=scene.client):
            kind, dims, at = shape[2], np.array(shape[3]), np.abs(np.array(shape[5]))
            if kind == pb.GEOM_BOX:  # full extents
                reach = np.linalg.norm(at + dims / 2.0)
            else:
                assert kind == pb.GEOM_CYLINDER  # length, radius (its axis is z)
                length, radius = dims[0], dims[1]
                reach = np.hypot(np.hypot(at[0], at[1]) + radius, at[2] + length / 2.0)
            farthest = max(farthest, float(reach))
        assert 0.5 < farthest <= BODY_RADIUS_M
    finally:
        env.close()


def test_the_action_box_hands_each_action_on_once_and_applies_that_one():
    from world.server import ActionBox

    box = ActionBox()
    box.open((0, 3))
    box.offer(0, 0, 3, 2)
    calls = []

    def arrived(new: dict[int, int]) -> None:
        calls.append(dict(new))
        if len(calls) == 1:
            box.offer(0, 0, 3, 5)  # a second answer for the step, after the first went on
            box.offer(1, 0, 3, 4)

    assert box.wait((0, 3), lambda: {0, 1}, 5.0, arrived) == {0: 2, 1: 4}
    assert calls == [{0: 2}, {1: 4}]


def test_a_step_takes_a_move_alone_s_contact_only_for_that_very_move():
    """`move_alone` keeps its static contact for the step; a step whose action or start differs computes its own,
    so a world asked about moves it then does not make steps as one that was never asked."""
    asked, plain = make_env("s1", **CLOSE), make_env("s1", **CLOSE)
    rng = np.random.default_rng(3)
    contacts = 0
    try:
        for env in (asked, plain):
            env.reset(seed=episode_seed(5, 0))
        for _ in range(150):
            actions = biased_actions(rng, plain.agents)
            for agent in asked.agents:  # some asked about the move they make, some about another
                other = int(rng.integers(N_ACTIONS)) if rng.random() < 0.5 else actions[agent]
                asked.move_alone(agent, other)
            if rng.random() < 0.2:  # moved from outside after the question (a restore, a teleport)
                for env in (asked, plain):
                    env.positions[0, 2] += 0.25
            expected = plain.advance(actions)
            assert asked.advance(actions) == expected
            assert asked.positions.tobytes() == plain.positions.tobytes()
            contacts += sum("collided_with" in info for info in expected[4].values())
            if not plain.agents:
                for env in (asked, plain):
                    env.reset()
        assert contacts >= 3, contacts
        # Asked from one place, then put at the city's edge: the same move from there leaves the city.
        for env in (asked, plain):
            env.reset(seed=episode_seed(5, 1))
        east = ACTION_NAMES.index("front")
        free = asked.move_alone("uav_0", east)
        assert not free[2]
        for env in (asked, plain):
            env.positions[0, 0] = env.city.size_m[0] - 0.5
        expected = plain.advance({agent: east for agent in plain.agents})
        assert expected[4]["uav_0"]["outcome"] == "out_of_bounds"
        assert asked.advance({agent: east for agent in asked.agents}) == expected
    finally:
        asked.close()
        plain.close()
