"""The layout by job: which package may import which, and one definition of the action set.

Imports are read from the source (module level and inside functions alike), so a lazy import counts.
Run ``python -m tests.test_layout`` to print the package import graph.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIRST_PARTY = ("world", "training", "agents", "deploy", "bench", "swarm")


def package_of(module: str) -> str | None:
    """The layout's node of a dotted module name: swarm.fabric, swarm.recording, swarm.view, or swarm.commands for
    the rest."""
    parts = module.split(".")
    if parts[0] not in FIRST_PARTY:
        return None
    if parts[0] != "swarm":
        return parts[0]
    if len(parts) > 1 and parts[1] in ("fabric", "recording", "view"):
        return f"swarm.{parts[1]}"
    if len(parts) == 1:
        return "swarm"  # the package root: only its version string
    if parts[1] in ("launcher", "processes"):
        return "swarm.launcher"  # starting and supervising a run's processes
    return "swarm.commands"  # the CLI and its commands


def source_files() -> dict[str, list[Path]]:
    files: dict[str, list[Path]] = {}
    for top in FIRST_PARTY:
        for path in sorted((ROOT / top).rglob("*.py")):
            module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            node = package_of(module.removesuffix(".__init__"))
            files.setdefault(node, []).append(path)
    return files


def is_module(module: str) -> bool:
    if "." not in module or module.split(".")[0] not in FIRST_PARTY:
        return False
    path = ROOT.joinpath(*module.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imported_modules(path: Path) -> set[str]:
    found: set[str] = set()
    text = path.read_text(encoding="utf-8")
    dynamic = "importlib" in text  # a module name in a string is an import only where importlib loads it
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            # `from swarm.fabric import codec` imports the submodule swarm.fabric.codec
            found.update(f"{node.module}.{alias.name}" for alias in node.names
                         if is_module(f"{node.module}.{alias.name}"))
        elif dynamic and isinstance(node, ast.Constant) and isinstance(node.value, str) and is_module(node.value):
            # a module imported by name (importlib.import_module), e.g. the CLI's table of benchmarks
            found.add(node.value)
    return found


def import_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for node, paths in source_files().items():
        edges = graph.setdefault(node, set())
        for path in paths:
            for module in imported_modules(path):
                target = package_of(module)
                if target is not None and target != node:
                    edges.add(target)
    # the package root holds only the version string, which every part may read
    for edges in graph.values():
        edges.discard("swarm")
    graph.pop("swarm", None)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_package_import_graph_has_no_cycle():
    graph = import_graph()
    assert {"world", "training", "agents", "deploy", "bench", "swarm.fabric", "swarm.recording",
            "swarm.launcher", "swarm.commands"} <= set(graph)
    assert "bench" in graph["swarm.commands"]  # imported by name: the dynamic imports are seen
    assert find_cycle(graph) is None, f"import cycle: {' -> '.join(find_cycle(graph))}"


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_fabric_imports_no_other_package_and_the_processes_only_the_fabric_of_swarm():
    graph = import_graph()
    assert graph["swarm.fabric"] == set(), graph["swarm.fabric"]
    assert graph["world"] <= {"swarm.fabric"}, graph["world"]
    for package in ("agents", "deploy", "training"):
        assert not graph[package] & {"swarm.recording", "swarm.launcher", "swarm.commands"}, (package, graph[package])
    assert not graph["swarm.recording"] & {"swarm.launcher", "swarm.commands"}
    assert graph["swarm.view"] <= {"swarm", "swarm.fabric", "swarm.recording", "world"}, graph["swarm.view"]


def test_the_action_set_is_defined_once():
    definition = re.compile(r"^\s*(ACTION_NAMES|N_ACTIONS|NUM_ACTIONS|ACTION_COUNT|HOVER)\s*=", re.MULTILINE)
    moves = re.compile(r"\(0, 0, v\)|\[0, 0, v\]|\(h, 0, 0\)|\[h, 0, 0\]")
    names = re.compile(r"\"up\", \"down\", \"front\"")
    where: dict[str, list[str]] = {"definition": [], "moves": [], "names": []}
    for paths in source_files().values():
        for path in paths:
            text = path.read_text(encoding="utf-8")
            rel = str(path.relative_to(ROOT))
            where["definition"] += [f"{rel}:{m.group(1)}" for m in definition.finditer(text)]
            where["moves"] += [rel] if moves.search(text) else []
            where["names"] += [rel] if names.search(text) else []
    assert sorted(where["definition"]) == [
        "swarm/fabric/actions.py:ACTION_NAMES",
        "swarm/fabric/actions.py:HOVER",
        "swarm/fabric/actions.py:N_ACTIONS",
    ], where["definition"]
    assert where["moves"] == [], where["moves"]  # moves come from ACTION_AXES only
    assert where["names"] == ["swarm/fabric/actions.py"], where["names"]


def test_the_action_set_is_the_one_the_world_the_gateway_and_the_learners_use():
    from deploy import gateway, gateway_config
    from swarm.fabric import actions, codec
    from training import networks
    from world import motion
    from world.config import WorldConfig

    config = WorldConfig()
    deltas = motion.action_deltas(config)
    assert deltas.shape == (actions.N_ACTIONS, 3)
    assert [tuple(row) for row in deltas] == list(gateway_config.action_deltas_world(config.step_horizontal_m,
                                                                              config.step_vertical_m))
    assert actions.ACTION_NAMES[actions.HOVER] == "hover" and not deltas[actions.HOVER].any()
    assert deltas[actions.ACTION_NAMES.index("front")][0] == config.step_horizontal_m
    assert networks.QNetwork("c51-duel").num_actions == actions.N_ACTIONS
    assert codec.decode_action(codec.encode_action(codec.Action("r", 1, 0, 0, 0, actions.N_ACTIONS - 1))).action == 6
    assert gateway.ACTION_NAMES is actions.ACTION_NAMES


if __name__ == "__main__":
    for node, edges in sorted(import_graph().items()):
        print(f"{node:16} -> {', '.join(sorted(edges)) or '(nothing of the project)'}")
