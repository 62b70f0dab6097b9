"""`swarm train`, `swarm eval`, `swarm plot` from the command line, and their errors on bad input."""

from __future__ import annotations

import json
import shutil

import pytest

from swarm.cli import main

TINY = [
    "--scenario", "tiny", "--steps", "80", "--log-every", "40", "--no-progress",
]  # fmt: skip


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two short tiny runs, C51-Duel and DQN, trained through the CLI."""
    root = tmp_path_factory.mktemp("runs")
    settings = root / "small.toml"
    settings.write_text("buffer_size = 200\nbatch_size = 8\nlearning_starts = 20\ntrain_every = 4\n")
    for algo in ("c51-duel", "dqn"):
        assert main(["train", "--algo", algo, "--out", str(root / algo), "--config", str(settings), *TINY]) == 0
    return root


def error_of(capsys, argv) -> str:
    assert main(argv) == 2
    return capsys.readouterr().err


def test_train_writes_a_run(runs, capsys):
    run = runs / "c51-duel"
    assert {p.name for p in run.iterdir()} >= {"config.toml", "metrics.csv", "checkpoint.json", "checkpoints", "replay"}
    text = (run / "config.toml").read_text()
    assert 'algo = "c51-duel"' in text and "batch_size = 8" in text and 'scenario = "tiny"' in text
    assert len((run / "metrics.csv").read_text().splitlines()) == 3


def test_resume_extends_a_run(runs, capsys, tmp_path):
    run = tmp_path / "extended"
    shutil.copytree(runs / "dqn", run)
    assert main(["train", "--resume", str(run), "--steps", "120", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 120
    assert [line.split(",")[0] for line in (run / "metrics.csv").read_text().splitlines()] == [
        "step",
        "40",
        "80",
        "120",
    ]


def test_eval_json_and_text(runs, capsys):
    assert main(["eval", str(runs / "c51-duel"), "--episodes", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["episodes"] == 3 and 0.0 <= result["success_rate"] <= 1.0
    low, high = result["success_ci95"]
    assert 0.0 <= low <= result["success_rate"] <= high <= 1.0
    assert sum(result["outcomes"].values()) == 3
    assert main(["eval", str(runs / "dqn"), "--episodes", "2", "--seed", "5"]) == 0
    out = capsys.readouterr().out
    assert (
        "success rate:" in out and "95% interval" in out and "collisions by kind:" in out and "mean path length:" in out
    )


def test_plot(runs, tmp_path, capsys):
    out = tmp_path / "fig" / "curves.png"
    assert main(["plot", str(runs / "c51-duel"), str(runs / "dqn"), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    labelled = tmp_path / "fig" / "labelled.png"
    argv = ["plot", str(runs / "c51-duel"), str(runs / "dqn"), "--out", str(labelled), "--title", "T"]
    assert main([*argv, "--label", "C51-Duel-IP", "--label", "DQN-IP"]) == 0
    assert labelled.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main([*argv, "--label", "only one"]) == 2
    assert "1 labels for 2 runs" in capsys.readouterr().err


def test_unknown_algo_or_preset(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--algo", "rainbow", "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2 and "invalid choice: 'rainbow'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--preset", "gpu", "--out", str(tmp_path / "x")])
    assert "invalid choice: 'gpu'" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('algo = "rainbow"\n')
    assert "algo = 'rainbow' is not known" in error_of(
        capsys, ["train", "--out", str(tmp_path / "x"), "--config", str(bad)]
    )
    bad.write_text("gamma = 3\n")
    assert "gamma = 3 is out of range" in error_of(
        capsys, ["train", "--out", str(tmp_path / "x"), "--config", str(bad)]
    )
    assert not (tmp_path / "x").exists()


def test_folder_that_is_not_a_run(capsys, tmp_path):
    assert "is not a run folder: it does not exist" in error_of(capsys, ["eval", str(tmp_path / "nothing")])
    (tmp_path / "empty").mkdir()
    assert "is not a run folder" in error_of(capsys, ["eval", str(tmp_path / "empty")])
    assert "is not a run folder" in error_of(capsys, ["train", "--resume", str(tmp_path / "empty")])
    assert "is not a run folder" in error_of(
        capsys, ["plot", str(tmp_path / "empty"), "--out", str(tmp_path / "f.png")]
    )


def test_new_run_into_an_existing_run_is_refused(runs, capsys):
    argv = ["train", "--algo", "dqn", "--out", str(runs / "dqn"), *TINY]
    assert "already holds a run" in error_of(capsys, argv)


def test_checkpoint_from_another_algo(runs, capsys, tmp_path):
    mixed = tmp_path / "mixed"
    shutil.copytree(runs / "c51-duel", mixed)
    ours = json.loads((mixed / "checkpoint.json").read_text())["learners"][0]
    theirs = json.loads((runs / "dqn" / "checkpoint.json").read_text())["learners"][0]
    shutil.copy(runs / "dqn" / theirs, mixed / ours)
    message = "was written by algo 'dqn', but this run uses 'c51-duel'"
    assert message in error_of(capsys, ["eval", str(mixed), "--episodes", "1"])
    assert message in error_of(capsys, ["train", "--resume", str(mixed), "--no-progress"])
    # Asking to resume a run as another algo names the conflict too.
    assert "has algo = 'c51-duel', not 'dqn'" in error_of(
        capsys, ["train", "--resume", str(runs / "c51-duel"), "--algo", "dqn"]
    )


def test_truncated_checkpoint_files(runs, capsys, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(runs / "c51-duel", broken)
    record = json.loads((broken / "checkpoint.json").read_text())
    learner_file = broken / record["learners"][0]
    learner_file.write_bytes(learner_file.read_bytes()[:5000])
    err = error_of(capsys, ["eval", str(broken), "--episodes", "1"])
    assert f"checkpoint {learner_file} is truncated or corrupt" in err
    text = (broken / "checkpoint.json").read_text()
    (broken / "checkpoint.json").write_text(text[: len(text) // 2])
    assert "checkpoint.json is truncated or corrupt" in error_of(capsys, ["eval", str(broken)])

    segment_run = tmp_path / "segment"
    shutil.copytree(runs / "c51-duel", segment_run)
    segment = sorted((segment_run / "replay" / "learner_0").iterdir())[0]
    segment.write_bytes(segment.read_bytes()[:50])
    assert "is truncated or corrupt" in error_of(capsys, ["train", "--resume", str(segment_run), "--no-progress"])
