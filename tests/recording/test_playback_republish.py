"""End to end: `swarm world serve` and a fly-mode agent, recorded by `swarm record`; then the recording is
published back (`republish`) to a fresh agent with the same checkpoint, which answers with the recorded actions."""

from __future__ import annotations

import signal
import threading
from pathlib import Path

import pytest

from swarm.fabric import codec, keyspace
from swarm.processes import Child
from swarm.recording.inspection import inspect_recording
from swarm.recording.playback import RepublishConfig, republish
from tests.fabric.router_harness import WAIT_S
from tests.recording.recording_support import (
    by_topic,
    collect,
    end,
    recorded,
    recorder_child,
    stopped_at_exit,
    wait_until,
)


def checkpoint(folder: Path) -> Path:
    """A learner checkpoint as training writes it, of an untrained network whose greedy action depends on what
    the camera sees (most seeds give a network that picks one action whatever the frame: a test of nothing)."""
    from training.checkpoint import save_learner
    from training.config import make_config
    from training.learner import Learner
    from world import make_env

    env = make_env("tiny")
    frames = [env.reset(seed=0)[0]["uav_0"]]
    for action in (2, 1, 2, 2):
        frames.append(env.step({"uav_0": action})[0]["uav_0"])
    env.close()
    config = make_config(
        "c51-duel",
        "cpu",
        buffer_size=64,
        batch_size=8,
        learning_starts=10,
        train_every=2,
        target_update_every=15,
        epsilon_decay_steps=60,
    )
    learner = next(
        learner
        for learner in (Learner(config, seed=seed) for seed in range(50))
        if len({learner.greedy_action(frame) for frame in frames}) > 1
    )
    path = folder / "uav0.pt"
    save_learner(learner, path, run_dir=folder, frames_dir=Path("replay"), segments=[])
    return path


class AgentThread:
    """A fly-mode `agents.agent.Agent` for UAV 0, running in a thread of the test."""

    def __init__(self, router, policy: Path) -> None:
        from agents.agent import Agent, AgentConfig

        self.ready = threading.Event()
        config = AgentConfig(
            run=router.run,
            uav=0,
            mode="fly",
            policy=policy,
            connect=(router.endpoint,),
            creds_dir=router.creds_dir,
            world_timeout_s=60.0,
        )
        self.agent = Agent(config, announce=lambda line: line.startswith("ready:") and self.ready.set())
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        assert self.ready.wait(WAIT_S * 2), f"agent not ready: {self.errors}"

    def _run(self) -> None:
        try:
            self.agent.run()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.errors.append(exc)

    def stop(self) -> None:
        self.agent.stop()
        self.thread.join(WAIT_S)
        assert not self.thread.is_alive() and not self.errors, self.errors


def decisions(payloads: list[bytes]) -> list[tuple[int, int, int]]:
    return [(a.episode, a.step, a.action) for a in map(codec.decode_action, payloads)]


def test_a_checkpoint_replayed_against_its_recording_repeats_its_actions(start_router, tmp_path):
    router = start_router(1)
    run = router.run
    policy = checkpoint(tmp_path)
    out = tmp_path / "live.mcap"
    action_key = keyspace.action_key(run, 0)

    live = AgentThread(router, policy)
    with stopped_at_exit(recorder_child(router, out, tmp_path / "recorder.log", "--agents", "1")) as rec:
        world = Child(
            "world",
            [
                "world",
                "serve",
                "--run",
                run,
                "--scenario",
                "tiny",
                "--steps",
                "20",
                "--connect",
                router.endpoint,
                "--creds-dir",
                str(router.creds_dir),
            ],
            tmp_path / "world.log",
        ).start()
        with stopped_at_exit(world):
            world.wait_ready(WAIT_S * 3)
            assert world.process.wait(timeout=60) == 0, world.last_lines()
        wait_until(
            lambda: len(by_topic(recorded(out)[0]).get(action_key, [])) == live.agent.stats.actions,
            "every action of the live agent in the file",
        )
        assert end(rec, signal.SIGTERM) == 0
    live.stop()
    found = inspect_recording(out)
    assert found.finished and sum(found.dropped.values()) == 0
    recorded_actions = decisions([m.data for m in by_topic(recorded(out)[0])[action_key]])
    assert len(recorded_actions) == live.agent.stats.actions > 2
    assert len({action for _, _, action in recorded_actions}) > 1, "the policy's actions depend on the frames"

    with router.session("world") as observer:
        # The router must know the replayed agent's subscription (and no longer the live one's) before the
        # frames go out: a frame routed before it does reaches no one.
        probe = observer.declare_publisher(keyspace.obs_key(run, 0))
        wait_until(lambda: not probe.matching_status.matching, "the live agent's subscription to go")
        replayed = AgentThread(router, policy)
        wait_until(lambda: probe.matching_status.matching, "the replayed agent's subscription at the router")
        probe.undeclare()
        answers = collect(observer, action_key)
        sent = republish(
            RepublishConfig(
                recording=out,
                run=run,
                creds_dir=router.creds_dir,
                connect=(router.endpoint,),
                speed=10.0,
                wait_agents_s=WAIT_S,
            ),
            threading.Event(),
            announce=lambda line: None,
        )
        assert sent["present"] == [0] and sent["observations"] == found.channels[keyspace.obs_key(run, 0)]["messages"]
        got = wait_until(
            lambda: len(answers) >= len(recorded_actions) and list(answers),
            lambda: f"the replayed actions: {len(answers)} of {len(recorded_actions)} came back; the agent's "
            f"stats {replayed.agent.stats}, its intake's counts {[i.counts for i in replayed.agent.intakes.values()]}, "
            f"its errors {replayed.errors}",
        )
    replayed.stop()
    assert decisions(got) == recorded_actions


def test_a_negative_linger_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"linger_s=-1 is out of range"):
        RepublishConfig(recording=tmp_path / "x.mcap", run="r", creds_dir=tmp_path, linger_s=-1)
