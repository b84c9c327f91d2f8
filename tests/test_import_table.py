"""DESIGN.md's import table, enforced: each package imports only what it may."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = {"core", "sim", "learn", "safety", "deploy", "tools"}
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
        "casadi",
        "mujoco",
        "dm_control",
        "dm_env",
        "gymnasium",
        "imageio",
        "canopen",
        "can",
    },
    "learn": {"core", "sim", "learn", "numpy", "torch", "onnx", "onnxruntime", "tensorboard", "matplotlib", "cpprb"},
    "safety": {"core", "safety", "numpy", "casadi", "osqp", "ruckig", "scipy"},  # scipy.sparse: OSQP's input
    "deploy": {"core", "safety", "deploy", "numpy", "onnxruntime", "can", "canopen", "cantools"},
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out & (PROJECT | THIRD_PARTY)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_follow_the_table(package):
    bad = {}
    for f in (ROOT / package).rglob("*.py"):
        extra = _imports(f) - ALLOWED[package]
        if extra:
            bad[str(f.relative_to(ROOT))] = sorted(extra)
    assert not bad, f"imports outside DESIGN.md's table: {bad}"


def test_deploy_never_imports_the_training_stack():
    for f in (ROOT / "deploy").rglob("*.py"):
        assert not _imports(f) & {"torch", "mujoco", "dm_control"}, f
