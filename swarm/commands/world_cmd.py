"""`swarm world list | show | serve`: the scenarios, pictures of a world, and the world server (the run's router)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from swarm.commands.tls_options import add_tls_argument, client_endpoints, listen_endpoints


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "world",
        help="the city world: list scenarios, draw a scenario's map and cameras",
        description="The PyBullet city world shared by every process.",
    )
    verbs = parser.add_subparsers(dest="world_verb", metavar="VERB", required=True)

    listing = verbs.add_parser(
        "list",
        help="list the scenarios, or the cities of one scenario's pool",
        description=(
            "List the shipped scenarios. With --scenario, list the cities that scenario flies instead: for a pool "
            "(city_seeds) its first --cities seeds, each with its size, buildings, target zone and where it comes "
            "from (for real districts: the map file, the split and the window's corner in the map's metres)."
        ),
    )
    listing.add_argument("--scenario", default=None, help="list this scenario's cities (name or .toml path)")
    listing.add_argument("--cities", type=int, default=10, help="with --scenario: how many of its pool (default 10)")
    listing.add_argument("--osm", default=None, metavar="FILE",
                         help="with --scenario: the districts of this .osm.pbf file instead of the scenario's")
    listing.set_defaults(handler=_list)

    show = verbs.add_parser(
        "show",
        help="write a top-down map and each UAV's first-person view at the start (PNG)",
        description=(
            "Write a top-down map of the scenario's city (buildings shaded by height, the target zone, the "
            "start positions, the ceiling) and each UAV's first-person camera frame at the start, as PNG files."
        ),
    )
    show.add_argument("--scenario", default="s1", help="scenario name or .toml path (default: s1)")
    show.add_argument("--out", type=Path, default=Path("out/world"), help="folder for the PNG files")
    show.add_argument("--seed", type=int, default=0, help="episode seed: start jitter and target phase")
    show.add_argument("--renderer", choices=("tiny", "egl"), default="tiny", help="camera renderer")
    show.add_argument("--city-seed", type=int, default=None, metavar="N",
                      help="draw city N (a plan or a real district, by its seed) instead of the scenario's own")
    show.add_argument("--osm", default=None, metavar="FILE",
                      help="a real district of this .osm.pbf file (a scenario with layout 'osm'; default: its own)")
    show.set_defaults(handler=_show)

    serve = verbs.add_parser(
        "serve",
        help="run the world server: publish each UAV's camera on its own key, step on the agents' actions",
        description=(
            "Run the world server as role 'world'. Lockstep (default): publish step t to every live UAV, each "
            "frame as soon as its camera is rendered, and wait for each present agent's action for step t (up "
            "to --lockstep-timeout-s; a UAV without one hovers). Real time: --rate HZ steps at a fixed rate "
            "with the latest actions. "
            "Where it meets the agents: with --listen ENDPOINT the world runs the run's Zenoh router itself "
            "(one hop: each frame goes straight from this process to its agent's), with the same per-role "
            "user/password authentication and access control as `swarm router`: it writes the missing "
            "credentials of every role into --creds-dir, prints 'ready: world router ...' once it accepts "
            "connections, and the agents, recorder, viewer and gateways connect to ENDPOINT as clients; when "
            "the run is over it keeps serving them --linger-s more (or until stopped again). With --connect "
            "ENDPOINT (the default, tcp/127.0.0.1:7447) it is a client of a separate `swarm router` (two "
            "hops), e.g. when the router must run on another host."
        ),
    )
    serve.add_argument("--run", default="default", help="run name (second chunk of every key)")
    serve.add_argument("--scenario", default="s1", help="scenario name or .toml path")
    serve.add_argument("--seed", type=int, default=0, help="run seed: episode k is reset with episode_seed(seed, k)")
    serve.add_argument("--steps", type=int, default=None, help="stop after this many world steps")
    serve.add_argument("--episodes", type=int, default=None, help="stop after this many episodes")
    serve.add_argument("--lockstep-timeout-s", type=float, default=5.0, help="longest wait for an action")
    serve.add_argument("--rate", type=float, default=None, metavar="HZ", help="real time at HZ instead of lockstep")
    serve.add_argument("--wait-agents-s", type=float, default=30.0, help="longest wait at start for the agents")
    serve.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="be the run's router, listening there (repeatable; tcp/0.0.0.0:7447 for other hosts): one hop",
    )
    serve.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="join a separate swarm router there instead (repeatable), default tcp/127.0.0.1:7447: two hops",
    )
    serve.add_argument("--gateways", action="store_true",
                       help="with --listen: admit a gateway<i> role for every UAV (hardware in the loop)")
    serve.add_argument("--central", action="store_true",
                       help="with --listen: admit the central role (shared-policy baseline)")
    serve.add_argument("--render-workers", type=int, default=0, metavar="N",
                       help="processes that hold an exact replica of the world and render some of each step's "
                       "cameras while the world renders the others (default 0: the world renders them all)")
    serve.add_argument("--early-release", action=argparse.BooleanOptionalAction, default=True,
                       help="lockstep: publish a UAV's next frame as soon as its own action is in, wherever no "
                       "other UAV can reach its camera's view or its contact distance within the step; the frames, "
                       "rewards and outcomes are those of --no-early-release (strict lockstep: every frame waits "
                       "for the whole step), byte for byte; with --render-workers, UAV i's early frame is drawn by "
                       "renderer i mod (workers + 1), 0 the world itself. Default on; not with --rate")
    serve.add_argument("--linger-s", type=float, default=2.0,
                       help="with --listen: seconds the router keeps serving after the run (default 2)")
    serve.add_argument("--creds-dir", type=Path, required=True, help="folder of the run's credentials")
    serve.add_argument("--trace", type=Path, default=None, help="write every step's actions and rewards (JSON lines)")
    serve.add_argument("--state", type=Path, default=None, metavar="FILE",
                       help="keep the world's checkpoint there (JSON lines: the current episode's start and every "
                       "step's actions since, and the action behind each early frame of a step not yet whole), for a "
                       "restart with --resume")
    serve.add_argument("--resume", choices=("step", "episode"), default=None,
                       help="come back from --state after a world died: 'step' replays its episode to the step it "
                       "died at and sends that step's frames again (training), 'episode' starts the next episode "
                       "(fly); the counters go on and a world_restart event says so")
    serve.add_argument("--pose-source", choices=("world", "telemetry"), default="world",
                       help="telemetry: each UAV is where its MAVLink gateway reports it (HITL; needs --rate)")
    add_tls_argument(serve)
    serve.set_defaults(handler=_serve)


def _overrides(args: argparse.Namespace) -> dict:
    out: dict = {}
    if getattr(args, "city_seed", None) is not None:
        out.update(city_seed=args.city_seed, city_seeds="")
    if getattr(args, "osm", None):
        out["osm_file"] = args.osm
    return out


def _list(args: argparse.Namespace) -> int:
    from world import list_scenarios, load_scenario

    if args.scenario is not None:
        return _list_cities(args)
    names = list_scenarios()
    width = max(len(name) for name in names)
    for name in names:
        cfg = load_scenario(name)
        sx, sy = cfg.city_size_m
        print(f"{name:<{width}} {cfg.n_uavs} UAV(s)  {sx:g} m x {sy:g} m  {cfg.max_steps} steps  {cfg.description}")
    return 0


def _list_cities(args: argparse.Namespace) -> int:
    from world import generate_city, load_scenario
    from world.pools import parse_city_seeds

    config = load_scenario(args.scenario, **_overrides(args))
    if args.cities < 1:
        raise ValueError(f"--cities {args.cities} is out of range: at least 1")
    seeds = [config.city_seed]
    if config.city_seeds:
        pool = parse_city_seeds(config.city_seeds)
        seeds = [seed for lo, hi in pool.ranges for seed in range(lo, min(hi, lo + args.cities - 1) + 1)]
        seeds = seeds[: args.cities]
    for seed in seeds:
        city = generate_city(config.replace(city_seed=seed, city_seeds=""))
        sx, sy = city.size_m
        zone = ", ".join(f"{v:g}" for v in city.target_zone)
        tall = sum(k == "tall" for k in city.kinds)
        print(f"city {seed:<7} {sx:g} m x {sy:g} m  {city.n_buildings} buildings ({tall} not to be overflown)  "
              f"target zone [{zone}]  {city.source or config.layout}", flush=True)
    return 0


def _show(args: argparse.Namespace) -> int:
    from world import make_env
    from world.show import show

    env = make_env(args.scenario, renderer=args.renderer, **_overrides(args))
    try:
        paths = show(env, args.out, seed=args.seed)
    finally:
        env.close()
    for path in paths:
        print(path)
    return 0


def _serve(args: argparse.Namespace) -> int:
    from swarm.fabric import DEFAULT_ENDPOINT
    from swarm.processes import install_stop_handlers
    from world.server import ServerConfig, WorldServer

    if args.listen and args.connect:
        raise ValueError("--listen and --connect exclude each other: the world is the router, or a client of one")
    if (args.gateways or args.central) and not args.listen:
        raise ValueError("--gateways and --central are roles of the world's own router: they need --listen")
    if args.listen:
        listen, connect = listen_endpoints(args.listen, args.tls, DEFAULT_ENDPOINT), (DEFAULT_ENDPOINT,)
    else:
        listen = ()
        connect = client_endpoints(args.connect, args.tls, DEFAULT_ENDPOINT, creds_dir=args.creds_dir,
                                   role="world", run=args.run)

    cfg = ServerConfig(
        run=args.run,
        scenario=args.scenario,
        seed=args.seed,
        steps=args.steps,
        episodes=args.episodes,
        lockstep_timeout_s=args.lockstep_timeout_s,
        rate_hz=args.rate,
        wait_agents_s=args.wait_agents_s,
        connect=connect,
        listen=listen,
        gateways=args.gateways,
        central=args.central,
        linger_s=args.linger_s,
        creds_dir=args.creds_dir,
        trace=args.trace,
        pose_source=args.pose_source,
        render_workers=args.render_workers,
        state=args.state,
        resume=args.resume,
        early_release=args.early_release,
    )
    server = WorldServer(cfg, announce=lambda line: print(line, flush=True))
    install_stop_handlers(server.stop)
    # Printed as soon as the run is over: a router world may serve its clients a while longer.
    try:
        server.run(finished=lambda stats: print(
            f"world: {stats.total_steps} steps, {stats.episodes_done} episodes, {stats.successes} successes, "
            f"{stats.missed_actions} missed actions, {stats.dropped} dropped messages, "
            f"{stats.early_frames} of {stats.early_frames + stats.lockstep_frames} frames early, "
            f"{1e3 * stats.action_wait_s / max(stats.total_steps, 1):.2f} ms a step waiting for actions, "
            f"{stats.elapsed_s:.3f} s",
            flush=True,
        ))
    except FileNotFoundError:
        raise
    except OSError as exc:  # e.g. its router's endpoint is taken
        print(f"swarm world serve: error: {exc}", file=sys.stderr)
        return 1
    return 0
