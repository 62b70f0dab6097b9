"""Transport: round trip of a camera frame to an agent process and its action back, and the lockstep ratio.

`rtt_p50_us`/`rtt_p99_us` (one hop, as `swarm launch` runs by default): this process opens the world's
own router session, exactly as `swarm world serve --listen` does (role `world`, the run's credentials and
access control), and publishes an 84x84x3 observation to a responder process (`swarm bench-pong`) that
connects to it over loopback TCP as `uav0` and answers each with an action; times are from the put to the
action's arrival. `rtt_two_hop_*`: the same with a separate `swarm router` process between the two, the
world a client of it (`swarm launch --router`).

`lockstep_ratio`: steps/s of the world server + one fly-mode agent process per UAV over Zenoh (one hop),
divided by steps/s of the same scenario and the same policies stepped in one process, in the same run
(untrained networks: the fabric's cost does not depend on the weights); `lockstep_two_hop_ratio` the same
with the separate router.

Early release (`world.release`, on by default): in every repeat the one-hop session also runs in strict lockstep
(``--no-early-release``), the two taking turns at going first. `lockstep_strict_ratio` is that arm's lockstep
ratio, `early_release_gain` the median of the repeats' paired ratios (early release over strict, steps/s), and
`early_fraction` the share of the world's frames that went out before their step was complete (from its summary
line), beside `lockstep_ratio`; `action_wait_ms_per_step` and `strict_action_wait_ms_per_step` the time a step the
world was blocked waiting for actions in each arm (medians).

With `--tls`: the cost of mutual TLS on every link instead. Each repeat runs the same fly session (one hop, the
world the router) over plain TCP and over TLS with client certificates (`swarm launch --tls`), which one goes
first alternating between repeats; `tls_steps_per_s` and `plain_steps_per_s` are the medians, `tls_ratio` the
median of the repeats' paired ratios (TLS over plain; goal >= 0.9), `tls_ratios` each repeat's. The round trip of
a frame is measured over both links too (`rtt_tls_p50_us` against `rtt_p50_us`).
"""

from __future__ import annotations

import argparse
import contextlib
import re
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

RUN = "bench-rtt"
FRAME_SHAPE = (84, 84, 3)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario for the lockstep ratio (default: s1)")
    parser.add_argument("--steps", type=int, default=600, help="world steps per lockstep measurement")
    parser.add_argument("--repeats", type=int, default=3, help="lockstep measurements; the median is reported")
    parser.add_argument("--pings", type=int, default=2000, help="round trips for each RTT figure")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-two-hop", action="store_true", help="measure the one-hop figures only")
    parser.add_argument("--render-workers", type=int, default=None, metavar="N",
                        help="the world's render workers (default: as swarm launch starts it)")
    parser.add_argument("--no-strict-arm", action="store_true",
                        help="skip the strict-lockstep arm (the one-hop session without early release)")
    parser.add_argument("--tls", action="store_true",
                        help="measure mutual TLS against plain TCP instead (paired repeats, alternating order)")


def run(args: argparse.Namespace) -> dict:
    if args.tls:
        return _tls_run(args)
    hops = ("one", "two") if not args.no_two_hop else ("one",)
    with tempfile.TemporaryDirectory(prefix="swarm-bench-transport-") as tmp:
        root = Path(tmp)
        rtts = {hop: sorted(_round_trips(root / f"rtt-{hop}", args.pings, hop)) for hop in hops}
        policies = _policies(root / "policies", args.scenario, args.seed)
        arms = ("one", "strict") if not args.no_strict_arm else ("one",)
        rates: dict[str, list[float]] = {"single": [], **{arm: [] for arm in (*arms, *hops[1:])}}
        early: list[float] = []
        waits: dict[str, list[float]] = {arm: [] for arm in arms}
        for repeat in range(args.repeats):
            rates["single"].append(_in_process(args.scenario, policies, args.steps, args.seed))
            for arm in arms if repeat % 2 == 0 else arms[::-1]:
                rate, fraction, wait_ms = _lockstep_run(
                    root / f"launch{repeat}-{arm}", args.scenario, policies, args.steps, args.seed,
                    separate_router=False, workers=args.render_workers, early_release=arm == "one",
                )
                rates[arm].append(rate)
                if wait_ms is not None:
                    waits[arm].append(wait_ms)
                if arm == "one" and fraction is not None:
                    early.append(fraction)
            for hop in hops[1:]:
                rates[hop].append(_over_zenoh(root / f"launch{repeat}-{hop}", args.scenario, policies, args.steps,
                                              args.seed, separate_router=hop == "two", workers=args.render_workers))
            said = f", early fraction {early[-1]:.3f}" if early else ""
            said += "".join(f", {arm} waits {values[-1]:.2f} ms a step" for arm, values in waits.items() if values)
            print(f"repeat {repeat}: " + ", ".join(f"{name} {values[-1]:.1f} steps/s" for name, values in
                                                   rates.items()) + said, file=sys.stderr, flush=True)
    single = statistics.median(rates["single"])
    one = statistics.median(rates["one"])
    figures = {
        "rtt_p50_us": _percentile_us(rtts["one"], 0.5),
        "rtt_p99_us": _percentile_us(rtts["one"], 0.99),
        "rtt_samples": len(rtts["one"]),
        "lockstep_steps_per_s": round(one, 1),
        "in_process_steps_per_s": round(single, 1),
        "lockstep_ratio": round(one / single, 3),
        "lockstep_ratios": [round(a / b, 3) for a, b in zip(rates["one"], rates["single"], strict=True)],
        "early_fraction": round(statistics.median(early), 3) if early else None,
        "early_fractions": [round(f, 3) for f in early],
        "action_wait_ms_per_step": round(statistics.median(waits["one"]), 3) if waits["one"] else None,
        "scenario": args.scenario,
        "render_workers": args.render_workers,
        "goal_rtt_p50_us": 200,
        "goal_lockstep_ratio": 1.2,
    }
    if "strict" in rates:
        gains = [a / b for a, b in zip(rates["one"], rates["strict"], strict=True)]
        figures |= {
            "lockstep_strict_steps_per_s": round(statistics.median(rates["strict"]), 1),
            "lockstep_strict_ratio": round(statistics.median(rates["strict"]) / single, 3),
            "lockstep_strict_ratios": [round(a / b, 3) for a, b in zip(rates["strict"], rates["single"],
                                                                       strict=True)],
            "early_release_gain": round(statistics.median(gains), 3),
            "early_release_gains": [round(g, 3) for g in gains],
            "strict_action_wait_ms_per_step": (round(statistics.median(waits["strict"]), 3) if waits["strict"]
                                               else None),
        }
    if "two" in rtts:
        two = statistics.median(rates["two"])
        figures |= {
            "rtt_two_hop_p50_us": _percentile_us(rtts["two"], 0.5),
            "rtt_two_hop_p99_us": _percentile_us(rtts["two"], 0.99),
            "lockstep_two_hop_steps_per_s": round(two, 1),
            "lockstep_two_hop_ratio": round(two / single, 3),
        }
    return figures


def _tls_run(args: argparse.Namespace) -> dict:
    """Steps/s and round trips over mutual TLS against plain TCP, in the same run, repeats paired."""
    if args.repeats < 1:
        raise ValueError(f"--repeats {args.repeats} is out of range: at least 1")
    links = ("plain", "tls")
    with tempfile.TemporaryDirectory(prefix="swarm-bench-tls-") as tmp:
        root = Path(tmp)
        rtts = {link: sorted(_round_trips(root / f"rtt-{link}", args.pings, "one", tls=link == "tls"))
                for link in links} if args.pings > 0 else {}
        policies = _policies(root / "policies", args.scenario, args.seed)
        rates: dict[str, list[float]] = {link: [] for link in links}
        for repeat in range(args.repeats):
            for link in links if repeat % 2 == 0 else links[::-1]:
                rates[link].append(_over_zenoh(root / f"launch{repeat}-{link}", args.scenario, policies, args.steps,
                                               args.seed, separate_router=False, workers=args.render_workers,
                                               tls=link == "tls"))
            print(f"repeat {repeat}: plain {rates['plain'][-1]:.1f} steps/s, tls {rates['tls'][-1]:.1f} steps/s, "
                  f"ratio {rates['tls'][-1] / rates['plain'][-1]:.3f}", file=sys.stderr, flush=True)
    ratios = [tls / plain for tls, plain in zip(rates["tls"], rates["plain"], strict=True)]
    figures = {
        "tls_steps_per_s": round(statistics.median(rates["tls"]), 1),
        "plain_steps_per_s": round(statistics.median(rates["plain"]), 1),
        "tls_ratio": round(statistics.median(ratios), 3),
        "tls_ratios": [round(r, 3) for r in ratios],
        "tls_rates": [round(r, 1) for r in rates["tls"]],
        "plain_rates": [round(r, 1) for r in rates["plain"]],
        "repeats": args.repeats,
        "steps": args.steps,
        "scenario": args.scenario,
        "render_workers": args.render_workers,
        "goal_tls_ratio": 0.9,
    }
    if rtts:
        figures |= {
            "rtt_p50_us": _percentile_us(rtts["plain"], 0.5),
            "rtt_p99_us": _percentile_us(rtts["plain"], 0.99),
            "rtt_tls_p50_us": _percentile_us(rtts["tls"], 0.5),
            "rtt_tls_p99_us": _percentile_us(rtts["tls"], 0.99),
            "rtt_samples": len(rtts["tls"]),
        }
    return figures


def _percentile_us(sorted_rtts: list[float], q: float) -> float:
    return round(sorted_rtts[min(len(sorted_rtts) - 1, int(len(sorted_rtts) * q))] * 1e6, 1)


@contextlib.contextmanager
def _world_session(folder: Path, hop: str, tls: bool = False) -> Iterator[tuple[object, str]]:
    """The world's session and the endpoint agents connect to: the world's own router (one hop), or a client of a
    separate `swarm router` process (two hops); ``tls``: a tls/ endpoint (mutual TLS)."""
    from swarm.fabric import open_session
    from swarm.fabric.router import RouterConfig, open_router
    from swarm.fabric.session import lowlatency_fits
    from swarm.launcher import free_port
    from swarm.processes import Child

    endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{free_port()}"
    creds = folder / "creds"
    if hop == "one":
        # As the world opens its router for frames of this size (low-latency links where they fit).
        config = RouterConfig(run=RUN, agents=1, creds_dir=creds, listen=(endpoint,),
                              lowlatency=lowlatency_fits(FRAME_SHAPE))
        session, _ = open_router(config)
        with session:
            yield session, endpoint
        return
    router = Child("router", ["router", "--run", RUN, "--agents", "1", "--listen", endpoint, "--creds-dir",
                              str(creds)], folder / "router.log").start()
    try:
        router.wait_ready(30)
        with open_session("world", RUN, [endpoint], creds) as session:
            yield session, endpoint
    finally:
        router.stop()


def _round_trips(folder: Path, pings: int, hop: str, tls: bool = False) -> list[float]:
    import numpy as np
    import zenoh

    from swarm.fabric import codec, keyspace, wait_matched
    from swarm.processes import Child

    with _world_session(folder, hop, tls) as (session, endpoint):
        pong = Child("pong", ["bench-pong", "--run", RUN, "--connect", endpoint, "--creds-dir", str(folder / "creds")],
                     folder / "pong.log").start()
        try:
            pong.wait_ready(30)
            # A channel read by this thread: the answer does not have to cross to another thread first.
            answers = session.declare_subscriber(keyspace.action_key(RUN, 0))
            publisher = session.declare_publisher(
                keyspace.obs_key(RUN, 0), congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            if not wait_matched(publisher, 30.0):
                raise RuntimeError("the responder's subscription never reached the router")
            frame = np.random.default_rng(0).integers(0, 256, FRAME_SHAPE, dtype=np.uint8)
            rtts = []
            for i in range(pings + 50):
                start = time.perf_counter()
                publisher.put(codec.encode_observation(
                    codec.Observation(RUN, 1, 0, i, i + 1, 0.0, False, False, frame, run_step=i)))
                if answers.recv() is None:
                    raise RuntimeError("the responder closed")
                if i >= 50:  # the first round trips warm up both processes
                    rtts.append(time.perf_counter() - start)
            return rtts
        finally:
            pong.stop()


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


def _over_zenoh(folder: Path, scenario: str, policies: Path, steps: int, seed: int, separate_router: bool,
                workers: int | None = None, tls: bool = False) -> float:
    return _lockstep_run(folder, scenario, policies, steps, seed, separate_router, workers, tls)[0]


def _lockstep_run(
    folder: Path, scenario: str, policies: Path, steps: int, seed: int, separate_router: bool,
    workers: int | None = None, tls: bool = False, early_release: bool = True,
) -> tuple[float, float | None, float | None]:
    """Steps/s of a fly session, the share of its frames the world released early and the milliseconds a step it
    was blocked waiting for actions (None: it did not say)."""
    from swarm.launcher import LaunchConfig, Launcher
    from world import load_scenario

    extra = {} if workers is None else {"render_workers": workers}
    cfg = LaunchConfig(scenario=scenario, agents=load_scenario(scenario).n_uavs, mode="fly", steps=steps, seed=seed,
                       run="bench-lockstep", out=folder, policy_dir=policies, restart_agents=False,
                       router=separate_router, tls=tls, early_release=early_release, **extra)
    Launcher(cfg, say=lambda line: None, progress=False).run()
    text = (folder / "logs" / "world.log").read_text()
    found = re.findall(r"world: (\d+) steps, .* ([\d.]+) s$", text, flags=re.MULTILINE)
    if not found:
        raise RuntimeError(f"the world printed no summary: see {folder / 'logs' / 'world.log'}")
    total, elapsed = found[-1]
    frames = re.findall(r"world: .* (\d+) of (\d+) frames early, ", text, flags=re.MULTILINE)
    fraction = int(frames[-1][0]) / int(frames[-1][1]) if frames and int(frames[-1][1]) else None
    waits = re.findall(r"world: .* ([\d.]+) ms a step waiting for actions, ", text, flags=re.MULTILINE)
    return int(total) / float(elapsed), fraction, float(waits[-1]) if waits else None
