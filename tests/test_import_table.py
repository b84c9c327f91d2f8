"""DESIGN.md's import table, enforced: each package imports only what it may, no project module
imports another in a cycle (imports inside functions count), and no package reads another's private
attributes."""

import ast
import importlib.util
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "sim", "learn", "safety", "deploy", "harness", "tools")
THIRD_PARTY = {
    "numpy",
    "casadi",
    "mujoco",
    "dm_control",
    "dm_env",
    "torch",
    "onnx",
    "onnxruntime",
    "osqp",
    "ruckig",
    "can",
    "canopen",
    "cantools",
    "gymnasium",
    "matplotlib",
    "imageio",
    "tensorboard",
    "cpprb",
    "tyro",
    "rich",
    "jsonschema",
    "yaml",
    "scipy",
    "ray",
    "stable_baselines3",
}
# What each package may import beyond the standard library. jsonschema/yaml read scenario files at
# the boundary of core; dm_env is dm_control's own spec package; rendering and plotting are sim's.
ALLOWED = {
    # ruckig: the jerk-limited command path that the task and the safety layer share (core.smoothing).
    "core": {"core", "numpy", "casadi", "ruckig", "jsonschema", "yaml"},
    "sim": {
        "core",
        "sim",
        "numpy",
        "mujoco",
        "dm_control",
        "dm_env",
        "gymnasium",
        "imageio",
        "canopen",
        "can",
    },
    # scipy.stats: McNemar's exact test on paired evaluations (learn.compare).
    "learn": {
        "core",
        "sim",
        "learn",
        "numpy",
        "torch",
        "onnx",
        "onnxruntime",
        "tensorboard",
        "matplotlib",
        "scipy",
    },
    "safety": {"core", "safety", "numpy", "casadi", "osqp", "ruckig", "scipy"},  # scipy.sparse: OSQP's input
    "deploy": {"core", "safety", "deploy", "numpy", "onnxruntime", "can", "canopen"},
    # The harness joins the stages to check them; of learn it takes the loaders and the evaluation.
    "harness": {
        "core",
        "sim",
        "safety",
        "deploy",
        "learn",
        "harness",
        "numpy",
        "matplotlib",
        "yaml",
        "can",
        "canopen",
        "ray",
    },
}
PRIVATE_ACCESS_ALLOWED = {
    "os._exit",
    "torch._foreach_mul_",
    "torch._foreach_add_",
    "model._address",  # mujoco's MjModel and MjData: the raw struct pointers, for sim/drive_plan.py's C loop
    "data._address",
}
"""Private names of the standard library and third parties the project calls on purpose."""


def _project_module(name: str) -> str | None:
    """`hotstick.core.robot` -> `core.robot`; None for a name outside the project."""
    parts = name.split(".")
    if parts[0] == "hotstick" and len(parts) > 1 and parts[1] in PACKAGES:
        return ".".join(parts[1:])
    return None


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for f in (ROOT / package).rglob("*.py"):
            rel = f.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def _imports(path: Path) -> tuple[set[str], set[str]]:
    """(top-level third-party and project package names, project modules) that `path` imports
    anywhere in the file, inside functions too."""
    tree = ast.parse(path.read_text())
    names, modules = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            mod = _project_module(t)
            if mod is not None:
                names.add(mod.split(".")[0])
                modules.add(mod)
            elif t.split(".")[0] in THIRD_PARTY:
                names.add(t.split(".")[0])
    return names, modules


def test_project_names_are_imported_under_hotstick():
    bare = []
    for mod, f in _modules().items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                if node.module.split(".")[0] in PACKAGES:
                    bare.append(f"{mod}: from {node.module}")
            elif isinstance(node, ast.Import):
                bare += [f"{mod}: import {a.name}" for a in node.names if a.name.split(".")[0] in PACKAGES]
    assert not bare, f"imports of the bare folder names (installed, only hotstick.* exists): {bare}"


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_follow_the_table(package):
    bad = {}
    for f in (ROOT / package).rglob("*.py"):
        extra = _imports(f)[0] - ALLOWED[package]
        if extra:
            bad[str(f.relative_to(ROOT))] = sorted(extra)
    assert not bad, f"imports outside DESIGN.md's table: {bad}"


def test_deploy_never_imports_the_training_stack():
    for f in (ROOT / "deploy").rglob("*.py"):
        assert not _imports(f)[0] & {"torch", "mujoco", "dm_control"}, f


def _import_graph() -> dict[str, set[str]]:
    modules = _modules()
    graph = defaultdict(set)
    for mod, f in modules.items():
        for target in _imports(f)[1]:
            # `from hotstick.core import cia402` names a module; `from hotstick.core.robot import N` a name.
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != mod and not mod.startswith(target + "."):
                graph[mod].add(target)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_project_module_imports_another_in_a_cycle():
    cycle = _cycle(_import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}}) is None


def _private_reads(path: Path) -> list[str]:
    """`x._name` where x is not self or cls (dunders aside): a read of something else's private."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Attribute) or not node.attr.startswith("_") or node.attr.startswith("__"):
            continue
        owner = ast.unparse(node.value)
        if owner in ("self", "cls") or f"{owner}.{node.attr}" in PRIVATE_ACCESS_ALLOWED:
            continue
        out.append(f"{path.relative_to(ROOT)}:{node.lineno} {owner}.{node.attr}")
    return out


def test_no_package_reads_another_objects_private_attributes():
    found = [hit for f in _modules().values() for hit in _private_reads(f)]
    assert not found, f"private attributes read from outside their object: {found}"


def test_installed_names_sit_under_hotstick(tmp_path):
    for package in PACKAGES:
        assert importlib.util.find_spec(f"hotstick.{package}") is not None, package
    # Outside the repository (whose root holds the folders) the bare names do not resolve.
    probe = "import importlib.util, sys; sys.exit(any(importlib.util.find_spec(n) for n in sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", probe, *PACKAGES], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, f"a bare top-level package is importable: {r.stdout}{r.stderr}"


def test_the_command_runs_outside_the_repository(tmp_path):
    # From another folder the repository's own folders are not on the path: only the installed names.
    from hotstick.sim.episodes import shipped_scenarios

    cmd = [sys.executable, "-m", "hotstick.tools.cli", "scenarios", "validate", str(shipped_scenarios()[0])]
    r = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("ok "), r.stderr
