"""`swarm launch --tls`: a fly session whose every link is mutual TLS (the world's router listens on tls/ only, so
each process that flew, recorded or watched connected with its own certificate), with the run's CA and certificates
generated into OUT/creds/tls/ for their owner alone; a plain --listen with --tls is refused before anything starts."""

from __future__ import annotations

import re
import stat
import subprocess
import sys

import pytest

from swarm.fabric.tls import check_files, role_files
from swarm.recording.inspection import inspect_recording
from tests.agents.test_fly_cli import fly, moving_policy
from tests.agents.test_launch_cli import gone, pids_in


@pytest.mark.parametrize(
    ("flags", "hub", "processes"),
    [((), r"world \(pid \d+\): ready: world router", 3),
     (("--router",), r"router \(pid \d+\): ready: swarm router", 4)],
    ids=["one-hop", "separate-router"],
)
def test_a_tls_fly_session_runs_end_to_end(tmp_path, flags, hub, processes):
    policies = moving_policy(tmp_path / "policies")
    done = fly(tmp_path, "--policy-dir", str(policies), "--episodes", "2", "--tls", *flags)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out
    pids = pids_in(out)
    # The world (the run's router) or the router and the world (its client), the recorder, the agent.
    assert len(pids) == processes and all(gone(pid) for pid in pids)
    assert re.search(rf"{hub} run=flycli listen=tls/127\.0\.0\.1:\d+ ", out), out
    assert "launch: 2 episodes" in out
    assert len(re.findall(r"^episode \d+: (success|failure) in \d+ steps", out, re.MULTILINE)) == 2
    found = inspect_recording(tmp_path / "run" / "session.mcap")  # the recorder connected over TLS too
    assert found.finished and len(found.ended_episodes) == 2

    folder = tmp_path / "run" / "creds" / "tls"
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    files = [p for p in folder.iterdir() if p.suffix in (".pem", ".key")]
    assert {p.name for p in files} >= {"ca.pem", "ca.key", "router.pem", "router.key", "uav0.pem", "uav0.key",
                                       "recorder.pem", "recorder.key", "world.pem", "world.key"}
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in files)
    for role in ("uav0", "recorder", "world"):
        check_files(role_files(tmp_path / "run" / "creds", role), "flycli")


def test_tls_with_a_plain_listen_endpoint_is_refused_before_anything_starts(tmp_path):
    command = [sys.executable, "-m", "swarm.cli", "launch", "--scenario", "tiny", "--agents", "1", "--mode", "fly",
               "--tls", "--listen", "tcp/0.0.0.0:7447", "--out", str(tmp_path / "run")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip() == ("swarm launch: error: --tls: --listen tcp/0.0.0.0:7447 is not a TLS endpoint: "
                                   "give tls/0.0.0.0:7447")
    assert "(pid" not in done.stdout and not (tmp_path / "run").exists()
