"""A policy manifest's config says the steps the policies were trained for: a resumed run's too, and the shipped
ones'."""

from __future__ import annotations

import json

import pytest

from agents.policies import policy_dir
from swarm.cli import main


@pytest.mark.parametrize("scenario", ["s1", "s2"])
def test_shipped_manifests_agree_on_the_steps(scenario):
    manifest = json.loads((policy_dir(scenario) / "manifest.json").read_text())
    assert manifest["config"]["steps"] == manifest["steps"]


def test_a_resumed_runs_manifest_has_the_steps_trained(tmp_path, capsys):
    settings = tmp_path / "small.toml"
    settings.write_text("buffer_size = 64\nbatch_size = 8\nlearning_starts = 4\n")
    run = tmp_path / "run"
    base = ["--log-every", "10", "--no-progress"]
    new = ["train", "--scenario", "tiny", "--steps", "10", "--config", str(settings), "--out", str(run)]
    assert main([*new, *base]) == 0
    assert main(["train", "--resume", str(run), "--steps", "20", *base]) == 0
    assert main(["export", str(run), "--all", str(tmp_path / "policies")]) == 0
    manifest = json.loads((tmp_path / "policies" / "manifest.json").read_text())
    assert manifest["steps"] == 20 and manifest["config"]["steps"] == 20
