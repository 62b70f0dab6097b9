"""`swarm gateway` and `swarm px4-emulator` from the command line, the emulator as its own process."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from swarm.cli import main
from tests.deploy.conftest import FAST_EMULATOR, FAST_GATEWAY, WAIT_S, free_udp_port

ROOT = Path(__file__).resolve().parents[2]


def _toml(path: Path, values: dict) -> Path:
    path.write_text("".join(f"{key} = {value!r}\n" for key, value in values.items()))
    return path


def test_both_verbs_have_help(capsys):
    for verb in ("gateway", "px4-emulator"):
        with pytest.raises(SystemExit) as exit_info:
            main([verb, "--help"])
        assert exit_info.value.code == 0
        assert "--mavlink URL" in capsys.readouterr().out


def test_gateway_verb_flies_the_mavlink_side_and_lands(vehicle, tmp_path, capsys):
    _, port = vehicle(listen=False, **FAST_EMULATOR)
    config = _toml(tmp_path / "gateway.toml", FAST_GATEWAY)
    argv = ["gateway", "--uav", "0", "--mavlink", f"udpin:127.0.0.1:{port}", "--config", str(config)]
    assert main([*argv, "--altitude", "3", "--action-timeout", "0.2", "--land-after", "0.6"]) == 0
    out = capsys.readouterr().out
    assert "MAVLink side only" in out
    assert out.splitlines()[-1] == "gateway 0: landed"


@pytest.mark.parametrize(
    ("flags", "status", "message"),
    [
        (["--connect", "tcp/127.0.0.1:7447"], 2, "--connect and --creds-dir need --run"),
        (["--altitude", "-1"], 2, "mission_altitude_m"),
        (["--sysid", "1", "--compid", "1"], 2, "the autopilot's"),
    ],
)
def test_gateway_verb_refuses_bad_flags(capsys, flags, status, message):
    assert main(["gateway", "--uav", "0", "--mavlink", "udpin:127.0.0.1:1", *flags]) == status
    assert message in capsys.readouterr().err


def test_gateway_verb_with_a_run_needs_the_run_credentials(tmp_path, capsys):
    argv = ["gateway", "--uav", "0", "--mavlink", "udpin:127.0.0.1:1", "--run", "r1", "--creds-dir", str(tmp_path)]
    assert main([*argv, "--connect", "tcp/127.0.0.1:1"]) == 2
    assert "gateway0.json" in capsys.readouterr().err


def test_gateway_verb_reports_a_link_it_cannot_open(capsys):
    assert main(["gateway", "--uav", "0", "--mavlink", "udp:no-port-here"]) == 1
    assert "cannot open the MAVLink link 'udp:no-port-here'" in capsys.readouterr().err


def test_both_verbs_as_processes_speaking_mavlink_2(tmp_path):
    port = free_udp_port()
    emulator_config = _toml(tmp_path / "emulator.toml", {k: v for k, v in FAST_EMULATOR.items() if k != "speed_mps"})
    gateway_config = _toml(tmp_path / "gateway.toml", FAST_GATEWAY)
    # MAVLINK20 makes pymavlink send MAVLink 2 from the first packet, as PX4 does on its links today.
    env = {**os.environ, "MAVLINK20": "1"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    swarm = [sys.executable, "-m", "swarm.cli"]
    emulator_command = [*swarm, "px4-emulator", "--mavlink", f"udpin:127.0.0.1:{port}", "--speed", "40"]
    gateway_command = [*swarm, "gateway", "--uav", "3", "--mavlink", f"udpout:127.0.0.1:{port}"]
    gateway_command += ["--config", str(gateway_config), "--action-timeout", "0.2", "--land-after", "0.6"]
    processes = []
    try:
        emulator = subprocess.Popen(
            [*emulator_command, "--config", str(emulator_config)], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True
        )
        processes.append(emulator)
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(line) for line in emulator.stdout], daemon=True).start()
        assert lines.get(timeout=WAIT_S).startswith(f"ready: px4-emulator 1/1 on udpin:127.0.0.1:{port}")
        # The emulator listens: the gateway speaks first (its heartbeat), then the emulator answers.
        gateway = subprocess.Popen(gateway_command, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
        processes.append(gateway)
        out, _ = gateway.communicate(timeout=WAIT_S)
        assert gateway.returncode == 0, out
        assert out.splitlines()[-1] == "gateway 3: landed"
        emulator.send_signal(signal.SIGTERM)
        assert emulator.wait(timeout=WAIT_S) == 0
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
            process.wait()
            process.stdout.close()


def _gateway_process(port: int, config: Path, *flags: str) -> tuple[subprocess.Popen, queue.Queue[str]]:
    """`swarm gateway` (MAVLink side only) as a process, its stderr lines in a queue."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    command = [sys.executable, "-m", "swarm.cli", "gateway", "--uav", "0", "--mavlink", f"udpin:127.0.0.1:{port}"]
    process = subprocess.Popen(
        [*command, "--config", str(config), *flags], cwd=ROOT, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in process.stderr], daemon=True).start()
    return process, lines


def _wait_line(lines: queue.Queue[str], text: str) -> str:
    while True:
        line = lines.get(timeout=WAIT_S)
        if text in line:
            return line


def test_gateway_verb_lands_on_sigint_and_waits_for_the_disarm(vehicle, tmp_path):
    emulator, port = vehicle(listen=False, **FAST_EMULATOR)
    config = _toml(tmp_path / "gateway.toml", {**FAST_GATEWAY, "land_after_s": 600.0})
    process, lines = _gateway_process(port, config)
    try:
        _wait_line(lines, "in OFFBOARD, following actions")
        process.send_signal(signal.SIGINT)
        out, _ = process.communicate(timeout=WAIT_S)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0
    assert out.splitlines()[-1] == "gateway 0: landed"
    state = emulator.snapshot()
    assert not state.armed and state.position_ned_m[2] == pytest.approx(0.0, abs=0.05)


def test_gateway_verb_second_sigint_stops_at_once(vehicle, tmp_path):
    emulator, port = vehicle(listen=False, **{**FAST_EMULATOR, "land_mps": 0.2})  # 5 m at 0.2 m/s: 25 s to land
    config = _toml(tmp_path / "gateway.toml", {**FAST_GATEWAY, "land_after_s": 600.0})
    process, lines = _gateway_process(port, config)
    try:
        _wait_line(lines, "in OFFBOARD, following actions")
        process.send_signal(signal.SIGINT)
        _wait_line(lines, "NAV_LAND accepted")
        process.send_signal(signal.SIGINT)
        out, _ = process.communicate(timeout=WAIT_S)
    finally:
        if process.poll() is None:
            process.kill()
    assert out.splitlines()[-1] == "gateway 0: stopped"
    state = emulator.snapshot()
    assert state.armed and state.position_ned_m[2] < -1.0  # still descending in AUTO.LAND when the gateway left
