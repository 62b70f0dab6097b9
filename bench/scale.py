"""Scale in N: the world's camera frames/s, lockstep steps/s, agents' memory (PSS) and router CPU at 3, 6 and 12 UAVs.

For each scenario (default `s1`, `s1-n6`, `s1-n12`: s1's city with 3, 6 and 12 UAVs), every repeat measures:

1. `world_frames_per_s`: camera frames per second of whole world steps under random actions in this process
  (`bench world`'s measurement: motion, collisions, reward and rendering; each frame is one UAV's 84x84 camera
  image). It is the camera path's throughput, one over the cost of a camera frame: the goal is that this cost
  does not grow with N, `world_frames_ratio` (12 UAVs over 3, median of the repeats' paired ratios) >= 0.8.
  `world_frames_per_cpu_s` counts the same frames over the CPU time this process spent on them, which other work
  on the machine blurs less than wall-clock time (`world_frames_cpu_ratio`). `world_steps_per_s` is the rate each
  camera gets (one frame a step), which falls as 1/N where the cost of a frame stays the same.
2. `lockstep_steps_per_s`: the world server and one fly-mode agent process per UAV over a real Zenoh router
  (`swarm launch --mode fly`, untrained networks: the fabric's cost does not depend on the weights), world steps
  over the time from its first observation to its last step (the world's own summary line);
  `lockstep_frames_per_s` the frames it published in that time (from its trace: the UAVs still flying each step).
3. `agent_pss_mb`: each agent process's proportional set size (the `Pss:` line of /proc/PID/smaps_rollup), read
  while the world steps, after `--warmup-steps`; the shared libraries' pages (torch's, Zenoh's) are split among
  the processes that map them, so PSS is what one more agent costs the host, where RSS counts them whole in each.
  Goal: <= 200 MB. `agent_rss_mb` and `agent_uss_mb` (private pages only) are beside it, and the world's PSS.
4. `router_cpu`: CPU time of the router process over the same window (utime + stime of /proc/PID/stat), in cores
  (1.0: one core busy), and per world step. By default the world is the run's router (one hop, as `swarm launch`
  runs), so the router process is the world process and its figure includes rendering; `router_zenoh_cpu` is the
  share of its Zenoh runtime threads (the routing the world does besides putting its own frames). With
  `--router`, a separate `swarm router` process routes (two hops) and that process is measured; the world's CPU
  is then `world_cpu`.

Repeats run the scenarios in alternating order (3, 6, 12, then 12, 6, 3, ...), the in-process worlds back to
back and then the sessions, so that a drift in the machine's speed favours none; figures are medians with the
spread (min-max) over repeats (for the agents' memory, over every agent of every repeat). `cpu_busy` is the
fraction of all cores busy (from /proc/stat) during the lockstep windows and `load_avg` the 1-minute load before
and after: on a shared machine every rate moves with them. Progress goes to stderr, the table to stdout, and with
--json one JSON object last; `--plot FILE.png` draws the four figures against N.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.cpu import busy_total, read_cpu, stat_cpu_s

DEFAULT_SCENARIOS = "s1,s1-n6,s1-n12"
GOAL_FRAMES_RATIO = 0.8
GOAL_AGENT_PSS_MB = 200.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenarios", default=DEFAULT_SCENARIOS,
                        help=f"comma-separated scenarios, one per swarm size (default: {DEFAULT_SCENARIOS}, "
                        "3, 6 and 12 UAVs in s1's city)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="repeats; each measures every scenario, in alternating order (default 3)")
    parser.add_argument("--steps", type=int, default=400, help="world steps of each lockstep session (default 400)")
    parser.add_argument("--world-steps", type=int, default=300,
                        help="world steps of each in-process frames/s measurement (default 300)")
    parser.add_argument("--warmup-steps", type=int, default=50,
                        help="lockstep steps before memory and CPU are read (default 50)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--router", action="store_true",
                        help="a separate `swarm router` process (two hops), whose CPU is measured; default: the "
                        "world is the router (one hop), and the world process is measured")
    parser.add_argument("--lockstep-timeout-s", type=float, default=10.0,
                        help="the world's wait for an action (default 10: many agents on few cores start slowly)")
    parser.add_argument("--no-lockstep", action="store_true",
                        help="measure the in-process frames/s only (no agent processes, no memory or router figures)")
    parser.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                        help="draw frames/s, lockstep steps/s, agent PSS and router CPU against N (e.g. "
                        "docs/scaling.png)")
    parser.add_argument("--out", type=Path, default=None,
                        help="keep the sessions' run folders (logs, traces) here (default: a temporary folder)")


def run(args: argparse.Namespace) -> dict[str, Any]:
    from world import load_scenario

    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    if not scenarios:
        raise ValueError("--scenarios names no scenario")
    if len(set(scenarios)) != len(scenarios):
        raise ValueError(f"--scenarios {args.scenarios!r} names a scenario twice")
    if args.repeats < 1 or args.steps < 2 or args.world_steps < 1 or args.warmup_steps < 0:
        raise ValueError("--repeats and --world-steps must be >= 1, --steps >= 2 and --warmup-steps >= 0")
    if not args.no_lockstep and args.warmup_steps >= args.steps - 1:
        raise ValueError(f"--warmup-steps {args.warmup_steps} leaves no window in --steps {args.steps}")
    sizes = {name: load_scenario(name).n_uavs for name in scenarios}
    scenarios.sort(key=lambda name: sizes[name])
    load_before = _load_avg()
    measured: dict[str, list[dict[str, Any]]] = {name: [] for name in scenarios}
    _say(f"scale: {', '.join(f'{n} ({sizes[n]} UAVs)' for n in scenarios)}; {args.repeats} repeat(s), "
         f"world {args.world_steps} steps in process" + ("" if args.no_lockstep else
                                                       f", lockstep {args.steps} steps over Zenoh"))
    with tempfile.TemporaryDirectory(prefix="swarm-bench-scale-") as scratch:
        work = Path(args.out or scratch)
        envs = _Envs(args.seed)
        policies = {} if args.no_lockstep else _policies(work / "policies", scenarios, sizes, args.seed)
        try:
            for repeat in range(args.repeats):
                order = scenarios if repeat % 2 == 0 else scenarios[::-1]
                # The in-process worlds back to back, then the sessions, each in this repeat's order: the paired
                # ratio compares figures taken within a minute or so of each other.
                figures = {name: envs.frames_per_s(name, args.world_steps) for name in order}
                for name in order:
                    if not args.no_lockstep:
                        figures[name] |= lockstep(work / f"{_folder_name(scenarios, name)}-{repeat}", name, sizes[name],
                                                  policies[name], args)
                    measured[name].append(figures[name])
                    _say(f"repeat {repeat} {name} ({sizes[name]} UAVs): " + _progress(figures[name]))
        finally:
            envs.close()
    figures = summarise(measured, sizes, args)
    figures["load_avg"] = [load_before, _load_avg()]
    print(table(figures), flush=True)
    if args.plot is not None:
        plot(figures, args.plot)
        _say(f"plot: {args.plot}")
    return figures


def _folder_name(scenarios: list[str], name: str) -> str:
    """A folder name for a scenario: its name, or for a TOML file its file name's stem after its place in the list
    (two files of one name in different folders stay apart)."""
    if name.endswith(".toml"):
        return f"{scenarios.index(name)}-{Path(name).stem}"
    return name


class _Envs:
    """One world per scenario, kept across repeats, stepped under random actions (bench world's measurement)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.envs: dict[str, Any] = {}
        self.rngs: dict[str, Any] = {}

    def frames_per_s(self, name: str, steps: int) -> dict[str, float]:
        """``world_frames_per_s`` (bench world's figure, frames a wall-clock second) and ``world_frames_per_cpu_s``
        (the same frames over this process's CPU time meanwhile: what other work on the machine blurs less)."""
        import numpy as np

        from bench.world import _frames_per_s
        from world import make_env

        if name not in self.envs:
            env = make_env(name)
            env.reset(seed=self.seed)
            self.envs[name], self.rngs[name] = env, np.random.default_rng(self.seed)
            _frames_per_s(env, self.rngs[name], min(steps, 20))  # warm: the first renders are slower
        cpu, wall = time.process_time(), time.perf_counter()
        fps = _frames_per_s(self.envs[name], self.rngs[name], steps)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        return {"world_frames_per_s": fps, "world_frames_per_cpu_s": fps * wall / cpu}

    def close(self) -> None:
        for env in self.envs.values():
            env.close()


def _policies(folder: Path, scenarios: list[str], sizes: dict[str, int], seed: int) -> dict[str, Path]:
    """Untrained learner checkpoints as fly mode loads them (uav<i>.pt), one folder per scenario (`bench transport`'s),
    written by a child process: this one never maps torch, which would take a share of the agents' shared pages and
    lower their PSS."""
    import subprocess

    out = {name: folder / _folder_name(scenarios, name) for name in scenarios}
    _say(f"policies: untrained networks for {', '.join(f'{sizes[n]} UAVs' for n in scenarios)}")
    code = ("import sys; from pathlib import Path; from bench.transport import _policies\n"
            "for name, path in zip(sys.argv[2::2], sys.argv[3::2]): _policies(Path(path), name, int(sys.argv[1]))")
    pairs = [str(v) for name in scenarios for v in (name, out[name])]
    done = subprocess.run([sys.executable, "-c", code, str(seed), *pairs], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"writing the untrained policies failed: {done.stderr.strip()[-1000:]}")
    return out


def lockstep(folder: Path, scenario: str, uavs: int, policies: Path, args: argparse.Namespace) -> dict[str, Any]:
    """One fly-mode session over Zenoh: its steps/s and frames/s, each agent's memory and the router's CPU."""
    from bench.session import follow
    from swarm.launcher import LaunchConfig, Launcher

    trace = folder / "trace.jsonl"
    cfg = LaunchConfig(scenario=scenario, agents=uavs, mode="fly", steps=args.steps, seed=args.seed,
                       run="bench-scale", out=folder, policy_dir=policies, restart_agents=False,
                       router=args.router, lockstep_timeout_s=args.lockstep_timeout_s, trace=trace)
    launcher = Launcher(cfg, say=lambda line: None, progress=False)
    hub = "router" if args.router else "world"
    window: dict[str, Any] = {}

    def each(status: dict, samples: list) -> None:
        # From the first status past the warm-up on, to the world's last (its "stopped", while every process is
        # still there): the window's CPU times at its ends and each process's memory, read at every new step count
        # (the last reading is kept).
        if status.get("state") not in ("running", "stopped") or not samples or samples[-1][1] < args.warmup_steps:
            return
        if window.get("steps") == samples[-1][1]:
            return
        children = launcher.children
        try:
            pids = {"hub": children[hub].pid, "world": children["world"].pid,
                    **{f"uav{i}": children[f"uav{i}"].pid for i in range(uavs)}}
            reading = {"t": time.monotonic(), "steps": samples[-1][1], "system": read_cpu(),
                       "cpu": {key: stat_cpu_s(Path(f"/proc/{pid}/stat")) for key, pid in pids.items()},
                       "zenoh": _zenoh_cpu_s(pids["hub"]),
                       "memory": {key: memory(pid) for key, pid in pids.items() if key != "hub"}}
        except (KeyError, OSError, TypeError):
            return  # a process not started yet, or gone: no reading this time
        window.setdefault("first", reading)
        window["last"], window["steps"] = reading, reading["steps"]

    follow(launcher, folder, each)
    total, elapsed = _world_summary(folder / "logs" / "world.log")
    frames = _trace_frames(trace)
    out: dict[str, Any] = {"lockstep_steps_per_s": total / elapsed, "lockstep_frames_per_s": frames / elapsed,
                           "missed_actions": int(launcher.status.get("missed_actions") or 0)}
    first, last = window.get("first"), window.get("last")
    if first is None or last is None or last["t"] <= first["t"]:
        raise RuntimeError(f"the session in {folder} gave no window to measure past --warmup-steps "
                           f"{args.warmup_steps}: raise --steps")
    wall = last["t"] - first["t"]
    steps = max(last["steps"] - first["steps"], 1)
    agents = [last["memory"][f"uav{i}"] for i in range(uavs)]
    busy = busy_total(first["system"], last["system"])
    out |= {
        "agent_pss_mb": [a["pss_mb"] for a in agents],
        "agent_rss_mb": [a["rss_mb"] for a in agents],
        "agent_uss_mb": [a["uss_mb"] for a in agents],
        "world_pss_mb": last["memory"]["world"]["pss_mb"],
        "router_cpu": (last["cpu"]["hub"] - first["cpu"]["hub"]) / wall,
        "router_cpu_ms_per_step": 1000.0 * (last["cpu"]["hub"] - first["cpu"]["hub"]) / steps,
        "router_zenoh_cpu": (last["zenoh"] - first["zenoh"]) / wall if first["zenoh"] is not None else None,
        "world_cpu": (last["cpu"]["world"] - first["cpu"]["world"]) / wall,
        "agent_cpu_ms_per_step": statistics.median(
            1000.0 * (last["cpu"][f"uav{i}"] - first["cpu"][f"uav{i}"]) / steps for i in range(uavs)),
        "cpu_busy": busy,
        "window_steps": steps,
    }
    return out


def memory(pid: int) -> dict[str, float]:
    """A process's memory from /proc/PID/smaps_rollup, in MB (2**20 bytes): ``pss_mb`` (the Pss line), ``rss_mb``
    and ``uss_mb`` (its private pages: Private_Clean + Private_Dirty). Raises OSError where it cannot be read."""
    fields: dict[str, int] = {}
    with open(f"/proc/{pid}/smaps_rollup") as rollup:
        for line in rollup:
            key, _, rest = line.partition(":")
            parts = rest.split()
            if len(parts) == 2 and parts[1] == "kB":
                fields[key] = int(parts[0])
    if "Pss" not in fields or "Rss" not in fields:
        raise OSError(f"/proc/{pid}/smaps_rollup has no Pss or Rss line")
    private = fields.get("Private_Clean", 0) + fields.get("Private_Dirty", 0)
    return {"pss_mb": fields["Pss"] / 1024.0, "rss_mb": fields["Rss"] / 1024.0, "uss_mb": private / 1024.0}


def _zenoh_cpu_s(pid: int) -> float | None:
    """CPU seconds of the process's Zenoh runtime threads (those not named after the Python program), or None where
    the threads cannot be read."""
    total = 0.0
    try:
        program = Path(f"/proc/{pid}/comm").read_text().strip()
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                name = (task / "comm").read_text().strip()
                if name != program and not name.startswith("python"):
                    total += stat_cpu_s(task / "stat")
            except OSError:
                continue  # a thread that ended meanwhile
    except OSError:
        return None
    return total


def _load_avg() -> float | None:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _world_summary(log: Path) -> tuple[int, float]:
    """Steps and seconds of the world's summary line (from its first observation to its last step)."""
    import re

    found = re.findall(r"world: (\d+) steps, .* ([\d.]+) s$", log.read_text(), flags=re.MULTILINE)
    if not found:
        raise RuntimeError(f"the world printed no summary: see {log}")
    total, elapsed = found[-1]
    return int(total), float(elapsed)


def _trace_frames(trace: Path) -> int:
    """Frames the world published after its steps: one per UAV that acted in each step of its trace."""
    frames = 0
    with open(trace) as lines:
        for line in lines:
            frames += len(json.loads(line)["actions"])
    return frames


def summarise(measured: dict[str, list[dict[str, Any]]], sizes: dict[str, int], args: argparse.Namespace) -> dict:
    """Medians and spreads by scenario, the ratios of the largest swarm to the smallest and the goals."""
    rows = []
    for name, repeats in measured.items():
        row: dict[str, Any] = {"scenario": name, "uavs": sizes[name], "repeats": len(repeats)}
        for key in repeats[0]:
            values = [r[key] for r in repeats]
            if key.startswith("agent_") and key.endswith("_mb"):
                every = [v for per_repeat in values for v in per_repeat]  # each agent of each repeat
                row[key] = _spread(every)
            elif all(isinstance(v, int | float) for v in values):
                row[key] = _spread(values)
        fps = row["world_frames_per_s"]
        row["world_steps_per_s"] = {k: round(v / sizes[name], 1) for k, v in fps.items()}
        rows.append(row)
    small, large = rows[0], rows[-1]
    small_runs, large_runs = measured[small["scenario"]], measured[large["scenario"]]
    pairs = list(zip(small_runs, large_runs, strict=True))
    ratios = [b["world_frames_per_s"] / a["world_frames_per_s"] for a, b in pairs]
    cpu_ratios = [b["world_frames_per_cpu_s"] / a["world_frames_per_cpu_s"] for a, b in pairs]
    figures: dict[str, Any] = {
        "scenarios": [r["scenario"] for r in rows],
        "uavs": [r["uavs"] for r in rows],
        "world_frames_ratio": round(statistics.median(ratios), 3),
        "world_frames_ratios": [round(r, 3) for r in ratios],
        "world_frames_cpu_ratio": round(statistics.median(cpu_ratios), 3),
        "world_frames_cpu_ratios": [round(r, 3) for r in cpu_ratios],
        "world_frames_ratio_of": f"{large['uavs']} UAVs over {small['uavs']}",
        "goal_world_frames_ratio": GOAL_FRAMES_RATIO,
        "repeats": args.repeats,
        "steps": args.steps,
        "world_steps": args.world_steps,
        "router_process": None if args.no_lockstep else (
            "a separate swarm router (two hops)" if args.router else "the world process, its own router (one hop)"),
        "rows": _Rows(rows),
    }
    if not args.no_lockstep:
        worst = max(r["agent_pss_mb"]["max"] for r in rows)
        figures |= {"agent_pss_mb_max": worst, "goal_agent_pss_mb": GOAL_AGENT_PSS_MB,
                    "lockstep_steps_ratio": round(statistics.median(
                        b["lockstep_steps_per_s"] / a["lockstep_steps_per_s"]
                        for a, b in pairs), 3)}
    return figures


def _spread(values: list[float]) -> dict[str, float]:
    return {"median": round(statistics.median(values), 3), "min": round(min(values), 3),
            "max": round(max(values), 3)}


class _Rows(list):
    """The figures by scenario: a list in the JSON object, and a pointer to the table where figures are printed one
    a line (`swarm bench scale` without --json)."""

    def __str__(self) -> str:
        return f"{', '.join(row['scenario'] for row in self)}: in the table above (--json: every figure)"

    __format__ = lambda self, spec: format(str(self), spec)  # noqa: E731


def table(figures: dict[str, Any]) -> str:
    """The figures by swarm size, one line each: medians, and (min-max) over repeats."""
    columns = [("world_frames_per_s", "world frames/s", "{:.0f}"),
               ("world_frames_per_cpu_s", "frames/CPU s", "{:.0f}"), ("world_steps_per_s", "world steps/s", "{:.1f}"),
               ("lockstep_steps_per_s", "lockstep steps/s", "{:.1f}"),
               ("lockstep_frames_per_s", "lockstep frames/s", "{:.0f}"),
               ("agent_pss_mb", "agent PSS MB", "{:.1f}"), ("agent_rss_mb", "agent RSS MB", "{:.0f}"),
               ("router_cpu", "router CPU cores", "{:.2f}"), ("router_zenoh_cpu", "zenoh threads", "{:.3f}"),
               ("cpu_busy", "cores busy", "{:.2f}")]
    rows = figures["rows"]
    present = [c for c in columns if all(c[0] in row for row in rows)]
    head = ["scenario", "UAVs"] + [label for _, label, _ in present]
    lines = []
    for row in rows:
        cells = [row["scenario"], str(row["uavs"])]
        for key, _, fmt in present:
            v = row[key]
            cells.append(f"{fmt.format(v['median'])} ({fmt.format(v['min'])}-{fmt.format(v['max'])})")
        lines.append(cells)
    widths = [max(len(head[k]), *(len(line[k]) for line in lines)) for k in range(len(head))]
    out = ["  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))]
    out += ["  ".join(c.rjust(w) for c, w in zip(line, widths, strict=True)) for line in lines]
    out.append(f"medians (min-max) over {figures['repeats']} repeat(s). world frames/s: camera frames of whole world "
               f"steps in one process, all cameras; world_frames_ratio {figures['world_frames_ratio']} "
               f"({figures['world_frames_ratio_of']}, goal >= {GOAL_FRAMES_RATIO}); per CPU second "
               f"{figures['world_frames_cpu_ratio']}")
    if "agent_pss_mb_max" in figures:
        out.append(f"agent PSS: largest {figures['agent_pss_mb_max']} MB (goal <= {GOAL_AGENT_PSS_MB:g}); router CPU "
                   f"measured on {figures['router_process']}")
    return "\n".join(out)


def plot(figures: dict[str, Any], path: Path) -> Path:
    """Four panels against N: camera frames/s, lockstep steps/s (with the rate a cost linear in N would give), agent
    PSS and router CPU (medians, min-max)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = figures["rows"]
    n = [r["uavs"] for r in rows]
    router = "the world, its own router" if "one hop" in str(figures.get("router_process")) else "swarm router"
    panels = [
        ("camera frames/s (all cameras)", [("world_frames_per_s", "world, in process"),
                                           ("world_frames_per_cpu_s", "world, per CPU second"),
                                           ("lockstep_frames_per_s", "lockstep over Zenoh")], None),
        ("lockstep steps/s", [("lockstep_steps_per_s", "world + N agent processes")], None),
        ("PSS per agent process (MB)", [("agent_pss_mb", "PSS"), ("agent_uss_mb", "private (USS)")],
         GOAL_AGENT_PSS_MB),
        ("router process CPU (cores)", [("router_cpu", router), ("router_zenoh_cpu", "its Zenoh threads")], None),
    ]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5), dpi=100)
    for ax, (title, series, goal) in zip(axes.flat, panels, strict=True):
        for key, label in series:
            if not all(key in row for row in rows):
                continue
            med = [r[key]["median"] for r in rows]
            lo = [max(0.0, r[key]["median"] - r[key]["min"]) for r in rows]
            hi = [max(0.0, r[key]["max"] - r[key]["median"]) for r in rows]
            ax.errorbar(n, med, yerr=[lo, hi], marker="o", capsize=4, label=label)
        if goal is not None:
            ax.axhline(goal, color="tab:red", linestyle="--", linewidth=1, label=f"goal <= {goal:g}")
        if title.startswith("camera") and "world_frames_per_s" in rows[0]:
            base = rows[0]["world_frames_per_s"]["median"]
            ax.axhline(GOAL_FRAMES_RATIO * base, color="tab:red", linestyle="--", linewidth=1,
                       label=f"goal: {GOAL_FRAMES_RATIO:g} x world at {n[0]}")
        if title.startswith("lockstep") and "lockstep_steps_per_s" in rows[0]:
            base = rows[0]["lockstep_steps_per_s"]["median"] * n[0]
            ax.plot(n, [base / k for k in n], color="grey", linestyle=":", label=f"{n[0]}-UAV rate x {n[0]}/N "
                    "(cost linear in N)")
        ax.set_title(title)
        ax.set_xlabel("UAVs (N)")
        ax.set_xticks(n)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    load = figures.get("load_avg") or [None, None]
    fig.suptitle(f"swarm bench scale: {', '.join(figures['scenarios'])}; medians, bars min-max over "
                 f"{figures['repeats']} repeat(s); load average {load[0]} -> {load[1]}", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _progress(figures: dict[str, Any]) -> str:
    parts = [f"world {figures['world_frames_per_s']:.0f} frames/s"]
    if "lockstep_steps_per_s" in figures:
        pss = figures["agent_pss_mb"]
        parts += [f"lockstep {figures['lockstep_steps_per_s']:.1f} steps/s",
                  f"agent PSS {statistics.median(pss):.1f} MB (max {max(pss):.1f})",
                  f"router CPU {figures['router_cpu']:.2f} cores",
                  f"cores busy {figures['cpu_busy']:.2f}" if figures["cpu_busy"] is not None else "",
                  f"missed actions {figures['missed_actions']}"]
    return ", ".join(p for p in parts if p)


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)
