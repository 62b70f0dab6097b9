"""Trained policies shipped with the package: one folder per scenario, one exported policy per UAV.

``<scenario>/uav<i>.pt`` is the TorchScript greedy policy of UAV i (written by ``swarm export`` from the
learner checkpoint of a C51-Duel-IP run; its Q-values are bit-identical to the checkpoint's), and
``<scenario>/manifest.json`` says which run, how many training steps and what its evaluation measured.
``swarm launch --mode fly`` flies these when no ``--policy-dir`` is given.
A file may carry its UAV's flight level (``climb_steps`` in its metadata, ``training.levels``), as the
``generalist`` ones do; every flier of it keeps to it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def shipped_scenarios() -> list[str]:
    """Scenarios with a shipped policy folder (a manifest and one policy per UAV)."""
    return sorted(p.parent.name for p in HERE.glob("*/manifest.json"))


def policy_dir(scenario: str) -> Path:
    """The shipped policy folder of ``scenario``, or a clear error naming the scenarios that have one."""
    folder = HERE / str(scenario)
    if not (folder / "manifest.json").is_file():
        have = ", ".join(shipped_scenarios()) or "none"
        raise FileNotFoundError(
            f"no shipped policies for scenario {scenario!r} (shipped: {have}); train them with `swarm train` and "
            "export them with `swarm export`, then pass --policy-dir"
        )
    return folder


def manifest(scenario: str) -> dict[str, Any]:
    """The manifest of a scenario's shipped policies (provenance and evaluation)."""
    return json.loads((policy_dir(scenario) / "manifest.json").read_text())


def policy_files(scenario: str) -> list[Path]:
    """The shipped policy of each UAV of ``scenario``, in UAV order."""
    folder = policy_dir(scenario)
    files = [folder / name for name in manifest(scenario)["policies"]]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(f"shipped policy files missing: {', '.join(missing)}")
    return files


__all__ = ["shipped_scenarios", "policy_dir", "manifest", "policy_files"]
