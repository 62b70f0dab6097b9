"""Over Zenoh, world + 3 agent processes in lockstep give exactly the in-process trainer's run."""

from __future__ import annotations

import json

import pytest

from swarm.launcher import LaunchConfig, Launcher
from training.config import make_config
from training.trainer import Trainer, train
from world import make_env

STEPS = 200
SHORT = 150
# Small enough that learning starts early and the updates change the actions within the run.
LEARNER = {
    "learning_starts": 40,
    "train_every": 2,
    "batch_size": 8,
    "target_update_every": 30,
    "epsilon_decay_steps": 400,
    "buffer_size": 2000,
    "log_every": 10_000,
    "torch_threads": 1,
}


class RecordingEnv:
    """The world, recording each step as the world server's trace does."""

    def __init__(self, env) -> None:
        self._env = env
        self.trace: list[dict] = []

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, actions):
        episode, step = self._env.episode, self._env.step_count
        out = self._env.step(actions)
        _, rewards, terms, truncs, _ = out
        self.trace.append(
            {"episode": episode, "step": step, "actions": dict(actions), "rewards": rewards,
             "terminated": terms, "truncated": truncs}
        )
        return out


def normalise(record: dict) -> dict:
    return json.loads(json.dumps(record, sort_keys=True))


# Pipelined learners whose updates are staggered (UAV i at the steps t where t + i is a multiple of 3) and run
# at a lower priority than the threads that act.
STAGGERED = {"train_every": 3, "update_stagger": True, "update_priority": "low"}


@pytest.mark.parametrize(("policy", "steps", "lag", "tuned", "extra"),
                         [("ip", STEPS, 0, False, {}), ("sp", SHORT, 0, False, {}), ("ip", STEPS, 2, False, {}),
                          ("ip", SHORT, 0, True, {}), ("ip", SHORT, 2, False, STAGGERED)],
                         ids=["ip", "sp", "ip-pipelined", "ip-tuned", "ip-pipelined-staggered-low"])
def test_lockstep_over_zenoh_equals_the_in_process_trainer(tmp_path, policy, steps, lag, tuned, extra):
    """IP: three agent processes, one learner each. SP: one central agent process acting for all three.
    With ``lag``, the learners are pipelined (their updates on threads, acting ``lag`` steps later) in both.
    ``tuned``: a fine-tune, every learner started from another run's networks, with a guided span, a margin
    loss toward them and a refit of the values (each agent process loads its own UAV's network). ``extra``:
    more learner settings, the same in both."""
    learner = LEARNER | ({"update_lag": lag} if lag else {}) | extra
    if tuned:
        source = tmp_path / "source"
        start = make_config("c51-duel", "cpu", scenario="s1", seed=8, steps=60, **LEARNER)
        train(start, source, progress=False)
        learner |= {"init_from": str(source), "guide_steps": 20, "guide_decay_steps": steps, "prior_weight": 0.5,
                    "refit_steps": steps // 2, "epsilon_start": 0.3}
    env = RecordingEnv(make_env("s1"))
    config = make_config("c51-duel", "cpu", scenario="s1", seed=3, steps=steps, policy=policy, **learner)
    trainer = Trainer(config, tmp_path / "in_process", env=env)
    trainer.run(progress=False)
    trainer.close()
    env.close()
    assert len(env.trace) == steps

    trace = tmp_path / "trace.jsonl"
    launch = LaunchConfig(
        scenario="s1", agents=3, mode="train", steps=steps, seed=3, run="equiv", out=tmp_path / "zenoh", policy=policy,
        train_overrides=learner, trace=trace, lockstep_timeout_s=60.0, restart_agents=False,
    )
    summary = Launcher(launch, say=lambda line: None, progress=False).run()
    over_zenoh = [json.loads(line) for line in trace.read_text().splitlines()]
    assert summary["status"].get("missed_actions", 0) == 0
    assert len(over_zenoh) == steps
    episode_ends = sum(any(r["terminated"].values()) or any(r["truncated"].values()) for r in env.trace)
    assert episode_ends >= 2  # the comparison crosses UAVs' episode ends
    for step, (mine, theirs) in enumerate(zip(env.trace, over_zenoh, strict=True)):
        assert normalise(mine) == normalise(theirs), f"first difference at step {step}"
