"""The baseline table of the world's held-out sets: policies and teachers flown on each, with where they fail.

``swarm baseline --out runs/baseline`` (or ``python -m training.baseline``) flies every (flier, set) pair that
has no result in OUT yet (``swarm eval`` with ``--json``, kept as ``OUT/<flier>__<set>.json``), then writes
``OUT/table.md`` (mission success with its 95% Wilson interval, outcomes per UAV, where failing UAVs ended) and
``OUT/failures.png``: where in the city each failing UAV ended, in the city's own fraction of its extent, by kind
of failure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

FLIERS = {
    "s1-policies": {"source": "agents/policies/s1", "camera": 90, "overrides": {"max_steps": 300}},
    "generalist": {"source": "agents/policies/generalist"},
    "generalist-lastmove": {"source": "agents/policies/generalist-lastmove"},
    "street-teacher": {"teacher": "street", "close_in_deg": 45.0, "turn_margin_m": 1.5, "layer_steps": 1},
    "route-teacher": {"teacher": "route"},
}
"""What flies: the paper's learner as shipped for s1 (its own 90-degree camera; 300 steps an episode, as in
``docs/generalization.md``: a policy that remembers one city often hovers elsewhere), the shipped generalists (the
last-move one given each UAV's last move by ``swarm eval``), and the two privileged teachers (the street teacher
with the settings the generalist was distilled with: close-in 45 degrees, turn margin 1.5 m, one vertical step
between layers)."""
SETS = {
    "family": "s1-held-out-cam150",
    "plans": "plans-held-out-cam150",
    "real": "helsinki-held-out-cam150",
}
"""The held-out sets: today's family (s1's plan, held-out cities 0-999), held-out plans, held-out real
districts. The teachers do not look through the camera: the 150-degree scenarios serve them as well; a flier
with ``camera`` 90 flies each set's 90-degree scenario (the name without ``-cam150``), the same cities."""
KIND_COLOURS = {"building": "#d62728", "uav": "#ff7f0e", "out_of_bounds": "#9467bd", "time_limit": "#1f77b4",
                "ground": "#8c564b", "ceiling": "#17becf"}


def run_one(flier: str, set_name: str, episodes: int, out: Path) -> dict:
    from training.evaluate import evaluate

    spec = dict(FLIERS[flier])
    source = spec.pop("source", None)
    spec.pop("camera", None)
    scenario = scenario_of(flier, set_name)
    try:
        result = evaluate(Path(source) if source else None, episodes=episodes, scenario=scenario, **spec)
    except ValueError as exc:  # e.g. the street teacher in a city without a street grid
        result = {"error": str(exc), "scenario": scenario}
    path = out / f"{flier}__{set_name}.json"
    path.write_text(json.dumps(result, sort_keys=True))
    return result


def scenario_of(flier: str, set_name: str) -> str:
    scenario = SETS[set_name]
    return scenario.removesuffix("-cam150") if FLIERS[flier].get("camera") == 90 else scenario


def sizes(scenario: str, failures: list[dict]) -> dict[int, tuple[float, float]]:
    """Each failing episode's city extent, for positions as fractions of it."""
    from world.city import generate_city
    from world.config import load_scenario

    config = load_scenario(scenario)
    out: dict[int, tuple[float, float]] = {}
    for failure in failures:
        city = int(failure["city"])
        if city not in out:
            out[city] = generate_city(config.replace(city_seed=city, city_seeds="")).size_m
    return out


def failure_modes(scenario: str, failures: list[dict]) -> list[tuple[str, int]]:
    """Failing UAVs by what ended them and where: a building, or the time limit, in the west, middle or east
    third of the city; leaving it by its north, south, east or west edge. Most frequent first."""
    found = [f for f in failures if f.get("position")]
    extent = sizes(scenario, found)
    counts: dict[str, int] = {}
    for f in found:
        sx, sy = extent[int(f["city"])]
        x, y = f["position"][0] / sx, f["position"][1] / sy
        if f["kind"] == "out_of_bounds":
            where = "north" if y > 0.98 else "south" if y < 0.02 else "east" if x > 0.98 else "west"
            key = f"left by the {where} edge"
        else:
            third = "west" if x < 1 / 3 else "middle" if x < 2 / 3 else "east"
            key = f"{f['kind'].replace('_', ' ')} in the {third} third"
        counts[key] = counts.get(key, 0) + 1
    return sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))


def table(out: Path) -> str:
    lines = ["| flier | set | mission success | 95% interval | UAV outcomes | where failing UAVs ended |",
             "| --- | --- | --- | --- | --- | --- |"]
    for flier in FLIERS:
        for set_name in SETS:
            scenario = scenario_of(flier, set_name)
            path = out / f"{flier}__{set_name}.json"
            if not path.exists():
                continue
            result = json.loads(path.read_text())
            if "error" in result:
                lines.append(f"| {flier} | {set_name} (`{scenario}`) | n/a | | {result['error']} | |")
                continue
            low, high = result["success_ci95"]
            outcomes = ", ".join(f"{k} {v}" for k, v in result["outcomes"].items())
            kinds = ", ".join(f"{k} {v}" for k, v in failure_modes(scenario, result.get("failures", []))) or "none"
            lines.append(f"| {flier} | {set_name} (`{scenario}`) | {result['success_rate']:.3f} "
                         f"({result['episodes']} episodes) | {low:.3f} - {high:.3f} | {outcomes} | {kinds} |")
    return "\n".join(lines) + "\n"


def figure(out: Path, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(FLIERS), len(SETS), figsize=(4.0 * len(SETS), 3.8 * len(FLIERS)), dpi=100,
                             squeeze=False)
    for r, flier in enumerate(FLIERS):
        for c, set_name in enumerate(SETS):
            scenario = scenario_of(flier, set_name)
            ax = axes[r][c]
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1)
            ax.set_aspect("equal")
            ax.set_title(f"{flier} on {set_name}", fontsize=9)
            file = out / f"{flier}__{set_name}.json"
            result = json.loads(file.read_text()) if file.exists() else {"error": "not flown"}
            if "error" in result:
                ax.text(0.5, 0.5, "n/a", ha="center", va="center")
                continue
            failures = [f for f in result.get("failures", []) if f.get("position")]
            extent = sizes(scenario, failures)
            for kind, colour in KIND_COLOURS.items():
                pts = [(f["position"][0] / extent[int(f["city"])][0], f["position"][1] / extent[int(f["city"])][1])
                       for f in failures if f["kind"] == kind]
                if pts:
                    xs, ys = zip(*pts, strict=True)
                    ax.scatter(xs, ys, s=9, color=colour, label=f"{kind} ({len(pts)})", alpha=0.7)
            ax.text(0.02, 0.02, f"success {result['success_rate']:.2f}", fontsize=8, transform=ax.transAxes)
            if failures:
                ax.legend(fontsize=6, loc="upper left")
            ax.set_xlabel("x / city extent (east)", fontsize=7)
            ax.set_ylabel("y / city extent (north)", fontsize=7)
    fig.suptitle("Where failing UAVs ended, in each city's fraction of its extent", fontsize=11)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/baseline"), help="folder of the results")
    parser.add_argument("--episodes", type=int, default=200, help="greedy episodes per pair (default 200)")
    parser.add_argument("--fliers", nargs="*", default=list(FLIERS), choices=list(FLIERS),
                        help="what flies (default: all)")
    parser.add_argument("--sets", nargs="*", default=list(SETS), choices=list(SETS),
                        help="the held-out sets flown (default: all)")
    parser.add_argument("--figure", type=Path, default=None,
                        help="where to write the failures figure (default OUT/failures.png)")


def run(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes} is out of range: at least 1")
    args.out.mkdir(parents=True, exist_ok=True)
    for set_name in args.sets:
        for flier in args.fliers:
            if (args.out / f"{flier}__{set_name}.json").exists():
                continue
            print(f"flying {flier} on {set_name} ({scenario_of(flier, set_name)}), {args.episodes} episodes",
                  flush=True)
            result = run_one(flier, set_name, args.episodes, args.out)
            print(f"  {result.get('success_rate', result.get('error'))}", flush=True)
    (args.out / "table.md").write_text(table(args.out))
    print(figure(args.out, args.figure or args.out / "failures.png"))
    sys.stdout.write(table(args.out))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.baseline", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
