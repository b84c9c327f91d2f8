"""Checkpoints: everything a killed run needs to continue, written atomically, loaded safely.

One file, `torch.save` of plain containers of tensors, numbers and strings, so `torch.load(...,
weights_only=True)` reads it: opening a checkpoint never runs code from it. Numpy arrays (the replay
buffer, RNG states) are stored as tensors; JSON strings hold the config and layout. The bytes are
written to a temporary file and renamed into place, so a crash mid-write leaves the previous
checkpoint intact and never a half-written one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hotstick.core.io import atomic_writer
from hotstick.core.observation import LAYOUT, ObservationLayout
from hotstick.core.robot import ROBOT_ID

FORMAT = "hotstick.checkpoint/1"


class CheckpointError(ValueError):
    """A checkpoint that is not ours, is damaged, or does not fit this observation layout."""


def _to_tensors(d: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    # np.asarray, not np.ascontiguousarray: the latter turns 0-d scalars (counters) into 1-d arrays.
    # No copy of what is already contiguous: the tensors share the arrays' memory while they are written.
    return {k: torch.from_numpy(np.asarray(v, order="C")) for k, v in d.items()}


def _to_numpy(d: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in d.items()}


def _random_state(r: np.random.RandomState) -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = r.get_state()
    return {
        "name": name,
        "keys": torch.from_numpy(keys.astype(np.int64)),
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "cached": float(cached),
    }


def _set_random_state(r: np.random.RandomState, t: dict[str, Any]) -> None:
    r.set_state((t["name"], t["keys"].numpy().astype(np.uint32), t["pos"], t["has_gauss"], t["cached"]))


def rng_state(np_rng: np.random.Generator, task_streams: dict[str, np.random.RandomState]) -> dict[str, Any]:
    """The run's generators: numpy's, torch's and the task's named streams (`LiveLineReach.streams`)."""
    state = {"numpy": json.dumps(np_rng.bit_generator.state), "torch": torch.get_rng_state()}
    state.update({name: _random_state(r) for name, r in task_streams.items()})
    return state


def restore_rng(
    state: dict[str, Any], np_rng: np.random.Generator, task_streams: dict[str, np.random.RandomState]
) -> None:
    """Put the streams back. A checkpoint from before a stream existed leaves that one as seeded."""
    np_rng.bit_generator.state = json.loads(state["numpy"])
    torch.set_rng_state(state["torch"])
    for name, r in task_streams.items():
        if name in state:
            _set_random_state(r, state[name])


def save_checkpoint(
    path: Path,
    *,
    config: dict[str, Any],
    counters: dict[str, int],
    modules: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    replay: dict[str, np.ndarray] | None,
    rng: dict[str, Any] | None,
    demos: dict[str, np.ndarray] | None = None,
    loop: dict[str, Any] | None = None,
) -> None:
    """`loop` is the training loop's own state between steps (tensors, numbers, lists of them)."""
    payload = {
        "format": FORMAT,
        "robot_id": ROBOT_ID,
        "observation_layout": json.dumps(LAYOUT.to_dict()),
        "config": json.dumps(config),
        "counters": dict(counters),
        "modules": {k: m.state_dict() for k, m in modules.items()},
        "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
        "replay": _to_tensors(replay) if replay is not None else {},
        "rng": rng or {},
        "demos": _to_tensors(demos) if demos is not None else {},
        "loop": loop or {},
    }
    # Streamed into the file: a full 1M-transition buffer is ~770 MB, and an in-memory copy first
    # cost about a second and as much memory again.
    with atomic_writer(Path(path)) as f:
        torch.save(payload, f)


def load_checkpoint(path: Path, *, older_layout_ok: bool = False) -> dict[str, Any]:
    """Read and check a checkpoint; the replay comes back as numpy arrays, config as a dict, the
    observation layout as `payload["layout"]`. Training on needs this build's layout exactly;
    evaluating (`older_layout_ok`) also takes a layout whose fields lead this build's (it is fed those)."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as exc:  # torch raises many kinds for a damaged or foreign file
        raise CheckpointError(f"{path}: not a readable hotstick checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(
            f"{path}: format {payload.get('format') if isinstance(payload, dict) else '?'!r}, expected {FORMAT!r}"
        )
    raw = json.loads(payload["observation_layout"])
    layout = ObservationLayout.from_dict(raw)
    consistent = raw == layout.to_dict()  # a recorded size that disagrees with the fields is damage
    if raw != LAYOUT.to_dict() and (not older_layout_ok or not consistent or LAYOUT.mismatch(layout) is not None):
        raise CheckpointError(
            f"{path}: observation layout {layout.version} of size {layout.size} does not match this "
            f"build's {LAYOUT.version} of size {LAYOUT.size}"
            + ("" if older_layout_ok else " (only evaluation takes an older layout)")
        )
    payload["layout"] = layout
    if payload["robot_id"] != ROBOT_ID:
        raise CheckpointError(f"{path}: robot {payload['robot_id']!r}, this build is {ROBOT_ID!r}")
    payload["config"] = json.loads(payload["config"])
    payload["replay"] = _to_numpy(payload["replay"])
    payload["demos"] = _to_numpy(payload["demos"]) if payload.get("demos") else None
    return payload
