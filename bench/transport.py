"""Transport: round trip of a camera frame to an agent process and its action back, and the lockstep ratio.

`rtt_p50_us`/`rtt_p99_us`: a `world`-role session publishes an 84x84x3 observation through the router to
a responder process connected as `uav0`, which answers each with an action; times are from the put to
the action's arrival. `lockstep_ratio`: steps/s of the world server + one fly-mode agent process per UAV
over Zenoh, divided by steps/s of the same scenario and the same policies stepped in one process, in
the same run (untrained networks: the fabric's cost does not depend on the weights).
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario for the lockstep ratio (default: s1)")
    parser.add_argument("--steps", type=int, default=600, help="world steps per lockstep measurement")
    parser.add_argument("--repeats", type=int, default=3, help="lockstep measurements; the median is reported")
    parser.add_argument("--pings", type=int, default=2000, help="round trips for the RTT figures")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> dict:
    with tempfile.TemporaryDirectory(prefix="swarm-bench-transport-") as tmp:
        root = Path(tmp)
        rtts = _round_trips(root / "rtt", args.pings)
        policies = _policies(root / "policies", args.scenario, args.seed)
        fabric, single = [], []
        for repeat in range(args.repeats):
            single.append(_in_process(args.scenario, policies, args.steps, args.seed))
            fabric.append(_over_zenoh(root / f"launch{repeat}", args.scenario, policies, args.steps, args.seed))
            print(f"repeat {repeat}: over Zenoh {fabric[-1]:.1f} steps/s, one process {single[-1]:.1f} steps/s",
                  file=sys.stderr, flush=True)
    rtts.sort()
    zenoh_rate, single_rate = statistics.median(fabric), statistics.median(single)
    return {
        "rtt_p50_us": round(rtts[len(rtts) // 2] * 1e6, 1),
        "rtt_p99_us": round(rtts[int(len(rtts) * 0.99)] * 1e6, 1),
        "rtt_samples": len(rtts),
        "lockstep_steps_per_s": round(zenoh_rate, 1),
        "in_process_steps_per_s": round(single_rate, 1),
        "lockstep_ratio": round(zenoh_rate / single_rate, 3),
        "scenario": args.scenario,
        "goal_rtt_p50_us": 300,
        "goal_lockstep_ratio": 1.0,
    }


def _round_trips(folder: Path, pings: int) -> list[float]:
    import numpy as np
    import zenoh

    from swarm.fabric import codec, keyspace, open_session, wait_matched
    from swarm.launcher import free_port
    from swarm.processes import Child

    run_name = "bench-rtt"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    creds = folder / "creds"
    router = Child("router", ["router", "--run", run_name, "--agents", "1", "--listen", endpoint, "--creds-dir",
                              str(creds)], folder / "router.log").start()
    pong = None
    try:
        router.wait_ready(30)
        pong = Child("pong", ["bench-pong", "--run", run_name, "--connect", endpoint, "--creds-dir", str(creds)],
                     folder / "pong.log").start()
        pong.wait_ready(30)
        with open_session("world", run_name, [endpoint], creds) as session:
            # A channel read by this thread: the answer does not have to cross to another thread first.
            answers = session.declare_subscriber(keyspace.action_key(run_name, 0))
            publisher = session.declare_publisher(
                keyspace.obs_key(run_name, 0), congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            if not wait_matched(publisher, 30.0):
                raise RuntimeError("the responder's subscription never reached the router")
            frame = np.random.default_rng(0).integers(0, 256, (84, 84, 3), dtype=np.uint8)
            rtts = []
            for i in range(pings + 50):
                start = time.perf_counter()
                publisher.put(codec.encode_observation(
                    codec.Observation(run_name, 1, 0, i, i + 1, 0.0, False, False, frame, run_step=i)))
                if answers.recv() is None:
                    raise RuntimeError("the responder closed")
                if i >= 50:  # the first round trips warm up both processes
                    rtts.append(time.perf_counter() - start)
        return rtts
    finally:
        if pong is not None:
            pong.stop()
        router.stop()


def _policies(folder: Path, scenario: str, seed: int) -> Path:
    """One untrained C51-Duel learner checkpoint per UAV, as fly mode loads them."""
    from training.checkpoint import save_learner
    from training.config import make_config
    from training.learner import Learner
    from world import load_scenario

    config = make_config("c51-duel", "cpu", scenario=scenario, seed=seed, buffer_size=64, batch_size=8)
    for i in range(load_scenario(scenario).n_uavs):
        learner = Learner(config, seed + i)
        save_learner(learner, folder / f"uav{i}.pt", run_dir=folder, frames_dir=Path(f"replay{i}"), segments=[])
    return folder


def _in_process(scenario: str, policies: Path, steps: int, seed: int) -> float:
    from agents.agent import load_greedy_policy
    from training.runtime import configure_torch
    from world import episode_seed, make_env

    configure_torch(1)
    env = make_env(scenario)
    acts = [load_greedy_policy(policies / f"uav{i}.pt") for i in range(env.config.n_uavs)]
    try:
        episode = 0
        observations, _ = env.reset(seed=episode_seed(seed, episode))
        start = time.perf_counter()
        for _ in range(steps):
            actions = {a: acts[int(a.split("_")[1])](observations[a]) for a in env.agents}
            observations, *_ = env.step(actions)
            if not env.agents:
                episode += 1
                observations, _ = env.reset(seed=episode_seed(seed, episode))
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


def _over_zenoh(folder: Path, scenario: str, policies: Path, steps: int, seed: int) -> float:
    from swarm.launcher import LaunchConfig, Launcher
    from world import load_scenario

    cfg = LaunchConfig(scenario=scenario, agents=load_scenario(scenario).n_uavs, mode="fly", steps=steps, seed=seed,
                       run="bench-lockstep", out=folder, policy_dir=policies, restart_agents=False)
    Launcher(cfg, say=lambda line: None, progress=False).run()
    text = (folder / "logs" / "world.log").read_text()
    found = re.findall(r"world: (\d+) steps, .* ([\d.]+) s$", text, flags=re.MULTILINE)
    if not found:
        raise RuntimeError(f"the world printed no summary: see {folder / 'logs' / 'world.log'}")
    total, elapsed = found[-1]
    return int(total) / float(elapsed)
