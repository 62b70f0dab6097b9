"""A short `swarm bench chaos`: a training session with agents SIGKILLed, the recorder killed, one agent's key
flooded and the world SIGKILLed twice, then the exactly-once invariants checked (no wall-clock figure is
asserted)."""

from __future__ import annotations

import argparse

from bench import chaos


def test_a_short_chaos_session_keeps_every_invariant(tmp_path):
    parser = argparse.ArgumentParser()
    chaos.add_arguments(parser)
    args = parser.parse_args(
        ["--scenario", "tiny", "--kills", "2", "--window-s", "2", "--rounds", "1", "--flood-rate", "1000",
         "--buffer-size", "5000", "--warmup-steps", "60", "--checkpoint-every", "50", "--train-every", "50",
         "--world-kills", "2", "--out", str(tmp_path)]
    )
    figures = chaos.run(args)
    assert figures["crashes"] == 0, figures["crash_details"]
    assert figures["kills"] == 2 and figures["restarts"] == 2 and figures["recorder_kills"] == 1
    assert figures["world_kills"] == 2 and figures["world_restarts"] == 2
    assert figures["duplicates"] == 0
    assert figures["lost_steps"] == 0  # none since the world kills began, though the world died twice
    assert figures["wrong_actions"] == 0 and figures["actions_checked"] > 100
    assert figures["actions_unverified"] == 0  # the world's trace covers every step
    assert figures["recording_drops"] == 0
    assert figures["violations"] == 0
    # The flood reached the world and was dropped there (garbage by the intake, far steps by the action box).
    assert figures["flood_sent"]["valid"] > 0 and figures["flood_sent"]["garbage"] > 0
    assert figures["world_dropped"] >= figures["flood_sent"]["garbage"]
    assert figures["future_actions_dropped"] + figures["late_actions"] > 0
