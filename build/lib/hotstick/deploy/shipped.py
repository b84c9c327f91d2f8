"""The trained policies shipped in the repository (policies/), by family.

Each family's PER-DDPG policy sits there as `per-ddpg-FAMILY.onnx` (what a controller runs), beside
`per-ddpg-FAMILY.pt` (the training checkpoint without replay), `.config.json` (the resolved training
config, seed and code version) and `.eval.json` (its evaluation). All are written by the project's
own commands; `policies/README.md` lists the commands that made them.
"""

from __future__ import annotations

from pathlib import Path

POLICY_DIR = Path(__file__).resolve().parents[1] / "policies"


def shipped_policy(family: str, suffix: str = ".onnx") -> Path:
    """The shipped PER-DDPG policy of `family` ('paper' or 'liveline')."""
    path = POLICY_DIR / f"per-ddpg-{family}{suffix}"
    if not path.is_file():
        raise FileNotFoundError(f"no shipped policy for family '{family}': {path} is missing")
    return path
