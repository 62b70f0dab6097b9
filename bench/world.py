"""World speed: camera frames and steps per second of a scenario under random actions, one process.

`frames_per_s` counts frames of whole world steps (motion, collisions, reward and rendering). The
baseline renders the same city from the same camera poses with PyBullet's camera call at its defaults
(shadows and segmentation mask on), in the same run; `render_only_frames_per_s` renders those poses
with the world's own camera call. Figures are medians over repeats; `ratio_to_baseline` is the median of the
repeats' paired ratios (each repeat's frames/s over its own baseline, rendered right after it from its poses),
with its spread (`ratio_to_baseline_min`, `_max`). `cpu_busy` is the busy fraction of each core (from
/proc/stat, every process on the machine) while each repeat stepped the world, printed beside its figures.
`reset_ms` is the median time of a reset with a new episode seed, which with a city pool
(`--scenario s1-wide-fresh`) includes a change of city.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

from bench.cpu import CpuMeter, format_busy, median_busy, paired


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario to step (default: s1, 3 UAVs)")
    parser.add_argument("--steps", type=int, default=500, help="world steps per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="repeats; the median is reported")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resets", type=int, default=40,
                        help="resets timed with a new episode seed each (with a city pool, a change of city)")
    parser.add_argument("--compare", default=None, metavar="SCENARIO",
                        help="also step this scenario in the same run (e.g. s1), the two alternated within every "
                        "repeat, and report the median of the paired ratios of camera frames/s")


def run(args: argparse.Namespace) -> dict:
    import numpy as np

    from world import make_env
    from world.bullet import pb
    from world.scene import CAMERA_AHEAD_M

    env = make_env(args.scenario)
    rng = np.random.default_rng(args.seed)
    env.reset(seed=args.seed)
    other = make_env(args.compare) if args.compare else None
    other_rng = np.random.default_rng(args.seed)
    if other is not None:
        other.reset(seed=args.seed)
    frames_per_s, steps_per_s, baseline, render_only, other_fps = [], [], [], [], []
    busy: list[list[float] | None] = []
    try:
        for repeat in range(args.repeats):
            if other is not None and repeat % 2 == 0:
                other_fps.append(_frames_per_s(other, other_rng, args.steps))
            poses = []
            frames = 0
            meter = CpuMeter()
            meter.start()
            start = time.perf_counter()
            for _ in range(args.steps):
                if not env.agents:
                    observations, _ = env.reset()
                    frames += len(observations)
                observations, *_ = env.step({a: int(rng.integers(7)) for a in env.agents})
                frames += len(observations)
                poses.extend(env.positions[int(a.split("_")[1])].copy() for a in observations)
            elapsed = time.perf_counter() - start
            busy.append(meter.stop())
            frames_per_s.append(frames / elapsed)
            steps_per_s.append(args.steps / elapsed)

            scene = env._scene
            views = [
                pb.computeViewMatrix(
                    [p[0] + CAMERA_AHEAD_M, p[1], p[2]],
                    [p[0] + CAMERA_AHEAD_M + 1, p[1], p[2]],
                    [0, 0, 1],
                    physicsClientId=scene.client,
                )
                for p in poses
            ]
            start = time.perf_counter()
            for view in views:
                scene.render(view, fast=False)
            baseline.append(len(views) / (time.perf_counter() - start))
            start = time.perf_counter()
            for view in views:
                scene.render(view)
            render_only.append(len(views) / (time.perf_counter() - start))
            if other is not None and repeat % 2 == 1:
                other_fps.append(_frames_per_s(other, other_rng, args.steps))
            print(
                f"repeat: {frames_per_s[-1]:.0f} frames/s, {steps_per_s[-1]:.0f} steps/s, "
                f"baseline {baseline[-1]:.0f} frames/s, ratio {frames_per_s[-1] / baseline[-1]:.2f}"
                + (f", {args.compare} {other_fps[-1]:.0f} frames/s" if other is not None else "")
                + f"; {format_busy(busy[-1])}",
                flush=True,
            )
        reset_ms = []
        for k in range(args.resets):
            start = time.perf_counter()
            env.reset(seed=args.seed + 1000 + k)
            reset_ms.append((time.perf_counter() - start) * 1000.0)
    finally:
        env.close()
        if other is not None:
            other.close()
    fps = statistics.median(frames_per_s)
    compared = None
    if other is not None:
        pairs = paired(frames_per_s, other_fps)
        compared = {"scenario": args.compare, "buildings": other.city.n_buildings,
                    "frames_per_s": round(statistics.median(other_fps), 1),
                    "ratio_median_of_pairs": pairs["median"], "ratio_min": pairs["min"], "ratio_max": pairs["max"],
                    "ratios": pairs["ratios"]}
    base = statistics.median(baseline)
    to_baseline = paired(frames_per_s, baseline, digits=2)
    return {
        "scenario": args.scenario,
        "uavs": env.config.n_uavs,
        "buildings": env.city.n_buildings,
        "image_size": env.config.image_size,
        "frames_per_s": round(fps, 1),
        "steps_per_s": round(statistics.median(steps_per_s), 1),
        "render_only_frames_per_s": round(statistics.median(render_only), 1),
        "baseline_frames_per_s": round(base, 1),
        "ratio_to_baseline": to_baseline["median"],
        "ratio_to_baseline_min": to_baseline["min"],
        "ratio_to_baseline_max": to_baseline["max"],
        "cpu_busy": busy,
        "cpu_busy_median": median_busy(busy),
        "reset_ms": round(statistics.median(reset_ms), 2) if reset_ms else None,
        "city_pool": env.config.city_seeds or None,
        "rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "goal_frames_per_s": 250,
        "compare": compared,
    }


def _frames_per_s(env, rng, steps: int) -> float:
    """Camera frames per second of whole world steps under random actions (a repeat of the other scenario)."""
    frames = 0
    start = time.perf_counter()
    for _ in range(steps):
        if not env.agents:
            observations, _ = env.reset()
            frames += len(observations)
        observations, *_ = env.step({a: int(rng.integers(7)) for a in env.agents})
        frames += len(observations)
    return frames / (time.perf_counter() - start)
