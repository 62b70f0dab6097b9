"""PyBullet's build-time banner does not reach stderr; what is written to stderr afterwards still does."""

from __future__ import annotations

import subprocess
import sys


def test_importing_the_world_prints_no_pybullet_banner():
    code = (
        "import os, sys\n"
        "from world import make_env\n"
        "make_env('tiny').reset(seed=0)\n"
        "import pybullet\n"
        "sys.stderr.write('after the import\\n'); sys.stderr.flush()\n"
        "os.write(2, b'fd 2 is back\\n')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "pybullet build time" not in done.stderr + done.stdout
    assert "after the import" in done.stderr and "fd 2 is back" in done.stderr


def test_swarm_commands_print_no_pybullet_banner():
    done = subprocess.run([sys.executable, "-m", "swarm.cli", "world", "list"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "tiny" in done.stdout and "pybullet build time" not in done.stderr
