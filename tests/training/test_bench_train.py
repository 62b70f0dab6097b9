"""`swarm bench train`: the three ways of training measured in one run, with their ratios."""

from __future__ import annotations

import json

from swarm.cli import main


def test_bench_train_measures_serial_pipelined_and_distributed(capsys):
    # 500 steps: the distributed rate is read from the world's status, sent every 0.5 s; it needs two.
    argv = ["bench", "train", "--scenario", "tiny", "--steps", "500", "--learning-starts", "30", "--repeats", "1",
            "--json"]
    assert main(argv) == 0
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rates = {kind: figures[f"{kind}_steps_per_s"] for kind in ("serial", "pipelined", "distributed")}
    assert all(rate > 0 for rate in rates.values()), rates
    for kind in ("pipelined", "distributed"):
        assert abs(figures[f"{kind}_ratio"] - rates[kind] / rates["serial"]) < 0.01 * figures[f"{kind}_ratio"] + 0.01
    assert figures["update_lag"] == 2 and figures["scenario"] == "tiny"


def test_bench_train_refuses_bad_settings(capsys):
    assert main(["bench", "train", "--update-lag", "0"]) == 2
    err = capsys.readouterr().err
    assert "--update-lag >= 1" in err and err.count("\n") == 1
