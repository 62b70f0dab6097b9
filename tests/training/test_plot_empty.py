"""`swarm plot` says so when a run has no metrics row yet (it ran fewer steps than log_every)."""

from __future__ import annotations

from swarm.cli import main


def test_plot_of_a_run_shorter_than_log_every_says_its_curves_are_empty(tmp_path, capsys):
    settings = tmp_path / "small.toml"
    settings.write_text("buffer_size = 200\nbatch_size = 8\nlearning_starts = 20\n")
    short, logged = tmp_path / "short", tmp_path / "logged"
    base = ["train", "--scenario", "tiny", "--steps", "30", "--config", str(settings), "--no-progress"]
    assert main([*base, "--out", str(short)]) == 0
    assert main([*base, "--out", str(logged), "--log-every", "15"]) == 0
    assert (short / "metrics.csv").read_text().count("\n") <= 1  # the header at most
    capsys.readouterr()
    assert main(["plot", str(short), str(logged), "--out", str(tmp_path / "curves.png")]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "no metrics rows" in line]
    assert len(lines) == 1
    assert lines[0].startswith(str(short)) and "every 5000 steps (log_every)" in lines[0] and "step 30" in lines[0]
    assert (tmp_path / "curves.png").exists()
