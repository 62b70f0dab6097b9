"""A world SIGKILLed mid-episode in training comes back from its checkpoint: the run goes on, the agents
re-synchronise, every step is stored once in the replay, and the run is the uninterrupted one's."""

from __future__ import annotations

import json
import re
import signal
import threading
import time

import pytest

from swarm.launcher import LaunchConfig, Launcher
from training.checkpoint import read_learner_file
from training.config import make_config
from training.replay import COMPLETE, HAS_ACTION
from training.trainer import Trainer
from world import make_env
from world.server import ServerConfig, WorldJournal

STEPS = 200
WAIT_S = 120.0
# Learning starts early, so that a step stored twice or lost would change the later actions.
LEARNER = {"learning_starts": 30, "train_every": 2, "batch_size": 8, "target_update_every": 30,
           "epsilon_decay_steps": 300, "buffer_size": 1000, "log_every": 10_000, "torch_threads": 1}


def wait_for(condition, what: str, runner: threading.Thread) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > deadline or not runner.is_alive():
            raise AssertionError(f"timed out waiting for {what}" if runner.is_alive()
                                 else f"the session ended before {what}")
        time.sleep(0.02)


def journaled_steps(path) -> int:
    """Steps of the current episode in the world's checkpoint."""
    try:
        return sum('"kind": "step"' in line for line in path.read_text().splitlines())
    except OSError:
        return 0


def traced_steps(path) -> int:
    """Lines of the world's trace so far (a step a line; a step taken again after a restart counts twice)."""
    try:
        return path.read_text().count("\n")
    except OSError:
        return 0


def in_process_trace(tmp_path) -> list[dict]:
    env = make_env("tiny")
    trace: list[dict] = []
    step = env.step

    def recorded(actions):
        episode, at = env.episode, env.step_count
        out = step(actions)
        trace.append({"episode": episode, "step": at, "actions": dict(actions), "rewards": out[1],
                      "terminated": out[2], "truncated": out[3]})
        return out

    env.step = recorded
    trainer = Trainer(make_config("c51-duel", "cpu", scenario="tiny", seed=3, steps=STEPS, **LEARNER),
                      tmp_path / "in_process", env=env)
    trainer.run(progress=False)
    trainer.close()
    env.close()
    return [json.loads(json.dumps(r, sort_keys=True)) for r in trace]


def test_a_world_killed_mid_episode_resumes_and_every_step_is_stored_once(tmp_path):
    reference = in_process_trace(tmp_path)
    trace = tmp_path / "trace.jsonl"
    launch = LaunchConfig(
        scenario="tiny", agents=1, mode="train", steps=STEPS, seed=3, run="comeback", out=tmp_path / "run",
        train_overrides=LEARNER, trace=trace, lockstep_timeout_s=60.0, restart_agents=False, world_restarts=2,
    )
    launcher = Launcher(launch, say=lambda line: None, progress=False)
    summary: dict = {}
    runner = threading.Thread(target=lambda: summary.update(launcher.run()), daemon=True)
    runner.start()
    try:
        for kill, at in enumerate((40, 110)):
            # The world's trace (a line a step, written as it steps), not its status: a status comes every half
            # second, and a quiet machine takes the whole run in about that time.
            wait_for(lambda at=at: traced_steps(trace) >= at, f"{at} steps", runner)
            # Mid-episode: the world has journaled a few steps of its episode.
            wait_for(lambda: journaled_steps(launcher.world_state) >= 3, "a few steps into an episode", runner)
            world = launcher.children["world"]
            old = world.pid
            world.signal(signal.SIGKILL)
            wait_for(lambda k=kill, w=world, o=old: launcher.world_restarts == k + 1 and w.pid != o
                     and w.ready.is_set(), "the world's restart", runner)
        runner.join(WAIT_S * 2)
    finally:
        launcher.stop()
        runner.join(WAIT_S)
    assert not runner.is_alive() and summary, "the session did not end"
    assert summary["world_restarts"] == 2 and summary["status"]["world_restarts"] == 2
    assert summary["status"]["total_steps"] == STEPS and summary["status"]["missed_actions"] == 0
    log = launcher.children["world"].log_path.read_text()
    assert len(re.findall(r"^world restart \d+: ", log, re.MULTILINE)) == 2
    # Mid-episode (an episode may also end in the instant between the look at the journal and the kill).
    resumed = re.findall(r"world restart \d+: resumed episode \d+ at step (\d+)", log)
    assert any(int(step) > 0 for step in resumed), resumed

    # The world's trace: a step it wrote but had not journaled when it died comes twice, the same.
    steps: dict[tuple[int, int], dict] = {}
    for line in trace.read_text().splitlines():
        record = json.loads(line)
        key = (record["episode"], record["step"])
        assert steps.setdefault(key, record) == record, f"step {key} differs after the restart"
    # The uninterrupted run, exactly: the same actions (the learner's, after its updates) and outcomes.
    assert [json.loads(json.dumps(r, sort_keys=True)) for r in steps.values()] == reference

    # The replay holds every step once, with the action the world applied.
    arrays = read_learner_file(tmp_path / "run" / "agents" / "uav0" / "learner.pt")["replay_arrays"]
    origins, flags, actions = arrays["origins"].numpy(), arrays["flags"].numpy(), arrays["actions"].numpy()
    stored = [(tuple(int(v) for v in origins[s][1:]), int(actions[s]), bool(flags[s] & COMPLETE))
              for s in range(len(origins)) if origins[s][0] >= 0 and flags[s] & HAS_ACTION]
    keys = [key for key, _, _ in stored]
    assert len(keys) == len(set(keys)), "a step stored twice"
    # Every step the world took has its outcome; only the frame after the last one waits for its own.
    complete = {key: action for key, action, done in stored if done}
    assert sorted(complete) == sorted(steps), "a step lost, or one the world never took"
    assert len(stored) - len(complete) <= 1
    assert all(action == steps[key]["actions"]["uav_0"] for key, action in complete.items())


def test_the_world_checkpoint_keeps_one_episode_and_reads_back_what_was_whole(tmp_path):
    path = tmp_path / "world" / "state.jsonl"
    journal = WorldJournal(path)
    journal.begin(4, {"total_steps": 100})
    journal.step(4, 0, {"uav_0": 1}, 0)
    journal.step(4, 1, {"uav_0": 6}, 1)
    journal.close()
    with open(path, "a") as cut:
        cut.write('{"kind": "step", "episode": 4, "st')  # killed while writing a line
    start, steps, ended = WorldJournal.read(path)
    assert start["episode"] == 4 and start["total_steps"] == 100 and ended is None
    assert [r["actions"]["uav_0"] for r in steps] == [1, 6] and steps[1]["missed"] == 1
    journal.begin(4, {"total_steps": 100}, steps)  # a restarted world going on with the same episode
    journal.end(4, True)
    journal.close()
    assert WorldJournal.read(path)[1] == steps and WorldJournal.read(path)[2]["success"] is True
    journal.begin(5, {"total_steps": 102})  # the next episode replaces the file
    journal.close()
    assert WorldJournal.read(path)[:2] == ({"kind": "episode", "episode": 5, "total_steps": 102}, [])
    path.write_text('{"kind": "step", "episode": 5, "step": 0}\n')
    with pytest.raises(ValueError, match="holds no episode start"):
        WorldJournal.read(path)
    with pytest.raises(ValueError, match="resume needs state"):
        ServerConfig(resume="step")
    with pytest.raises(ValueError, match="resume='later' is unknown"):
        ServerConfig(resume="later", state=path)


def test_in_fly_mode_a_restarted_world_starts_the_next_episode_and_the_recording_marks_the_gap(tmp_path):
    from swarm.recording.inspection import inspect_recording

    trained = tmp_path / "trained"
    Trainer(make_config("c51-duel", "cpu", scenario="tiny", seed=1, steps=20, **LEARNER), trained).run(progress=False)
    policies = tmp_path / "policies"
    policies.mkdir()
    (policies / "uav0.pt").write_bytes(sorted((trained / "checkpoints").glob("learner_0-*.pt"))[-1].read_bytes())
    recording = tmp_path / "run" / "session.mcap"
    launch = LaunchConfig(scenario="tiny", agents=1, mode="fly", episodes=3, seed=2, run="comeback-fly",
                          out=tmp_path / "run", policy_dir=policies, record=recording, restart_agents=False,
                          world_restarts=1)
    launcher = Launcher(launch, say=lambda line: None, progress=False)
    summary: dict = {}
    runner = threading.Thread(target=lambda: summary.update(launcher.run()), daemon=True)
    runner.start()
    try:
        wait_for(lambda: journaled_steps(launcher.world_state) >= 3, "a few steps into the first episode", runner)
        launcher.children["world"].signal(signal.SIGKILL)
        runner.join(WAIT_S * 2)
    finally:
        launcher.stop()
        runner.join(WAIT_S)
    assert not runner.is_alive() and summary, "the session did not end"
    assert summary["world_restarts"] == 1 and summary["episodes"] == 3
    found = inspect_recording(recording)
    [restart] = found.world_restarts
    assert restart["resume"] == "episode" and restart["interrupted_episode"] == 0 and restart["interrupted_step"] >= 3
    assert (restart["episode"], restart["step"]) == (1, 0)
    assert [e["episode"] for e in found.ended_episodes] == [1, 2, 3]  # episode 0 was cut: it never ended
    assert "world restarts: 1" in found.text() and "went on at the next episode, episode 1" in found.text()


def test_an_agent_takes_a_restarted_worlds_resent_frame_of_the_step_it_last_took_but_no_other_repeat():
    import numpy as np

    from swarm.fabric import codec

    frame = np.zeros(codec.OBSERVATION_SHAPE, dtype=np.uint8)
    intake = codec.observation_intake("comeback", once_per_step=True)

    def observation(stream, seq, resent=False):
        return codec.encode_observation(codec.Observation("comeback", stream, 3, 7, seq, 0.0, False, False, frame,
                                                          run_step=40, applied=2, resent=resent))

    assert intake.accept(observation(11, 5)) is not None
    assert intake.accept(observation(11, 6, resent=True)) is None  # the same world re-sending: a repeat
    assert intake.accept(observation(12, 1)) is None  # a new world's frame of that step, not re-sent: a repeat
    taken = intake.accept(observation(13, 1, resent=True))  # a restarted world sending it again
    assert taken is not None and taken.resent and taken.stream == 13
    assert intake.counts.repeats == 2 and intake.counts.restarts == 1
