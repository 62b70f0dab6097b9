"""Transport: round trip of a camera frame to an agent process and its action back, and the lockstep ratio.

`rtt_p50_us`/`rtt_p99_us` (one hop, as `swarm launch` runs by default): this process opens the world's
own router session, exactly as `swarm world serve --listen` does (role `world`, the run's credentials and
access control), and publishes an 84x84x3 observation to a responder process (`swarm bench-pong`) that
connects to it over loopback TCP as `uav0` and answers each with an action; times are from the put to the
action's arrival. `rtt_two_hop_*`: the same with a separate `swarm router` process between the two, the
world a client of it (`swarm launch --router`).

`lockstep_ratio`: steps/s of the world server + one fly-mode agent process per UAV over Zenoh (one hop), divided by
steps/s of the same scenario and the same policies stepped in one process: the median over repeats of each repeat's
paired ratio, with its spread (`lockstep_ratio_min`, `_max`) and every repeat's (`lockstep_ratios`);
`lockstep_two_hop_ratio` the same with the separate router. The arms of a repeat (in process, one hop, one hop in
strict lockstep, two hops) run in that order in even repeats and the reverse in odd ones. `cpu_busy` is the busy
fraction of each core (from /proc/stat, every process on the machine) over each arm's timed window, per repeat;
`cpu_busy_median` its median per arm. The policies are untrained networks unless ``--policies DIR`` names a policy
folder. The weights decide how many UAVs fly each step (a UAV that crashed or arrived waits for the episode's end),
and so how many frames a step renders and how many of them can be rendered and decided at once:
`uavs_flying_per_step` is their mean (in s1 over the default 600 steps: 2.08 for untrained networks, whose UAVs
crash one after the other in a 1,000-step episode, and 2.63 for the shipped policies, whose episodes end as they
arrive).

Early release (`world.release`, on by default): in every repeat the one-hop session also runs in strict lockstep
(``--no-early-release``). `lockstep_strict_ratio` is that arm's lockstep ratio, `early_release_gain` the median
of the repeats' paired ratios (early release over strict, steps/s, with its min and max), and
`early_fraction` the share of the world's frames that went out before their step was complete (from its summary
line), beside `lockstep_ratio`; `action_wait_ms_per_step` and `strict_action_wait_ms_per_step` the time a step the
world was blocked waiting for actions in each arm (medians).

With `--tls`: the cost of mutual TLS on every link instead. Each repeat runs the same fly session (one hop, the
world the router) over plain TCP and over TLS with client certificates (`swarm launch --tls`), which one goes
first alternating between repeats; `tls_steps_per_s` and `plain_steps_per_s` are the medians, `tls_ratio` the
median of the repeats' paired ratios (TLS over plain; goal >= 0.9), `tls_ratios` each repeat's, `tls_ratio_min`
and `_max` their spread, `cpu_busy` each session's cores as above. The round trip of a frame is measured over both
links too (`rtt_tls_p50_us` against `rtt_p50_us`). Fewer than 5 repeats give a smoke figure (a note says so).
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

from bench.cpu import (
    MIN_REPEATS,
    CpuMeter,
    WindowMeter,
    arm_figures,
    arm_order,
    format_busy,
    median_busy,
    paired,
    ratio_figures,
    repeats_note,
)

RUN = "bench-rtt"
FRAME_SHAPE = (84, 84, 3)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario for the lockstep ratio (default: s1)")
    parser.add_argument("--steps", type=int, default=600, help="world steps per lockstep measurement")
    parser.add_argument("--repeats", type=int, default=MIN_REPEATS,
                        help=f"lockstep measurements, arms alternated; the median is reported (default {MIN_REPEATS})")
    parser.add_argument("--pings", type=int, default=2000, help="round trips for each RTT figure")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-two-hop", action="store_true", help="measure the one-hop figures only")
    parser.add_argument("--render-workers", type=int, default=None, metavar="N",
                        help="the world's render workers (default: as swarm launch starts it)")
    parser.add_argument("--no-strict-arm", action="store_true",
                        help="skip the strict-lockstep arm (the one-hop session without early release)")
    parser.add_argument("--tls", action="store_true",
                        help="measure mutual TLS against plain TCP instead (paired repeats, alternating order)")
    parser.add_argument("--policies", type=Path, default=None, metavar="DIR",
                        help="fly these policies in the lockstep (and --tls) sessions, a policy folder such as "
                             "agents/policies/s1 for --scenario's UAVs, instead of untrained networks")


def run(args: argparse.Namespace) -> dict:
    if args.tls:
        return _tls_run(args)
    if args.repeats < 1:
        raise ValueError(f"--repeats {args.repeats} is out of range: at least 1")
    if note := repeats_note(args.repeats):
        print(note, file=sys.stderr, flush=True)
    policies = _given_policies(args.policies, args.scenario)
    hops = ("one", "two") if not args.no_two_hop else ("one",)
    lockstep = ("one", "strict") if not args.no_strict_arm else ("one",)
    arms = ("single", *lockstep, *hops[1:])
    with tempfile.TemporaryDirectory(prefix="swarm-bench-transport-") as tmp:
        root = Path(tmp)
        rtts = {hop: sorted(_round_trips(root / f"rtt-{hop}", args.pings, hop)) for hop in hops}
        policies = _policies(root / "policies", args.scenario, args.seed) if policies is None else policies
        rates: dict[str, list[float]] = {arm: [] for arm in arms}
        flying: list[float] = []
        busy: dict[str, list[list[float] | None]] = {arm: [] for arm in arms}
        early: list[float] = []
        waits: dict[str, list[float]] = {arm: [] for arm in lockstep}
        for repeat in range(args.repeats):
            order = arm_order(arms, repeat)
            for arm in order:
                if arm == "single":
                    rate, cores, live = _in_process(args.scenario, policies, args.steps, args.seed)
                    flying.append(live)
                else:
                    rate, cores, fraction, wait_ms = _lockstep_run(
                        root / f"launch{repeat}-{arm}", args.scenario, policies, args.steps, args.seed,
                        separate_router=arm == "two", workers=args.render_workers, early_release=arm != "strict",
                    )
                    if arm in waits and wait_ms is not None:
                        waits[arm].append(wait_ms)
                    if arm == "one" and fraction is not None:
                        early.append(fraction)
                rates[arm].append(rate)
                busy[arm].append(cores)
            said = f", {flying[-1]:.2f} UAVs flying a step"
            said += f", early fraction {early[-1]:.3f}" if early else ""
            said += "".join(f", {arm} waits {values[-1]:.2f} ms a step" for arm, values in waits.items() if values)
            print(f"repeat {repeat} ({'-'.join(order)}): "
                  + ", ".join(f"{arm} {rates[arm][-1]:.1f} steps/s ({format_busy(busy[arm][-1])})" for arm in arms)
                  + "; ratios " + ", ".join(f"{arm} {rates[arm][-1] / rates['single'][-1]:.3f}" for arm in arms[1:])
                  + said, file=sys.stderr, flush=True)
    ratios = {arm: paired(rates[arm], rates["single"]) for arm in arms[1:]}
    names = {"one": "one hop", "strict": "one hop, strict lockstep", "two": "two hops"}
    for arm in arms[1:]:
        print(f"lockstep ratio, {names[arm]}: median {ratios[arm]['median']} (min {ratios[arm]['min']}, max "
              f"{ratios[arm]['max']}, {args.repeats} repeats); {format_busy(median_busy(busy[arm]))}",
              file=sys.stderr, flush=True)
    figures = {
        "rtt_p50_us": _percentile_us(rtts["one"], 0.5),
        "rtt_p99_us": _percentile_us(rtts["one"], 0.99),
        "rtt_samples": len(rtts["one"]),
        "lockstep_steps_per_s": round(statistics.median(rates["one"]), 1),
        "in_process_steps_per_s": round(statistics.median(rates["single"]), 1),
        **ratio_figures("lockstep", ratios["one"]),
        "uavs_flying_per_step": round(statistics.median(flying), 3),
        "policies": str(args.policies) if args.policies is not None else "untrained",
        "early_fraction": round(statistics.median(early), 3) if early else None,
        "early_fractions": [round(f, 3) for f in early],
        "action_wait_ms_per_step": round(statistics.median(waits["one"]), 3) if waits["one"] else None,
        **arm_figures(rates, busy, arms, args.repeats),
        "repeats": args.repeats,
        "steps": args.steps,
        "scenario": args.scenario,
        "render_workers": args.render_workers,
        "goal_rtt_p50_us": 200,
        "goal_lockstep_ratio": 1.2,
    }
    if "strict" in rates:
        gain = paired(rates["one"], rates["strict"])
        figures |= {
            "lockstep_strict_steps_per_s": round(statistics.median(rates["strict"]), 1),
            **ratio_figures("lockstep_strict", ratios["strict"]),
            "early_release_gain": gain["median"],
            "early_release_gain_min": gain["min"],
            "early_release_gain_max": gain["max"],
            "early_release_gains": gain["ratios"],
            "strict_action_wait_ms_per_step": (round(statistics.median(waits["strict"]), 3) if waits["strict"]
                                               else None),
        }
    if "two" in rtts:
        figures |= {
            "rtt_two_hop_p50_us": _percentile_us(rtts["two"], 0.5),
            "rtt_two_hop_p99_us": _percentile_us(rtts["two"], 0.99),
            "lockstep_two_hop_steps_per_s": round(statistics.median(rates["two"]), 1),
            **ratio_figures("lockstep_two_hop", ratios["two"]),
        }
    return figures


def _tls_run(args: argparse.Namespace) -> dict:
    """Steps/s and round trips over mutual TLS against plain TCP, in the same run, repeats paired."""
    if args.repeats < 1:
        raise ValueError(f"--repeats {args.repeats} is out of range: at least 1")
    if note := repeats_note(args.repeats):
        print(note, file=sys.stderr, flush=True)
    given = _given_policies(args.policies, args.scenario)
    links = ("plain", "tls")
    with tempfile.TemporaryDirectory(prefix="swarm-bench-tls-") as tmp:
        root = Path(tmp)
        rtts = {link: sorted(_round_trips(root / f"rtt-{link}", args.pings, "one", tls=link == "tls"))
                for link in links} if args.pings > 0 else {}
        policies = given or _policies(root / "policies", args.scenario, args.seed)
        rates: dict[str, list[float]] = {link: [] for link in links}
        busy: dict[str, list[list[float] | None]] = {link: [] for link in links}
        for repeat in range(args.repeats):
            for link in arm_order(links, repeat):
                rate, cores = _over_zenoh(root / f"launch{repeat}-{link}", args.scenario, policies, args.steps,
                                          args.seed, separate_router=False, workers=args.render_workers,
                                          tls=link == "tls")
                rates[link].append(rate)
                busy[link].append(cores)
            print(f"repeat {repeat}: plain {rates['plain'][-1]:.1f} steps/s ({format_busy(busy['plain'][-1])}), "
                  f"tls {rates['tls'][-1]:.1f} steps/s ({format_busy(busy['tls'][-1])}), "
                  f"ratio {rates['tls'][-1] / rates['plain'][-1]:.3f}", file=sys.stderr, flush=True)
    ratios = paired(rates["tls"], rates["plain"])
    print(f"tls/plain: median {ratios['median']} (min {ratios['min']}, max {ratios['max']}, {args.repeats} repeats); "
          f"tls {format_busy(median_busy(busy['tls']))}", file=sys.stderr, flush=True)
    figures = {
        "tls_steps_per_s": round(statistics.median(rates["tls"]), 1),
        "plain_steps_per_s": round(statistics.median(rates["plain"]), 1),
        **ratio_figures("tls", ratios),
        "tls_rates": [round(r, 1) for r in rates["tls"]],
        "plain_rates": [round(r, 1) for r in rates["plain"]],
        "cpu_busy": busy,
        "cpu_busy_median": {link: median_busy(busy[link]) for link in links},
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


def _given_policies(folder: Path | None, scenario: str) -> Path | None:
    """``--policies``: a policy folder with one policy file per UAV of ``scenario``, or a one-line error."""
    if folder is None:
        return None
    from world import load_scenario

    n = load_scenario(scenario).n_uavs
    missing = [f"uav{i}.pt" for i in range(n) if not (folder / f"uav{i}.pt").is_file()]
    if not folder.is_dir() or missing:
        raise ValueError(f"--policies {folder} is not a policy folder for {scenario}'s {n} UAVs: it lacks "
                         f"{', '.join(missing) if folder.is_dir() else 'everything (no such folder)'}")
    return folder


def _in_process(scenario: str, policies: Path, steps: int, seed: int) -> tuple[float, list[float] | None, float]:
    """Steps/s of the scenario with the policies in this process, the cores' busy fractions meanwhile, and the
    mean number of UAVs that flew a step (a distributed run of the same policies and seed flies the same
    episodes: the in-process and distributed runs are bit-identical)."""
    from agents.agent import load_greedy_policy
    from training.runtime import configure_torch
    from world import episode_seed, make_env

    configure_torch(1)
    env = make_env(scenario)
    acts = [load_greedy_policy(policies / f"uav{i}.pt") for i in range(env.config.n_uavs)]
    try:
        episode = 0
        observations, _ = env.reset(seed=episode_seed(seed, episode))
        meter = CpuMeter()
        meter.start()
        start = time.perf_counter()
        flown = 0
        for _ in range(steps):
            flown += len(env.agents)
            actions = {a: acts[int(a.split("_")[1])](observations[a]) for a in env.agents}
            observations, *_ = env.step(actions)
            if not env.agents:
                episode += 1
                observations, _ = env.reset(seed=episode_seed(seed, episode))
        rate = steps / (time.perf_counter() - start)
        return rate, meter.stop(), flown / steps
    finally:
        env.close()


def _over_zenoh(folder: Path, scenario: str, policies: Path, steps: int, seed: int, separate_router: bool,
                workers: int | None = None, tls: bool = False) -> tuple[float, list[float] | None]:
    """Steps/s of a fly session (from the world's own summary), and the cores' busy fractions while it stepped
    (between the first and the last of its status messages that report steps)."""
    rate, cores, _, _ = _lockstep_run(folder, scenario, policies, steps, seed, separate_router, workers, tls)
    return rate, cores


def _lockstep_run(
    folder: Path, scenario: str, policies: Path, steps: int, seed: int, separate_router: bool,
    workers: int | None = None, tls: bool = False, early_release: bool = True,
) -> tuple[float, list[float] | None, float | None, float | None]:
    """Steps/s of a fly session, the cores' busy fractions while it stepped, the share of its frames the world
    released early and the milliseconds a step it was blocked waiting for actions (None: it did not say)."""
    from bench.session import follow
    from swarm.launcher import LaunchConfig, Launcher
    from world import load_scenario

    extra = {} if workers is None else {"render_workers": workers}
    cfg = LaunchConfig(scenario=scenario, agents=load_scenario(scenario).n_uavs, mode="fly", steps=steps, seed=seed,
                       run="bench-lockstep", out=folder, policy_dir=policies, restart_agents=False,
                       router=separate_router, tls=tls, early_release=early_release, **extra)
    meter = WindowMeter()
    follow(Launcher(cfg, say=lambda line: None, progress=False), folder, meter)
    text = (folder / "logs" / "world.log").read_text()
    found = re.findall(r"world: (\d+) steps, .* ([\d.]+) s$", text, flags=re.MULTILINE)
    if not found:
        raise RuntimeError(f"the world printed no summary: see {folder / 'logs' / 'world.log'}")
    total, elapsed = found[-1]
    frames = re.findall(r"world: .* (\d+) of (\d+) frames early, ", text, flags=re.MULTILINE)
    fraction = int(frames[-1][0]) / int(frames[-1][1]) if frames and int(frames[-1][1]) else None
    waits = re.findall(r"world: .* ([\d.]+) ms a step waiting for actions, ", text, flags=re.MULTILINE)
    return int(total) / float(elapsed), meter.cores, fraction, float(waits[-1]) if waits else None
