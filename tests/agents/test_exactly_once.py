"""Exactly once per (episode, step): repeats, re-sent frames, lost steps, applied actions, a flood of future
actions, and checkpoints written off the agent's critical path."""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import pytest
import zenoh

from agents.agent import Agent, AgentConfig, Policy
from swarm.fabric import codec, keyspace
from training.config import make_config
from training.replay import COMPLETE, HAS_ACTION, TERMINATED, TRUNCATED
from world.motion import HOVER
from world.server import ActionBox, ServerConfig, WorldServer

WAIT_S = 30.0
RELIABLE = {"congestion_control": zenoh.CongestionControl.BLOCK}


def wait_for(condition, what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=codec.OBSERVATION_SHAPE, dtype=np.uint8)


@pytest.fixture
def train_toml(tmp_path):
    path = tmp_path / "train.toml"
    make_config("c51-duel", "cpu", scenario="tiny", learning_starts=10_000, buffer_size=64, n_step=3).write_toml(path)
    return path


def test_an_agent_acts_once_per_step_resumes_after_a_gap_and_stores_the_applied_action(
    start_router, tmp_path, train_toml
):
    router = start_router(1, run="once")
    run = router.run
    cfg = AgentConfig(run=run, uav=0, mode="train", train_config=train_toml, checkpoint_dir=tmp_path / "agents",
                      connect=(router.endpoint,), creds_dir=router.creds_dir, world_timeout_s=WAIT_S)
    agent = Agent(cfg, announce=lambda line: None)
    thread = threading.Thread(target=agent.run, daemon=True)
    actions: queue.Queue[codec.Action] = queue.Queue()
    with router.session("world") as world:
        world.declare_subscriber(
            keyspace.action_key(run, 0), lambda s: actions.put(codec.decode_action(s.payload.to_bytes()))
        )
        obs = world.declare_publisher(keyspace.obs_key(run, 0), **RELIABLE)
        thread.start()
        wait_for(lambda: obs.matching_status.matching, "the agent's subscription")
        seq = iter(range(1, 100))

        def send(episode, step, reward=0.0, applied=None, terminated=False, resent=False):
            msg = codec.Observation(run, 77, episode, step, next(seq), reward, terminated, False, frame(step),
                                    run_step=step, applied=applied, resent=resent)
            obs.put(codec.encode_observation(msg))

        send(0, 0)
        a0 = actions.get(timeout=WAIT_S)
        applied0 = (a0.action + 1) % 7  # the world says it applied another action than the agent's
        send(0, 1, reward=1.0, applied=applied0)
        a1 = actions.get(timeout=WAIT_S)
        send(0, 1, reward=1.0, applied=applied0, resent=True)  # a repeat of the step just handled
        send(0, 3, reward=2.0, applied=HOVER)  # step 2 was lost
        a3 = actions.get(timeout=WAIT_S)
        send(0, 4, reward=3.0, applied=a3.action, terminated=True)
        send(1, 0)
        a_next = actions.get(timeout=WAIT_S)  # everything before it has been handled
        time.sleep(0.2)
        agent.stop()
        thread.join(WAIT_S)
    answered = [(a.episode, a.step) for a in (a0, a1, a3, a_next)] + [(a.episode, a.step) for a in actions.queue]
    assert answered == [(0, 0), (0, 1), (0, 3), (1, 0)]  # one action per step, none for the repeat
    assert (agent.stats.repeats, agent.stats.resumes) == (1, 1)

    replay = agent.policy.learner.replay
    slots = {tuple(int(v) for v in replay.origins[s]): s for s in range(len(replay))}
    acted = [tuple(int(v) for v in replay.origins[s]) for s in range(len(replay)) if replay.flags[s] & HAS_ACTION]
    assert len(acted) == len(set(acted)) == 3  # (0, 0), (0, 3), (1, 0); (0, 1) lost its outcome
    assert set(acted) == {(77, 0, 0), (77, 0, 3), (77, 1, 0)}
    s0, s1, s3 = slots[(77, 0, 0)], slots[(77, 0, 1)], slots[(77, 0, 3)]
    assert replay.actions[s0] == applied0 != a0.action  # the applied action, not the chosen one
    assert replay.flags[s0] & (COMPLETE | TRUNCATED) == COMPLETE | TRUNCATED  # bootstraps from frame (0, 1)
    assert replay.next_serials[s0] == replay.serials[s1] and replay.next_serials[s1] == -1  # nothing joins 1 to 3
    assert replay.flags[s3] & (COMPLETE | TERMINATED) == COMPLETE | TERMINATED
    valid, returns, discounts, _ = replay.n_step_targets(np.array([s0, s3]))
    config = agent.policy.learner.config
    scaled = lambda r: (r - config.step_cost) * config.reward_scale  # noqa: E731
    assert valid.all()
    assert returns == pytest.approx([scaled(1.0), scaled(3.0)])
    assert discounts == pytest.approx([config.gamma, 0.0])


def test_the_action_box_keeps_only_the_current_and_next_step():
    box = ActionBox()
    box.open((0, 5))
    for step in range(6, 10_006):
        box.offer(0, 0, step, 1)  # a flood of valid future actions
    box.offer(0, 0, 5, 2)
    box.offer(1, 0, 5, 3)
    box.offer(0, 1, 0, 4)  # the next episode's first step is a next step too
    assert box.size() <= 4
    assert box.future_dropped == 10_000 - 1
    assert box.wait((0, 5), lambda: {0, 1}, 1.0) == {0: 2, 1: 3}
    box.open((0, 6))
    assert box.wait((0, 6), lambda: {0}, 1.0) == {0: 1}
    # Real time: the world opens each step as it goes; nothing stays behind it.
    box.take_latest()
    for step in range(7, 1007):
        box.open((0, step))
        box.offer(0, 0, step, 2)
        box.offer(0, 0, step + 1, 2)
        assert box.size() <= 3  # this step, the next, and the next episode's first (offered above)
        assert box.take_latest() == {0: 2}
    box.open((0, 2000))
    box.offer(0, 0, 1999, 5)  # an answer that came after the tick is still the latest action
    assert box.take_latest() == {0: 5} and box.size() <= 1
    assert box.future_dropped == 10_000 - 1


def test_the_world_says_which_action_it_applied_marks_resent_frames_and_drops_a_flood(start_router):
    router = start_router(1, run="world-once")
    run = router.run
    config = ServerConfig(run=run, scenario="tiny", seed=0, lockstep_timeout_s=3.0, wait_agents_s=WAIT_S,
                          status_every_s=0.1, connect=(router.endpoint,), creds_dir=router.creds_dir)
    server = WorldServer(config, announce=lambda line: None)
    thread = threading.Thread(target=server.run, daemon=True)
    frames: queue.Queue[codec.Observation] = queue.Queue()

    def next_obs() -> codec.Observation:
        return frames.get(timeout=WAIT_S)

    try:
        with router.session("uav0") as uav:
            uav.declare_subscriber(
                keyspace.obs_key(run, 0), lambda s: frames.put(codec.decode_observation(s.payload.to_bytes()))
            )
            actions = uav.declare_publisher(keyspace.action_key(run, 0), **RELIABLE)
            token = uav.liveliness().declare_token(keyspace.presence_key(run, 0))
            thread.start()
            seq = iter(range(1, 1_000_000))
            stream = codec.new_stream_id()

            def answer(msg: codec.Observation, action: int, step: int | None = None, sender: int = stream) -> None:
                step = msg.step if step is None else step
                actions.put(codec.encode_action(codec.Action(run, sender, msg.episode, step, next(seq), action)))

            first = next_obs()
            assert first.step == 0 and first.applied is None and not first.resent
            answer(first, 2)
            second = next_obs()
            assert (second.step, second.applied) == (1, 2)
            third = next_obs()  # no answer to step 1: the world hovered the UAV
            assert (third.step, third.applied, third.resent) == (2, HOVER, False)
            flood = 2000
            flooder = stream ^ 1  # another process with the agent's credentials
            for k in range(flood):  # valid actions for steps far ahead, on the agent's own key
                answer(third, 1, step=third.step + 10 + k, sender=flooder)
            answer(third, 2)  # behind the flood, in time
            fourth = next_obs()
            assert (fourth.step, fourth.applied) == (3, 2)
            wait_for(lambda: server.box.future_dropped == flood, "the flood to be counted")
            assert server.box.size() <= 3
            # The agent leaves and comes back: the world re-sends the current frame, marked as such.
            token.undeclare()
            wait_for(lambda: 0 not in server.present(), "the world to see the agent gone")
            token = uav.liveliness().declare_token(keyspace.presence_key(run, 0))
            seen: dict[tuple[int, int], codec.Observation] = {}
            while True:
                msg = next_obs()
                if msg.resent:
                    break
                seen[(msg.episode, msg.step)] = msg
            assert (msg.episode, msg.step) in seen  # a step already published, sent again
            original = seen[(msg.episode, msg.step)]
            assert msg.seq > original.seq and msg.applied == original.applied
            np.testing.assert_array_equal(msg.frame, original.frame)
    finally:
        server.stop()
        thread.join(WAIT_S)
    assert server.stats.future_actions_dropped == flood


def test_a_checkpoint_is_written_after_the_action_and_off_the_agents_thread(tmp_path, train_toml, monkeypatch):
    from training import checkpoint

    release, writing = threading.Event(), threading.Event()
    real_write = checkpoint.atomic_write

    def slow_write(path, write):
        writing.set()
        assert release.wait(WAIT_S), "never released"
        real_write(path, write)

    monkeypatch.setattr(checkpoint, "atomic_write", slow_write)
    policy = Policy(AgentConfig(mode="train", train_config=train_toml, checkpoint_dir=tmp_path / "agents",
                                checkpoint_every=2))
    done = threading.Event()

    def act_three_steps() -> None:
        for step in range(3):
            policy.act(0, frame(step), 0.5, False, False, step == 0, step, key=(1, 0, step))
            if hasattr(policy, "after_action"):
                policy.after_action()
        done.set()

    worker = threading.Thread(target=act_three_steps, daemon=True)
    worker.start()
    # The checkpoint due after step 1 is being written, and blocked, while the agent acts on.
    assert writing.wait(WAIT_S)
    assert done.wait(WAIT_S), "acting waited for the checkpoint to be written"
    path = tmp_path / "agents" / "uav0" / "learner.pt"
    assert not path.exists()
    release.set()
    wait_for(path.exists, "the checkpoint to be written")
    # The file holds the learner as it was when the checkpoint was due (2 transitions), not as it is now.
    state = checkpoint.read_learner_file(path)
    assert state["transitions"] == 2 and policy.learner.transitions == 3
    policy.close()
    restored = Policy(AgentConfig(mode="train", train_config=train_toml, checkpoint_dir=tmp_path / "agents"))
    assert restored.resumed and restored.learner.transitions == 3  # close() wrote the final one


def test_an_agent_restarted_from_a_checkpoint_resumes_its_pending_step_without_storing_it_twice(
    tmp_path, train_toml
):
    def policy() -> Policy:
        return Policy(AgentConfig(mode="train", train_config=train_toml, checkpoint_dir=tmp_path / "agents",
                                  checkpoint_every=10_000))

    first = policy()
    first.act(0, frame(0), 0.0, False, False, True, 0, key=(5, 2, 0))
    pending_action = first.act(0, frame(1), 1.0, False, False, False, 1, key=(5, 2, 1), applied=3)
    first.close()  # checkpointed with the action for (2, 1) waiting for its outcome

    # The world re-sends (2, 1) to the restarted agent: the same action goes out, nothing is stored.
    again = policy()
    written = again.learner.replay.write_count
    assert again.act(0, frame(1), 1.0, False, False, False, 1, key=(5, 2, 1), resent=True) == pending_action
    assert again.learner.replay.write_count == written
    # The next frame follows the pending one: a real transition, with the action the world applied.
    again.act(0, frame(2), 2.0, False, False, False, 2, key=(5, 2, 2), applied=HOVER)
    replay = again.learner.replay
    origins = [tuple(int(v) for v in o) for o in replay.origins[: len(replay)]]
    assert origins == [(5, 2, 0), (5, 2, 1), (5, 2, 2)]
    assert replay.flags[1] & COMPLETE and replay.actions[1] == HOVER and replay.next_serials[1] == 2
    assert again.resumes == 1

    # Restarted, but the world had moved on two steps: a resume, the pending action is dropped.
    later = policy()
    later.act(0, frame(4), 2.0, False, False, False, 4, key=(5, 2, 4), applied=HOVER)
    replay = later.learner.replay
    assert not replay.flags[1] & HAS_ACTION and replay.flags[0] & TRUNCATED and replay.next_serials[1] == -1
    assert [tuple(int(v) for v in replay.origins[s]) for s in range(3)] == [(5, 2, 0), (5, 2, 1), (5, 2, 4)]
    assert later.resumes == 1


def test_a_new_episode_whose_previous_end_never_came_cuts_the_chain(tmp_path, train_toml):
    policy = Policy(AgentConfig(mode="train", train_config=train_toml, checkpoint_dir=tmp_path / "agents"))
    policy.act(0, frame(0), 0.0, False, False, True, 0, key=(5, 0, 0))
    policy.act(0, frame(1), 1.0, False, False, False, 1, key=(5, 0, 1), applied=2)
    policy.act(0, frame(2), 0.0, False, False, True, 9, key=(5, 1, 0))  # episode 0's last steps were lost
    replay = policy.learner.replay
    assert replay.flags[0] & TRUNCATED and not replay.flags[1] & HAS_ACTION
    assert replay.next_serials[1] == -1 and replay.flags[2] & HAS_ACTION and policy.resumes == 1
