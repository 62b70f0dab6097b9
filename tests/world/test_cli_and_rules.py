"""`swarm world` from the command line, and the folder's rules: no torch, every PyBullet call names its client."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import cv2

from swarm.cli import main

WORLD = Path(__file__).resolve().parents[2] / "world"


def test_world_list_names_every_scenario(capsys):
    assert main(["world", "list"]) == 0
    out = capsys.readouterr().out
    for name in ("s1", "s2", "tiny"):
        assert any(line.startswith(name) for line in out.splitlines())


def test_world_show_writes_the_map_and_each_view(tmp_path, capsys):
    assert main(["world", "show", "--scenario", "s2", "--out", str(tmp_path)]) == 0
    printed = [Path(line) for line in capsys.readouterr().out.split()]
    names = sorted(p.name for p in printed)
    assert names == sorted(
        ["s2_map.png", "s2_uav_0_view.png", "s2_uav_1_view.png", "s2_uav_2_view.png", "s2_views_x4.png"]
    )
    for path in printed:
        image = cv2.imread(str(path))
        assert image is not None and image.std() > 5
    assert cv2.imread(str(tmp_path / "s2_uav_0_view.png")).shape == (84, 84, 3)
    assert cv2.imread(str(tmp_path / "s2_map.png")).shape[0] > 400


def test_world_show_unknown_scenario_is_a_clear_error(tmp_path, capsys):
    assert main(["world", "show", "--scenario", "nowhere", "--out", str(tmp_path)]) == 2
    assert "unknown scenario 'nowhere'" in capsys.readouterr().err


def test_world_imports_no_torch():
    code = "import sys, world, world.show, world.env; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
    for path in WORLD.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                assert all(not a.name.startswith("torch") for a in node.names), path
            if isinstance(node, ast.ImportFrom):
                assert not (node.module or "").startswith("torch"), path


def test_every_pybullet_call_names_its_physics_client():
    free = {"connect", "ER_TINY_RENDERER", "ER_BULLET_HARDWARE_OPENGL", "ER_NO_SEGMENTATION_MASK"}
    calls = 0
    for path in WORLD.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id == "pb"
                and node.func.attr not in free
            ):
                calls += 1
                keywords = {k.arg for k in node.keywords}
                assert "physicsClientId" in keywords, f"{path.name}:{node.lineno} pb.{node.func.attr}"
    assert calls >= 8
