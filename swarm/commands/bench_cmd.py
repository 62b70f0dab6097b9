"""`swarm bench NAME`: benchmarks that print their figures, and one JSON object last with --json."""

from __future__ import annotations

import argparse
import importlib
import json

# Benchmark name -> module in bench/ exposing add_arguments(parser) and run(args) -> dict.
BENCHES = {
    "world": "bench.world",
    "learner": "bench.learner",
    "transport": "bench.transport",
    "record": "bench.record",
    "chaos": "bench.chaos",
    "flood": "bench.flood",
    "view": "bench.view",
    "train": "bench.train",
    "scale": "bench.scale",
    "sweep": "bench.sweep_overhead",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="measure speed and memory (prints figures; --json prints one JSON object last)",
        description="Benchmarks. Each measures in one run both the project's figure and its baseline.",
    )
    names = parser.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name, module_name in BENCHES.items():
        module = importlib.import_module(module_name)
        sub = names.add_parser(name, help=module.__doc__.splitlines()[0], description=module.__doc__)
        sub.add_argument("--json", action="store_true", help="print one JSON object with the figures last")
        module.add_arguments(sub)
        sub.set_defaults(handler=lambda args, m=module: _run(m, args))


def _run(module, args: argparse.Namespace) -> int:
    figures = module.run(args)
    if args.json:
        print(json.dumps(figures, sort_keys=True))
    else:
        for key, value in figures.items():
            print(f"{key:>28}: {value}")
    return 0
