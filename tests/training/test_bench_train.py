"""`swarm bench train`: the three ways of training measured in one run, with their ratios."""

from __future__ import annotations

import json

import pytest

from swarm.cli import main


def test_bench_train_measures_serial_pipelined_and_distributed(capsys):
    # 500 steps: the distributed rate is read from the world's status, sent every 0.5 s; it needs two.
    argv = ["bench", "train", "--scenario", "tiny", "--steps", "500", "--learning-starts", "30", "--repeats", "1",
            "--pair", "--json"]
    assert main(argv) == 0
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rates = {kind: figures[f"{kind}_steps_per_s"] for kind in ("serial", "pipelined", "distributed")}
    assert all(rate > 0 for rate in rates.values()), rates
    for kind in ("pipelined", "distributed"):
        assert abs(figures[f"{kind}_ratio"] - rates[kind] / rates["serial"]) < 0.01 * figures[f"{kind}_ratio"] + 0.01
    assert figures["update_lag"] == 2 and figures["scenario"] == "tiny"
    # --pair: two serial trainers at once, and the two cores' ceiling they give
    assert figures["serial_pair_steps_per_s"] > 0 and figures["order"][0][:2] == ["serial", "serial_pair"]
    expected = 2 * figures["rates"]["serial_pair"][0] / figures["rates"]["serial"][0]
    assert abs(figures["two_core_ceiling"] - expected) < 0.01 * expected + 0.01
    assert figures["two_core_ceilings"] == [figures["two_core_ceiling"]]


def test_bench_train_refuses_bad_settings(capsys):
    assert main(["bench", "train", "--update-lag", "0"]) == 2
    err = capsys.readouterr().err
    assert "--update-lag >= 1" in err and err.count("\n") == 1


def test_bench_train_names_an_arm_per_priority_and_render_workers(capsys):
    from bench.train import arms_of

    assert arms_of(("normal",), (0,)) == {"serial": ("serial", None, 0), "pipelined": ("pipelined", "normal", 0),
                                          "distributed": ("distributed", "normal", 0)}
    arms = arms_of(("normal", "idle"), (0, 1))
    assert list(arms) == ["serial", "pipelined_normal", "distributed_normal_rw0", "distributed_normal_rw1",
                          "pipelined_idle", "distributed_idle_rw0", "distributed_idle_rw1"]
    assert arms["distributed_idle_rw1"] == ("distributed", "idle", 1)
    for bad in ("1,1", "17", "x"):
        with pytest.raises(SystemExit) as stop:
            main(["bench", "train", "--render-workers", bad])
        assert stop.value.code == 2 and "counts in 0..16" in capsys.readouterr().err
    assert main(["bench", "train", "--world-restarts", "-1"]) == 2
    assert "--world-restarts must be >= 0" in capsys.readouterr().err
