"""swarm bench scale: the scenarios of 6 and 12 UAVs, and one short run of the benchmark's whole path."""

from __future__ import annotations

import argparse
import itertools
import math
import os
from pathlib import Path

import numpy as np
import pytest

from bench import scale
from world import load_scenario, make_env


def scale_root() -> Path:
    return Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(("name", "uavs"), [("s1-n6", 6), ("s1-n12", 12)])
def test_the_larger_swarms_fly_s1s_city_from_distinct_starts_that_never_overlap(name, uavs):
    config, s1 = load_scenario(name), load_scenario("s1")
    assert config.n_uavs == uavs and config.city_seed == s1.city_seed and config.city_size_m == s1.city_size_m
    assert config.starts[:3] == s1.starts  # s1's three UAVs start where they do in s1
    assert len(set(config.starts)) == uavs
    # Apart by more than two UAVs' radii wherever the jitter puts them.
    least = 2.0 * (config.uav_radius_m + math.sqrt(2.0) * config.start_jitter_m)
    for a, b in itertools.combinations(config.starts, 2):
        assert math.dist(a, b) > least
    env = make_env(name)  # checks every start against the city's buildings and edge
    try:
        for seed in (0, 1):
            observations, _ = env.reset(seed=seed)
            assert sorted(observations) == sorted(f"uav_{i}" for i in range(uavs))
            gaps = [np.linalg.norm(p - q) for p, q in itertools.combinations(env.positions, 2)]
            assert min(gaps) > 2.0 * config.uav_radius_m
    finally:
        env.close()


def test_world_show_draws_the_twelve_uav_scenario(tmp_path):
    from swarm.cli import main

    assert main(["world", "show", "--scenario", "s1-n12", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "s1-n12_map.png").stat().st_size > 0
    assert len(list(tmp_path.glob("s1-n12_uav_*_view.png"))) == 12


def test_memory_is_read_from_proc_and_pss_is_below_rss():
    mine = scale.memory(os.getpid())
    assert 0 < mine["uss_mb"] <= mine["pss_mb"] < mine["rss_mb"]  # this process shares libc's pages at least
    with pytest.raises(OSError):
        scale.memory(2**22 + 1)  # above the kernel's largest pid: no such process


def test_a_short_scale_run_measures_every_size_and_prints_a_table_json_figures_and_a_plot(tmp_path, capsys):
    # s1's city with two UAVs, from a file as a user would write one; s1 itself has three.
    two = tmp_path / "s1-n2.toml"
    two.write_text((scale_root() / "world" / "scenarios" / "s1.toml").read_text().replace(
        'scenario = "s1"', 'scenario = "s1-n2"').replace(", [8.0, 180.0, 10.0]]", "]"))
    assert load_scenario(str(two)).n_uavs == 2
    args = argparse.Namespace(scenarios=f"s1,{two}", repeats=1, steps=150, world_steps=20, warmup_steps=5, seed=0,
                              router=False, lockstep_timeout_s=10.0, no_lockstep=False,
                              plot=tmp_path / "scaling.png", out=tmp_path / "runs")
    figures = scale.run(args)
    assert figures["scenarios"] == [str(two), "s1"] and figures["uavs"] == [2, 3]  # sorted by the swarm's size
    assert figures["router_process"] == "the world process, its own router (one hop)"
    assert figures["world_frames_ratio_of"] == "3 UAVs over 2" and figures["world_frames_ratio"] > 0
    assert figures["world_frames_cpu_ratio"] > 0 and len(figures["world_frames_cpu_ratios"]) == 1
    for row in figures["rows"]:
        assert row["repeats"] == 1
        for key in ("world_frames_per_s", "world_frames_per_cpu_s", "world_steps_per_s", "lockstep_steps_per_s",
                    "lockstep_frames_per_s", "router_cpu", "world_cpu"):
            assert set(row[key]) == {"median", "min", "max"} and row[key]["median"] > 0, key
        pss, rss = row["agent_pss_mb"], row["agent_rss_mb"]
        assert 0 < pss["min"] <= pss["max"] < rss["min"]  # every agent's PSS, each below its RSS
        assert row["agent_uss_mb"]["min"] > 0 and row["world_pss_mb"]["median"] > 0
        assert row["missed_actions"]["max"] == 0
    assert figures["agent_pss_mb_max"] == max(r["agent_pss_mb"]["max"] for r in figures["rows"])
    assert (tmp_path / "scaling.png").stat().st_size > 0
    printed = capsys.readouterr()
    assert "lockstep steps/s" in printed.out and "s1" in printed.out
    assert "repeat 0 s1 (3 UAVs)" in printed.err and f"repeat 0 {two} (2 UAVs)" in printed.err
    # The session logs are kept under --out, one folder per scenario and repeat.
    assert (tmp_path / "runs" / "s1-0" / "logs" / "world.log").exists()
    assert (tmp_path / "runs" / "0-s1-n2-0" / "logs" / "world.log").exists()
