"""Learning curves and convergence from a run's progress.csv, across seeds (the paper's figures 5, 6)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Literal

import numpy as np


def read_progress(run: Path, include_demos: bool = False) -> dict[str, np.ndarray]:
    """A run's training episodes: return, success (0/1), step. Episodes driven by the scripted
    demonstrations are left out unless asked for: curves and convergence are the learner's own."""
    with (Path(run) / "progress.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if include_demos or r.get("demo", "0") != "1"]
    return {
        "episode": np.array([int(r["episode"]) for r in rows]),
        "step": np.array([int(r["step"]) for r in rows]),
        "return": np.array([float(r["return"]) for r in rows]),
        "success": np.array([r["outcome"] == "success" for r in rows], dtype=float),
    }


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last `window` values (shorter at the start)."""
    c = np.cumsum(np.insert(np.asarray(x, float), 0, 0.0))
    n = np.arange(1, len(x) + 1)
    lo = np.maximum(0, n - window)
    return (c[n] - c[lo]) / (n - lo)


def episodes_to_converge(success: np.ndarray, window: int = 50, threshold: float = 0.9) -> int | None:
    """First episode (1-based) from which the trailing success rate over `window` episodes stays at or
    above `threshold` to the end of the run; None if it never does."""
    if len(success) < window:
        return None
    ma = moving_average(success, window)
    ok = ma >= threshold
    ok[: window - 1] = False  # a full window is needed
    if not ok[-1]:
        return None
    last_bad = np.flatnonzero(~ok)
    return int(last_bad[-1] + 2) if last_bad.size else window


def mean_curve(
    runs: list[Path], key: str, window: int = 50, against: Literal["episode", "step"] = "episode", points: int = 400
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The trailing `key` (return or success) of each run, as mean and spread across runs.

    Against "episode", the runs are cut to the shortest. Against "step", each run's curve is read at
    common environment steps (within every run's span): algorithms whose episodes differ in length
    are then compared at the same budget of experience, which episodes do not give.
    """
    data = [d for d in map(read_progress, runs) if len(d[key])]
    curves = [moving_average(d[key], window) for d in data]
    if not curves:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    if against == "episode":
        n = min(len(c) for c in curves)
        stack = np.stack([c[:n] for c in curves])
        x = np.arange(1, n + 1)
    elif against == "step":
        x = np.linspace(max(d["step"][0] for d in data), min(d["step"][-1] for d in data), points)
        stack = np.stack([np.interp(x, d["step"], c) for d, c in zip(data, curves, strict=True)])
    else:
        raise ValueError(f"against must be 'episode' or 'step', not {against!r}")
    return x, stack.mean(0), stack.std(0)


def plot_curves(
    runs_by_algo: dict[str, list[Path]],
    key: str,
    out: Path,
    window: int = 50,
    against: Literal["episode", "step"] = "episode",
) -> None:
    """Mean over seeds of the trailing `key` (return or success), shaded by the spread across seeds,
    against training episodes (the paper's figures) or environment steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for algo, runs in runs_by_algo.items():
        # A run without a training log (a shipped policy entered for its evaluation) has no curve.
        runs = [r for r in runs if (Path(r) / "progress.csv").exists()]
        x, mean, std = mean_curve(runs, key, window, against)
        if len(x) == 0:
            continue
        ax.plot(x, mean, label=f"{algo} ({len(runs)} seed{'' if len(runs) == 1 else 's'})")
        ax.fill_between(x, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel({"episode": "training episode", "step": "environment step"}[against])
    ax.set_ylabel({"return": "episode return", "success": "success rate"}[key] + f" (trailing {window} episodes)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
