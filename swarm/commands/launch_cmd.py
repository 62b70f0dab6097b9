"""`swarm launch`: the world (the run's router), N agents and the others as separate processes, supervised and
stopped cleanly."""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm.commands.tls_options import add_tls_argument

# Episodes a fly session runs when neither --steps nor --episodes is given.
FLY_EPISODES = 20
# Where the run folders of launches without --out go (runs/latest points at the newest).
RUNS = Path("runs")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "launch",
        help="start the world (the run's router), N agents and the others as processes; supervise; stop them",
        description=(
            "Start the world server, which runs the run's Zenoh router itself (per-role user/password "
            "authentication and access control, as `swarm router`), and one agent process per UAV (or one central "
            "agent with --policy sp), each as its own OS process; the agents, the recorder, the viewer and the "
            "gateways connect to the world as clients with their own credentials, so every frame and action "
            "crosses one hop and each role still reaches only its own keys. With --router a separate `swarm "
            "router` process runs instead and the world is one more client of it (two hops, as when the router "
            "must live on another host). Shows one progress line fed by "
            "the world's status, restarts an agent that dies from its last checkpoint and a world that dies from "
            "its own (--world-restarts), and stops every process "
            "it started at the end of the run or on Ctrl-C. Each launch writes to a new folder, "
            "runs/RUN-YYYYmmdd-HHMMSS (UTC), with runs/latest pointing at it, unless --out names one; an --out "
            "that already holds files is refused unless --overwrite. Every argument is checked before any "
            "process starts. Logs go to OUT/logs/. With --mode fly and no "
            "--policy-dir it flies the C51-Duel-IP policies shipped for the scenario (s1, s2), for 20 episodes "
            "unless --steps or --episodes say otherwise, records the session to OUT/session.mcap and, at the "
            "end, draws the last episode's paths to OUT/paths.png and prints them."
        ),
    )
    parser.add_argument("--scenario", default="s1", help="scenario name or .toml path (default: s1)")
    parser.add_argument("--agents", type=int, default=3, help="number of UAVs / agent processes (default: 3)")
    parser.add_argument("--algo", default="c51-duel", choices=("c51-duel", "duel", "dqn"))
    parser.add_argument(
        "--policy",
        default="ip",
        choices=("ip", "sp"),
        help="ip: one agent per UAV; sp: one central agent (shared-policy baseline)",
    )
    parser.add_argument("--mode", default="train", choices=("train", "fly"))
    parser.add_argument("--preset", default="cpu", choices=("cpu", "paper"), help="learner preset")
    parser.add_argument("--steps", type=int, default=None, help="world steps (train default: the preset's)")
    parser.add_argument("--episodes", type=int, default=None, help="stop after this many episodes")
    parser.add_argument("--update-lag", type=int, default=None, metavar="K",
                        help="train mode: pipelined learners, each updating on its own thread while the world "
                        "steps, an update's weights acting K steps later (deterministic); default 0: inline")
    parser.add_argument("--update-priority", choices=("normal", "low", "idle"), default=None,
                        help="train mode: pipelined learners' update threads: normal (default), low (nice +10) or "
                        "idle (SCHED_IDLE); the run is the same at any priority")
    parser.add_argument("--update-stagger", action="store_true",
                        help="train mode: learner i updates at the steps t where t + i is a multiple of "
                        "train_every (changes the run, as swarm train --update-stagger does)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run", default="swarm", help="run name: key prefix")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder (default: a new runs/RUN-YYYYmmdd-HHMMSS, and runs/latest pointing at it)")
    parser.add_argument("--overwrite", action="store_true",
                        help="use --out (and --record) even if they already hold a session's files")
    parser.add_argument("--policy-dir", type=Path, default=None,
                        help="fly mode: folder with uav<i>.pt (default: the policies shipped for the scenario)")
    parser.add_argument("--port", type=int, default=None, help="router port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--listen", default=None,
                        help="router endpoint for other hosts, e.g. tcp/0.0.0.0:7447 (tls/0.0.0.0:7447 with --tls)")
    add_tls_argument(parser)
    parser.add_argument("--router", action="store_true",
                        help="run a separate swarm router process that the world joins as a client (two hops); "
                        "default: the world process is the router (one hop), with the same access control")
    parser.add_argument("--render-workers", type=int, default=0, metavar="N",
                        help="processes of the world that render some cameras of each step while it renders the "
                        "others (exact replicas of its world), for hosts with cores to spare; default 0")
    parser.add_argument("--early-release", action=argparse.BooleanOptionalAction, default=True,
                        help="lockstep: the world publishes a UAV's next frame as soon as its own action is in, "
                        "wherever no other UAV can reach its camera's view or contact distance within the step "
                        "(the same frames and outcomes as --no-early-release, strict lockstep); default on (a training "
                        "world restarted from its checkpoint takes the actions of its early frames from it)")
    parser.add_argument("--lockstep-timeout-s", type=float, default=5.0)
    parser.add_argument("--rate", type=float, default=None, metavar="HZ", help="real-time world at HZ")
    parser.add_argument("--checkpoint-every", type=int, default=5000, help="agent checkpoints, in transitions")
    parser.add_argument("--world-restarts", type=int, default=3, metavar="N",
                        help="restart a world that dies up to N times (default 3; 0: the session ends with it): "
                        "train mode resumes at the step it died at, fly mode at the next episode")
    parser.add_argument("--record", type=Path, default=None, metavar="FILE.mcap",
                        help="record the whole session to an MCAP file (a recorder process, read-only role); "
                        "fly mode records to OUT/session.mcap unless --no-record")
    parser.add_argument("--no-record", action="store_true", help="fly mode: no session recording")
    parser.add_argument("--view", nargs="?", const="127.0.0.1:8765", default=None, metavar="HOST:PORT",
                        help="serve the session live to Foxglove (swarm view) at HOST:PORT, default 127.0.0.1:8765")
    parser.add_argument("--hitl", action="store_true",
                        help="hardware in the loop: a MAVLink gateway per UAV flies its actions with PX4; the world "
                        "runs in real time (--rate, default 1 Hz) and renders where each autopilot flew")
    parser.add_argument("--emulate", action="store_true", help="HITL against a PX4 emulator per UAV")
    parser.add_argument("--mavlink", action="append", default=[], metavar="uav_I=URL",
                        help="HITL: UAV I's autopilot, e.g. uav_0=/dev/ttyACM0 or uav_0=udpin:0.0.0.0:14540")
    parser.add_argument("--target-sysid", action="append", default=[], metavar="uav_I=N",
                        help="HITL: system id (MAV_SYS_ID) of UAV I's autopilot, default 1; PX4 SITL instance i "
                        "has i+1")
    parser.set_defaults(handler=_launch)


def _launch(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from swarm.launcher import LaunchConfig, Launcher, coverage_line, hitl_line, new_run_folder
    from swarm.processes import install_stop_handlers

    mavlink = {}
    for item in args.mavlink:
        name, sep, url = item.partition("=")
        if not sep or not name.startswith("uav_") or not name[4:].isdecimal() or not url:
            raise ValueError(f"--mavlink {item!r} is not of the form uav_I=URL")
        mavlink[int(name[4:])] = url
    target_sysid = {}
    for item in args.target_sysid:
        name, sep, value = item.partition("=")
        if not sep or not name.startswith("uav_") or not name[4:].isdecimal() or not value.isdecimal():
            raise ValueError(f"--target-sysid {item!r} is not of the form uav_I=N")
        target_sysid[int(name[4:])] = int(value)
    rate = args.rate if args.rate is not None else (1.0 if args.hitl else None)
    if args.episodes is not None:
        episodes = args.episodes
    elif args.hitl:
        episodes = 1
    elif args.mode == "fly" and args.steps is None:
        episodes = FLY_EPISODES
    else:
        episodes = None
    if args.record is not None and args.no_record:
        raise ValueError("--record and --no-record contradict each other: give one")
    if args.view is not None:
        from swarm.view.live import check_free

        try:
            check_free(args.view)
        except OSError as exc:
            raise ValueError(f"--view {args.view}: {exc}") from None
    latest = None
    if args.out is not None:
        out = args.out
    else:
        out, latest = new_run_folder(RUNS, args.run), RUNS / "latest"
    record = args.record
    if record is None and args.mode == "fly" and not args.no_record:
        record = out / "session.mcap"
    cfg = LaunchConfig(
        scenario=args.scenario,
        agents=args.agents,
        algo=args.algo,
        policy=args.policy,
        mode=args.mode,
        preset=args.preset,
        steps=args.steps,
        episodes=episodes,
        seed=args.seed,
        run=args.run,
        out=out,
        policy_dir=args.policy_dir,
        port=args.port,
        listen=args.listen,
        tls=args.tls,
        router=args.router,
        render_workers=args.render_workers,
        early_release=args.early_release,
        lockstep_timeout_s=args.lockstep_timeout_s,
        rate_hz=rate,
        checkpoint_every=args.checkpoint_every,
        world_restarts=args.world_restarts,
        record=record,
        view=args.view,
        hitl=args.hitl,
        emulate=args.emulate,
        mavlink=mavlink,
        target_sysid=target_sysid,
        overwrite=args.overwrite,
        latest=latest,
        train_overrides={key: value for key, value in (("update_lag", args.update_lag),
                                                       ("update_priority", args.update_priority),
                                                       ("update_stagger", args.update_stagger or None))
                         if value is not None},
    )
    launcher = Launcher(cfg, say=tqdm.write)
    install_stop_handlers(launcher.stop)
    summary = launcher.run()
    print(
        f"launch: {summary['episodes']} episodes, {summary['successes']} successes, "
        f"{summary['restarts']} agent restarts, {summary['world_restarts']} world restarts, {summary['wall_s']} s; "
        f"logs in {cfg.out / 'logs'}"
    )
    if cfg.hitl:
        print(hitl_line(summary))
    if summary.get("recording") is not None:
        print(coverage_line(summary["recording"]))
    elif args.mode == "fly":
        print("no paths picture: --no-record (the paths are drawn from the session's recording)")
    if record is not None and record.exists():
        print(f"recording {record} (swarm inspect {record}; swarm replay {record} --video FILE.mp4)")
        if args.mode == "fly" and summary["episodes"]:
            _draw_paths(record, cfg.out / "paths.png")
    return 0


def _draw_paths(record: Path, png: Path) -> None:
    from swarm.recording.render import write_summary_png

    try:
        done = write_summary_png(record, png)
    except ValueError as exc:
        print(f"no paths picture: {exc}")
        return
    print(f"paths of episode {done['episode']} ({done['outcome']}) drawn in {done['png']}:")
    for line in done["paths"]:
        print(f"  {line}")
