"""`swarm train`, `swarm eval`, `swarm plot`: in-process training, greedy evaluation, learning curves."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from training.config import ALGOS, AUGMENTS, POLICIES, PRESETS

TEACHER_NAMES = ("route", "street", "corridor", "slide", "either", "sight", "look")
"""``training.teacher.TEACHERS``' names (kept here so that ``swarm --help`` does not import the world)."""
LAYERED = ("street", "corridor", "slide", "either", "sight", "look")
"""``training.teacher.LAYERED``: the teachers that fly a layer per UAV."""


def register(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser(
        "train",
        help="train learners in one process (world and every learner), with metrics and checkpoints",
        description=(
            "Train DQN, Dueling or C51-Dueling learners on a scenario: one learner per UAV (--policy ip) or one "
            "shared by all (--policy sp). Writes config.toml, metrics.csv and checkpoints into the run folder. "
            "With --resume, continues a run exactly where its last checkpoint left it (only --steps may change)."
        ),
    )
    train.add_argument("--algo", choices=ALGOS, help="learning algorithm (default c51-duel)")
    train.add_argument("--policy", choices=POLICIES, help="ip: a learner per UAV; sp: one shared (default ip)")
    train.add_argument("--scenario", help="world scenario (default s1)")
    train.add_argument("--steps", type=int, help="total environment steps to train for (default 100000)")
    train.add_argument("--out", type=Path, help="new run folder, e.g. runs/NAME")
    train.add_argument("--preset", choices=PRESETS, help="hyper-parameter preset (default cpu)")
    train.add_argument("--seed", type=int, help="run seed; learner i uses seed + i (default 0)")
    train.add_argument("--log-every", type=int, help="steps between metrics rows and checkpoints (default 5000)")
    train.add_argument("--config", type=Path, help="TOML file of config fields, applied over the preset")
    train.add_argument("--update-lag", type=int, metavar="K",
                       help="pipelined learners: each updates on its own thread while the world steps in a child "
                       "process, an update's weights acting K steps later than inline (deterministic); "
                       "default 0: updates inline, the paper's schedule")
    train.add_argument("--update-priority", choices=("normal", "low", "idle"),
                       help="pipelined learners' update threads: normal (default), low (nice +10) or idle "
                       "(SCHED_IDLE); the run is the same at any priority")
    train.add_argument("--update-stagger", action="store_const", const=True,
                       help="learner i updates at the steps t where t + i is a multiple of train_every (changes "
                       "the run; default: every learner at the same steps)")
    train.add_argument("--resume", type=Path, metavar="RUN", help="continue the run in this folder")
    train.add_argument("--last-move", action="store_true",
                       help="each network also takes its UAV's move of the previous step, as the replay keeps it "
                       "(the default where --init-from's networks take it)")
    tune = train.add_argument_group(
        "fine-tuning", "start from trained or distilled networks and learn on from the scenario's reward (the "
        "options after --init-from follow the starting network, kept frozen beside the learner)")
    tune.add_argument("--init-from", type=Path, metavar="SOURCE",
                      help="start every learner from SOURCE's networks: a run folder (its latest checkpoint, e.g. a "
                      "swarm distill run), a snapshot folder (RUN/snapshots/<step>) or a policy folder (swarm export "
                      "--all; FOLDER#K: member K of each UAV's ensemble); same algorithm, camera and number of "
                      "learners; the scenario defaults to the source's")
    tune.add_argument("--epsilon-start", type=float, metavar="P",
                      help="exploration at the first step, falling to 0.01 over 50,000 steps (default 1.0; a "
                      "fine-tune starts low, e.g. 0.1, or its first episodes are random)")
    tune.add_argument("--prior-weight", type=float, metavar="W",
                      help="DQfD's large-margin loss toward the starting network's greedy move on every replayed "
                      "frame, weight W beside the TD loss (default 0: plain TD)")
    tune.add_argument("--prior-margin", type=float, metavar="M", help="its margin, in Q's units (default 0.8)")
    tune.add_argument("--prior-decay-steps", type=int, metavar="N",
                      help="steps over which --prior-weight falls linearly to 0 (default 0: it stays)")
    tune.add_argument("--guide-steps", type=int, metavar="H",
                      help="jump-start RL: the starting network flies the first H steps of every episode, the "
                      "learner the rest (default 0)")
    tune.add_argument("--guide-decay-steps", type=int, metavar="N",
                      help="steps over which the guided span falls linearly from H to 0 (default 1)")
    tune.add_argument("--refit-steps", type=int, metavar="N",
                      help="for the first N steps, the TD target's next move is the starting network's, so the "
                      "values are first fitted to its returns (a distilled network's scores are logits, not "
                      "returns) (default 0)")
    train.add_argument("--snapshot-every", type=int, default=None, metavar="N",
                       help="keep the learners every N steps under RUN/snapshots/<step>/ (a multiple of "
                       "--log-every; default 0: only the latest checkpoint is kept; with --resume, the run's own)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(handler=_train)

    evaluate = subparsers.add_parser(
        "eval",
        help="fly greedy episodes with a run's or a policy folder's policies: success with its 95%% interval",
        description="Greedy evaluation of a run's latest checkpoint, of a policy folder (the shipped ones under "
        "agents/policies/<name>, or what `swarm export --all` wrote) or of a run's snapshot "
        "(RUN/snapshots/<step>): success rate (every UAV arrived) with its 95% Wilson interval, per condition and "
        "overall, outcomes, collisions by kind, mean path length, and what the greedy values looked like (mean Q, "
        "the chosen action's lead over the next one, C51 mass on the top atom of the support). World overrides "
        "try the policies where they never flew: other cities (--city-seeds), starts jittered further "
        "(--start-jitter), another scenario.",
        epilog="example: swarm eval agents/policies/generalist --scenario s1-wide --city-seeds 1000-1015 "
        "--city-seeds 0-999 --episodes 200   (training cities, then held-out ones, each a condition)",
    )
    evaluate.add_argument("run", type=Path, metavar="SOURCE", nargs="?", default=None,
                          help="run folder, policy folder or snapshot folder (or none, with --teacher)")
    evaluate.add_argument("--teacher", choices=TEACHER_NAMES, default=None,
                          help="fly the privileged teacher that swarm distill learns from instead of a SOURCE "
                          "(it sees the city map, its own pose and the target): what a distilled policy can "
                          "reach at best; needs --scenario")
    evaluate.add_argument("--close-in-deg", type=float, default=0.0, metavar="DEG",
                          help="with --teacher street: as swarm distill --close-in-deg (default 0)")
    evaluate.add_argument("--turn-margin-m", type=float, default=0.0, metavar="M",
                          help="with --teacher street: as swarm distill --turn-margin-m (default 0)")
    evaluate.add_argument("--layer-steps", type=int, default=0, metavar="K",
                          help=f"with a layered --teacher ({', '.join(LAYERED)}): as swarm distill --layer-steps "
                          "(default 0)")
    evaluate.add_argument("--give-way", type=float, default=0.0, metavar="M",
                          help="with --teacher: as swarm distill --give-way (default 0: never)")
    evaluate.add_argument("--flight-levels", type=int, default=None, metavar="K",
                          help="fly SOURCE's networks with this rule instead of the one their files carry: 0 with "
                               "none (every move as the network scores it), K >= 1 with UAV i climbing i*K vertical "
                               "steps at take-off and then flying level (default: as the files say); measures the "
                               "same policies with and without the rule")
    evaluate.add_argument("--label-with", choices=TEACHER_NAMES, default=None, metavar="TEACHER",
                          help="label every move of SOURCE's own flights with this teacher (as swarm distill "
                               "would, a layer per UAV as far apart as the policies' flight levels) and report how "
                               "often the policies agree with it, by the teacher's reason, and the reason at the "
                               "last move of every flight that failed; the flights are the same without it")
    evaluate.add_argument("--episodes", type=int, default=100, help="episodes to fly per condition (default 100)")
    evaluate.add_argument("--scenario", help="scenario to fly (default: the source's own)")
    evaluate.add_argument("--city-seeds", action="append", default=None, metavar="POOL",
                          help="fly cities drawn from POOL ('A-B', 'A,B,C' or 'fresh'), one draw per episode; "
                          "repeat for several conditions, each reported on its own (held-out cities: 0-999)")
    evaluate.add_argument("--start-jitter", type=float, default=None, metavar="M",
                          help="jitter of the fixed starts along x and y, in m (scenarios without a start region)")
    evaluate.add_argument("--max-steps", type=int, default=None, metavar="N",
                          help="time limit of an episode, in steps (default: the scenario's)")
    evaluate.add_argument("--seed", type=int, help="seed of the evaluation episodes (default: one apart from training)")
    evaluate.add_argument("--json", action="store_true", help="print one JSON object")
    evaluate.set_defaults(handler=_eval)

    plot = subparsers.add_parser(
        "plot",
        help="draw success rate and mean reward against steps, one line per run (PNG)",
        description="Learning curves from each run's metrics.csv, like the paper's Figures 5 to 8.",
    )
    plot.add_argument("runs", type=Path, nargs="+", help="run folders")
    plot.add_argument("--out", type=Path, required=True, help="PNG file to write")
    plot.add_argument("--label", action="append", default=None, metavar="TEXT",
                      help="legend text of each run, in order (once per run; default: the run folder's name)")
    plot.add_argument("--title", default=None, help="figure title")
    plot.set_defaults(handler=_plot)

    teach = subparsers.add_parser(
        "distill",
        help="teach one pixel policy per UAV from a privileged route planner (DAgger), into a run folder",
        description="Distil a privileged teacher (a route planner that sees the city map, its own UAV's pose and "
        "the target, and another UAV only where --give-way has it look at its own camera's view) into one "
        "C51-Duel network per UAV that sees only its camera. Each "
        "iteration flies episodes of the scenario, mixing the teacher's moves (probability beta**k) with the "
        "policies' own, labels every frame with the teacher's move, and trains each UAV's network on its own "
        "frames, or on every UAV's with --share-frames (cross-entropy on the Q-values, each frame randomly shifted: "
        "--augment). The folder is a run folder: "
        "swarm eval, swarm export, swarm generalization and swarm launch --mode fly take it; a snapshot is kept "
        "after each iteration.",
    )
    teach.add_argument("--scenario", default="s1-wide", help="scenario to fly (default s1-wide: 16 cities)")
    teach.add_argument("--city-seeds", default="", metavar="POOL",
                       help="fly this pool of cities instead of the scenario's ('A-B', 'A,B,C', 'fresh')")
    teach.add_argument("--out", type=Path, default=None, help="new run folder, e.g. runs/NAME")
    teach.add_argument("--resume", type=Path, default=None, metavar="RUN",
                       help="run a distillation folder on from its last iteration, exactly as if it had not "
                       "stopped (its settings are its own; --iterations sets the new total)")
    teach.add_argument("--iterations", type=int, default=None, help="DAgger iterations (default 10)")
    teach.add_argument("--episodes", type=int, default=16, help="episodes flown per iteration (default 16)")
    teach.add_argument("--updates", type=int, default=400, help="gradient steps per UAV per iteration (default 400)")
    teach.add_argument("--beta", type=float, default=0.5, help="teacher mixing: beta**k at iteration k (default 0.5)")
    teach.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    teach.add_argument("--max-steps", type=int, default=300, help="time limit of a collection episode (default 300)")
    teach.add_argument("--max-frames", type=int, default=60_000,
                       help="frames kept per UAV, the oldest dropped first; 21 KB each (default 60000)")
    teach.add_argument("--teacher", choices=TEACHER_NAMES, default="route",
                       help="route: every move that starts a shortest route; street: along the east-west streets, "
                       "then sideways to the target once the blocks are behind, moves a wide camera can tell; "
                       "corridor: east along rows that run clear to the target, north or south to the nearest "
                       "one, for cities of any plan and real districts; slide: the corridor teacher sliding north "
                       "(else south) along a clear column to the next corridor wherever it is off one, not only "
                       "in the take-off strip; either: the slide teacher's moves, labelled with both slides "
                       "where corridors lie north and south, and east where that keeps as close to one; "
                       "sight: the slide teacher, a street clear east for 40 m a corridor too; look: by what its "
                       "camera shows, east while 12 m ahead are clear, else north or south towards the nearer end "
                       "of what blocks the way (default route)")
    teach.add_argument("--close-in-deg", type=float, default=0.0, metavar="DEG",
                       help="street teacher: past the blocks, fly on east until the beacon is DEG off the nose, "
                       "then sideways to it (default 0: sideways at once, onto the beacon's line, where UAVs "
                       "meet most; 45 spreads them out)")
    teach.add_argument("--turn-margin-m", type=float, default=0.0, metavar="M",
                       help="street teacher: turn into a street only M inside its band, and sideways past the "
                       "blocks only M beyond them, so that a student turning a little early clears the corner "
                       "(0 .. 2, default 0)")
    teach.add_argument("--layer-steps", type=int, default=0, metavar="K",
                       help=f"a layered teacher ({', '.join(LAYERED)}): UAV i first climbs "
                       "i*K vertical steps and keeps within its own layer (K - 1 steps of slack above it), so that "
                       "the UAVs' paths never cross at one height and they cannot meet (0 .. 8, default 0: all at "
                       "the take-off altitude)")
    teach.add_argument("--flight-levels", type=int, default=0, metavar="K",
                       help="street, corridor or slide teacher: each UAV flies a level of its own, by a rule "
                       "around its network: UAV i climbs i*K vertical steps at take-off, then its network chooses "
                       "among the level moves only (as swarm eval, export and launch then fly it), so that no two "
                       "UAVs meet; each network is taught at its own level (0 .. 8, default 0: no levels)")
    teach.add_argument("--give-way", type=float, default=0.0, metavar="M",
                       help="the teacher hovers while another UAV is within M metres of its camera and in its view "
                       "(not behind a building): the UAV that sees the other one gives way, on what its own frame "
                       "shows; frames where it does are drawn more often in training (0 .. 30, default 0: never)")
    teach.add_argument("--encounters", type=float, default=0.0, metavar="P",
                       help="with --give-way: at each UAV decision, with chance P, also store a frame showing "
                       "another UAV at a random place ahead (up to 1.75 x the range), labelled with what the "
                       "teacher would do were it there: flights bring UAVs close only a few times in a thousand "
                       "frames (0 .. 1, default 0)")
    teach.add_argument("--noise", type=float, default=0.0, metavar="P",
                       help="where the teacher flies, with chance P a random slide (north or south) instead of its "
                       "move, the frame still labelled with the teacher's move: its flights then leave its routes "
                       "and show the way back, which a student needs before it flies itself (0 .. 1, default 0)")
    teach.add_argument("--share-frames", action="store_true",
                       help="each UAV's network learns from every UAV's stored frames, not only its own (three "
                       "times the frames with three UAVs); the networks stay one per UAV, each flying on its own "
                       "camera alone")
    teach.add_argument("--last-move", action="store_true",
                       help="each UAV's network also takes its UAV's move of the previous step (the move flown, none "
                       "at an episode's first step), stored with every frame: a frame alone cannot tell a slide held "
                       "along a block from the same slide about to be reversed; every flier of the policies then "
                       "gives it (swarm eval, export, launch and the onboard loader); a frame-only --init-from "
                       "starts it unchanged")
    teach.add_argument("--last-move-dropout", type=float, default=0.0, metavar="P",
                       help="with --last-move: give a training frame's last move as none with chance P, so that the "
                       "network reads the frame rather than go on as it went where the frame shows what to do "
                       "(0 .. 1, default 0)")
    teach.add_argument("--init-from", type=Path, default=None, metavar="SOURCE",
                       help="start each UAV's network from SOURCE instead of at random: a run's latest checkpoint "
                       "(a swarm distill or swarm train run of the same scenario's UAVs), a snapshot folder or a "
                       "policy folder (FOLDER#K: member K of each UAV's ensemble, e.g. "
                       "agents/policies/generalist#0), of the same camera: a fine-tuning run, e.g. with "
                       "--give-way; from a swarm distill run, its stored frames and labels come too (linked into "
                       "the new folder)")
    teach.add_argument("--augment", choices=AUGMENTS, default="shift",
                       help="shift of each training frame: shift (DrQ, both axes), vshift (up and down only: every "
                       "column keeps its bearing) or none (default shift)")
    teach.add_argument("--augment-pad", type=int, default=4, metavar="PIXELS",
                       help="largest shift, in pixels (default 4)")
    teach.set_defaults(handler=_distill)

    curve = subparsers.add_parser(
        "generalization",
        help="success on training cities and on held-out cities against steps, from a run's snapshots (PNG)",
        description="Evaluate each snapshot of each run (swarm train --snapshot-every) greedily on the run's own "
        "city pool and on the held-out cities (seeds 0-999, in no training pool), keep the results in "
        "RUN/generalization.csv (later calls evaluate only new snapshots), and draw them, as in the Procgen "
        "benchmark: solid lines the training cities, dashed lines the held-out ones.",
    )
    curve.add_argument("runs", type=Path, nargs="+", help="run folders with snapshots")
    curve.add_argument("--out", type=Path, help="PNG file to draw (default: evaluate only)")
    curve.add_argument("--episodes", type=int, default=20, help="episodes per snapshot and condition (default 20)")
    curve.add_argument("--max-steps", type=int, default=300,
                       help="time limit of an evaluation episode (default 300; s1 routes take 50-100 steps)")
    curve.add_argument("--no-eval", action="store_true", help="draw what the CSV files hold, evaluate nothing")
    curve.add_argument("--every", type=int, default=1, metavar="K",
                       help="evaluate every K-th snapshot (and the last) only (default 1: every one)")
    curve.add_argument("--label", action="append", default=None, metavar="TEXT", help="legend text of each run")
    curve.add_argument("--title", default=None, help="figure title")
    curve.set_defaults(handler=_generalization)

    seeds = subparsers.add_parser(
        "seeds",
        help="one recipe over seeds: each seed's mission success and their interquartile mean with its interval",
        description="Read the swarm eval --json results of one recipe run with several seeds (the same scenario "
        "and evaluation episodes for each), and print each seed's mission success with its 95% Wilson interval, "
        "and the interquartile mean over seeds (the mean of the middle half; the mean for 1-3 seeds) with a 95% "
        "two-level bootstrap interval (seeds drawn with replacement, then each drawn seed's episodes).",
        epilog="example: swarm eval runs/a-s0 --scenario plans-held-out-cam150 --episodes 200 --json > s0.json; "
        "(the same for s1, s2); swarm seeds s0.json s1.json s2.json",
    )
    seeds.add_argument("results", type=Path, nargs="+", help="swarm eval --json output files, one per seed")
    seeds.add_argument("--label", action="append", default=None, metavar="TEXT",
                       help="each result's label, in order (default: the file's name)")
    seeds.add_argument("--json", action="store_true", help="print one JSON object")
    seeds.set_defaults(handler=_seeds)

    from training import baseline

    table = subparsers.add_parser(
        "baseline",
        help="fly the shipped policies and the teachers on the held-out family, plans and real districts (table)",
        description="Fly each flier (the s1 policies, the generalist, the street and route teachers) on each "
        "held-out set (today's family, held-out plans, held-out real districts) with swarm eval's greedy "
        "episodes, keep each result as OUT/<flier>__<set>.json (a pair already there is not flown again), and "
        "write OUT/table.md (success with its 95% Wilson interval, outcomes, where failing UAVs ended) and a "
        "figure of where they ended (docs/cities.md).",
    )
    baseline.add_arguments(table)
    table.set_defaults(handler=baseline.run)


def _train(args: argparse.Namespace) -> int:
    from training.config import load_config, make_config
    from training.trainer import read_run, train

    chosen = {
        "algo": args.algo,
        "policy": args.policy,
        "scenario": args.scenario,
        "preset": args.preset,
        "seed": args.seed,
        "log_every": args.log_every,
        "update_lag": args.update_lag,
        "update_priority": args.update_priority,
        "update_stagger": args.update_stagger,
        "init_from": None if args.init_from is None else str(args.init_from),
        "epsilon_start": args.epsilon_start,
        "prior_weight": args.prior_weight,
        "prior_margin": args.prior_margin,
        "prior_decay_steps": args.prior_decay_steps,
        "guide_steps": args.guide_steps,
        "guide_decay_steps": args.guide_decay_steps,
        "refit_steps": args.refit_steps,
    }
    given = {key: value for key, value in chosen.items() if value is not None}
    if args.resume is None and args.init_from is not None and args.scenario is None:
        from training.config import read_toml_values
        from training.finetune import source_scenario

        if args.config is None or "scenario" not in read_toml_values(args.config):
            given["scenario"] = source_scenario(args.init_from)  # a fine-tune flies its source's scenario
    if args.resume is None and args.init_from is not None and not args.last_move:
        from training.finetune import source_takes_last_move

        if source_takes_last_move(args.init_from):
            given["last_move_input"] = True  # and takes the input its source's networks take
    if args.last_move:
        given["last_move_input"] = True
    if args.resume is not None:
        if args.out is not None and args.out != args.resume:
            raise ValueError("give either --out (a new run) or --resume (an existing one), not both")
        if args.config is not None:
            raise ValueError("--resume keeps the run's own config: --config cannot change it")
        config, record = read_run(args.resume)
        for key, value in given.items():
            if getattr(config, key) != value:
                raise ValueError(
                    f"run {args.resume} has {key} = {getattr(config, key)!r}, not {value!r}: "
                    "--resume keeps the run's own config"
                )
        if args.steps is not None:
            if args.steps < record["step"]:
                raise ValueError(f"--steps {args.steps} is below the run's step {record['step']}")
            config = config.replace(steps=args.steps)
        # A resumed run keeps the snapshots it was started with, unless told otherwise.
        snapshot_every = record.get("snapshot_every", 0) if args.snapshot_every is None else args.snapshot_every
        summary = train(config, args.resume, resume=True, progress=not args.no_progress, snapshot_every=snapshot_every)
    else:
        if args.out is None:
            raise ValueError("--out RUN_FOLDER is required for a new run")
        overrides = dict(given)
        if args.steps is not None:
            overrides["steps"] = args.steps
        if args.config is not None:
            # The fields the file sets apply over the preset; the command line's options over both.
            config = load_config(args.config, **overrides)
        else:
            config = make_config(overrides.pop("algo", "c51-duel"), overrides.pop("preset", "cpu"), **overrides)
        summary = train(config, args.out, progress=not args.no_progress, snapshot_every=args.snapshot_every or 0)
    print(json.dumps(summary, sort_keys=True))
    return 0


def _seeds(args: argparse.Namespace) -> int:
    from training.stats import read_results, seed_table

    labels = args.label or [path.stem for path in args.results]
    if len(labels) != len(args.results):
        raise ValueError(f"{len(labels)} --label for {len(args.results)} results: give one per result, or none")
    table = seed_table(read_results(args.results), labels)
    if args.json:
        print(json.dumps(table, sort_keys=True))
        return 0
    print(f"scenario: {table['scenario']}")
    for seed in table["seeds"]:
        low, high = seed["success_ci95"]
        print(f"  {seed['label']:24} {seed['success_rate']:.3f}  ({low:.3f} .. {high:.3f}, "
              f"{seed['successes']} of {seed['episodes']} missions)")
    low, high = table["iqm_ci95"]
    print(f"IQM over {len(table['seeds'])} seeds: {table['iqm']:.3f}  (95% bootstrap interval {low:.3f} .. {high:.3f})")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from training.evaluate import DEFAULT_EVAL_SEED, evaluate, parse_condition

    seed = DEFAULT_EVAL_SEED if args.seed is None else args.seed
    if args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes} is out of range: at least 1")
    conditions = [parse_condition(text) for text in args.city_seeds or []]
    overrides = {}
    if args.start_jitter is not None:
        overrides["start_jitter_m"] = args.start_jitter
    if args.max_steps is not None:
        overrides["max_steps"] = args.max_steps
    if (args.run is None) == (args.teacher is None):
        raise ValueError("give a SOURCE (run, policy or snapshot folder) or --teacher NAME, one of them")
    if (args.close_in_deg or args.turn_margin_m) and args.teacher != "street":
        raise ValueError("--close-in-deg and --turn-margin-m go with --teacher street")
    if args.layer_steps and args.teacher not in LAYERED:
        raise ValueError(f"--layer-steps goes with --teacher {', '.join(LAYERED[:-1])} or {LAYERED[-1]}")
    if args.teacher is not None and not args.scenario:
        raise ValueError("--teacher needs --scenario: a teacher has no scenario of its own")
    if args.give_way and args.teacher is None:
        raise ValueError("--give-way goes with --teacher")
    if args.flight_levels is not None and args.teacher is not None:
        raise ValueError("--flight-levels sets a SOURCE's rule; a teacher's layers are --layer-steps")
    if args.label_with is not None and args.teacher is not None:
        raise ValueError("--label-with labels a SOURCE's flights; a --teacher that flies needs no labels")
    result = evaluate(args.run, episodes=args.episodes, scenario=args.scenario, seed=seed,
                      conditions=conditions, overrides=overrides, teacher=args.teacher,
                      close_in_deg=args.close_in_deg, turn_margin_m=args.turn_margin_m,
                      layer_steps=args.layer_steps, give_way_m=args.give_way, flight_levels=args.flight_levels,
                      label_with=args.label_with,
                      warn=lambda line: print(f"swarm eval: warning: {line}", file=sys.stderr, flush=True))
    from training.tensorboard import eval_board_of, write_eval

    board = eval_board_of(args.run)  # a run's (or its snapshot's) evaluations go to RUN/eval, for TensorBoard
    if board is not None:
        write_eval(*board, result)
    if args.json:
        print(json.dumps(result, sort_keys=True))
        return 0
    print(f"policies:            {result['source']} ({result['source_kind']}) on {result['scenario']}"
          + (f" with {_counts(result['overrides'])}" if result["overrides"] else ""))
    if "climb_steps" in result:
        print("flight levels:       each UAV climbs " + ", ".join(str(c) for c in result["climb_steps"])
              + " vertical steps at take-off, then flies level"
              + (" (--flight-levels, not the files' rule)" if "flight_levels" in result else ""))
    elif result.get("flight_levels") == 0:
        print("flight levels:       none (--flight-levels 0): every move as the networks score it")
    if len(result["conditions"]) > 1 or result["conditions"][0]["overrides"]:
        for condition in result["conditions"]:
            c_low, c_high = condition["success_ci95"]
            print(f"  {condition['condition']:28} success {condition['success_rate']:.3f}  "
                  f"(95% interval {c_low:.3f} .. {c_high:.3f}, {condition['episodes']} episodes)")
    low, high = result["success_ci95"]
    print(f"episodes:            {result['episodes']}")
    print(f"success rate:        {result['success_rate']:.3f}  (95% interval {low:.3f} .. {high:.3f})")
    print(f"mean reward:         {result['mean_reward']:.2f}")
    print(f"outcomes (per UAV):  {_counts(result['outcomes'])}")
    print(f"collisions by kind:  {_counts(result['collisions_by_kind'])}")
    print(f"mean path length:    {_number(result['mean_path_length_m'])} m")
    print(f"mean steps to arrive: {_number(result['mean_steps_to_arrival'])}")
    values = result["values"]
    if values:
        line = f"greedy values:       mean Q {values['q_mean']:.2f}, median lead over the next action "
        line += f"{values['q_lead_median']:.3f}"
        if "top_atom_mass_mean" in values:
            line += f", mass on the top atom {values['top_atom_mass_mean']:.2f}"
        print(line)
    if "teacher_labels" in result:
        _print_labels(result["teacher_labels"])
    return 0


def _print_labels(labels: dict) -> None:
    layers = f", a layer per UAV {labels['layer_steps']} steps apart" if labels["layer_steps"] else ""
    print(f"teacher's labels:    {labels['teacher']}{layers}: {labels['agreement']:.3f} of {labels['moves']} moves "
          "agree with it")
    for reason, part in labels["by_reason"].items():
        print(f"  {reason:18} {part['agreement']:.3f} of {part['moves']} moves")
    print(f"failed flights:      {labels['failed_flights']}, the last move against the label in "
          f"{labels['last_move_against_label']}; by how they ended and the teacher's reason at the last move:")
    for end, reasons in labels["last_move_reasons"].items():
        print(f"  {end:18} " + ", ".join(f"{reason} {count}" for reason, count in reasons.items()))


def _plot(args: argparse.Namespace) -> int:
    from training.plots import plot_runs

    print(plot_runs(args.runs, args.out, labels=args.label, title=args.title, say=print))
    return 0


def _distill(args: argparse.Namespace) -> int:
    from training.distill import DistillConfig, distill, resume_distill

    if (args.out is None) == (args.resume is None):
        raise ValueError("give --out NEW_FOLDER for a new distillation or --resume RUN to run one on")
    if args.resume is not None:
        print(json.dumps(resume_distill(args.resume, args.iterations), sort_keys=True))
        return 0
    config = DistillConfig(scenario=args.scenario, city_seeds=args.city_seeds, seed=args.seed,
                           iterations=10 if args.iterations is None else args.iterations,
                           episodes_per_iteration=args.episodes,
                           updates_per_iteration=args.updates, beta=args.beta, max_steps=args.max_steps,
                           max_frames=args.max_frames, teacher=args.teacher, augment=args.augment,
                           augment_pad=args.augment_pad, close_in_deg=args.close_in_deg,
                           turn_margin_m=args.turn_margin_m, layer_steps=args.layer_steps,
                           give_way_m=args.give_way, encounters=args.encounters,
                           flight_levels=args.flight_levels, noise=args.noise, share_frames=args.share_frames,
                           last_move=args.last_move, last_move_dropout=args.last_move_dropout,
                           init_from="" if args.init_from is None else str(args.init_from))
    print(json.dumps(distill(config, args.out), sort_keys=True))
    return 0


def _generalization(args: argparse.Namespace) -> int:
    from training.generalization import evaluate_run, plot_curves, snapshot_steps

    if args.episodes < 1 or args.max_steps < 1:
        raise ValueError(f"--episodes {args.episodes} and --max-steps {args.max_steps} must be at least 1")
    if args.every < 1:
        raise ValueError(f"--every {args.every} must be at least 1")
    if not args.no_eval:
        for run in args.runs:
            steps = snapshot_steps(run)
            if args.every > 1 and steps:
                steps = sorted(set(steps[args.every - 1::args.every]) | {steps[-1]})
            evaluate_run(run, episodes=args.episodes, max_steps=args.max_steps, steps=steps or None)
    if args.out is not None:
        print(plot_curves(args.runs, args.out, labels=args.label, title=args.title))
    return 0


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items()) or "none"


def _number(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.1f}"
