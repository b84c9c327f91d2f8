"""Figures of a verify-safety run from its chunk folder (`REPORT.parts/`): where the layer kept the arm.

`write_figures` writes `<out>-clearance.png`: per family and nominal policy, the distribution of the closest approach
(metres: beyond the minimum approach distance where there are energized conductors, to any obstacle
or the ground where there are none, as verify-safety's `min_clearance_m`). Each
chunk records per policy the minimum over its episodes of that policy (5 for a 25-episode chunk of six
policies), so a sample here is "the closest of ~5 episodes", which is what a sign-off wants to see the
lower tail of. And `<out>-compute.png`: the layer's per-cycle compute time over every cycle.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from hotstick.harness.verify import HIST_US


def load_parts(parts: Path) -> tuple[dict, list[dict]]:
    """The run's meta.json and its finished chunks; ValueError when the folder is not a run's."""
    meta_path = parts / "meta.json"
    if not meta_path.is_file():
        raise ValueError(f"{parts}: no meta.json (not a verify-safety chunk folder)")
    chunks = [json.loads(f.read_text()) for f in sorted(parts.glob("chunk-*.json"))]
    if not chunks:
        raise ValueError(f"{parts}: no chunks yet")
    return json.loads(meta_path.read_text()), chunks


def clearance_samples(chunks: list[dict]) -> dict[tuple[str, str], np.ndarray]:
    """(family, policy) -> closest approach of each chunk's episodes of that policy, metres."""
    out: dict[tuple[str, str], list[float]] = defaultdict(list)
    for c in chunks:
        for kind, d in c["per_policy"].items():
            if d["episodes"] and d["min_clearance_m"] is not None and np.isfinite(d["min_clearance_m"]):
                out[(c["family"], kind)].append(float(d["min_clearance_m"]))
    return {k: np.array(v) for k, v in out.items()}


def compute_histogram(chunks: list[dict]) -> np.ndarray:
    """Cycle counts per whole microsecond of layer compute, over every chunk."""
    hist = np.zeros(HIST_US + 1, np.int64)
    for c in chunks:
        for d in c["per_policy"].values():
            for us, n in d["compute_hist"].items():
                hist[int(us)] += n
    return hist


def write_figures(parts: Path, out: str) -> list[str]:
    """`<out>-clearance.png` and `<out>-compute.png` from the chunk folder `parts`; the summary lines."""
    meta, chunks = load_parts(parts)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = clearance_samples(chunks)
    episodes = sum(c["episodes"] for c in chunks)
    families = sorted({f for f, _ in samples})
    kinds = sorted({k for _, k in samples})
    fig, axes = plt.subplots(1, len(families), figsize=(6 * len(families), 3.8), dpi=110, squeeze=False)
    lo = min(float(v.min()) for v in samples.values())
    bins = np.linspace(min(lo, 0.0), 0.3, 61)
    for ax, fam in zip(axes[0], families):
        for kind in kinds:
            v = samples.get((fam, kind))
            if v is not None and v.size:
                ax.hist(np.minimum(v, 0.3), bins=bins, histtype="step", lw=1.4, label=f"{kind} (min {v.min():.3f})")
        ax.axvline(0.0, color="r", lw=1, label="violation below")
        ax.set_title(f"{fam}")
        # With energized conductors the margin beyond the MAD; without (paper), the obstacle distance.
        what = "beyond the minimum approach distance" if fam != "paper" else "to any obstacle or the ground"
        ax.set_xlabel(f"closest approach {what} (m; 0.3 = farther)")
        ax.set_ylabel("chunks (each the closest of ~5 episodes)")
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    fig.suptitle(f"verify-safety: {episodes} episodes, seed {meta['seed']}, {meta['duration_s']:g} s each")
    fig.tight_layout()
    fig.savefig(f"{out}-clearance.png")
    plt.close(fig)

    hist = compute_histogram(chunks)
    us = np.flatnonzero(hist)
    cdf = np.cumsum(hist) / hist.sum()
    p50, p99, p999 = (int(np.searchsorted(cdf, q)) for q in (0.5, 0.99, 0.999))
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    ax.bar(np.arange(us.min(), min(us.max(), 3000) + 1), hist[us.min() : min(us.max(), 3000) + 1], width=1.0)
    ax.set_yscale("log")
    for v, name in ((p50, "p50"), (p99, "p99"), (p999, "p99.9")):
        ax.axvline(v, color="k", lw=0.8, ls="--")
        ax.text(v, ax.get_ylim()[1] * 0.3, f" {name} {v} µs", fontsize=8)
    ax.axvline(500, color="r", lw=1, label="500 µs (a quarter of a 500 Hz cycle)")
    ax.set_xlabel("safety layer compute per cycle (µs; shown to 3 ms)")
    ax.set_ylabel("cycles")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(f"{out}-compute.png")
    plt.close(fig)
    lines = [f"{episodes} episodes in {len(chunks)} chunks; compute p50 {p50} µs, p99 {p99} µs, p99.9 {p999} µs"]
    for (fam, kind), v in sorted(samples.items()):
        lines.append(f"  {fam:8s} {kind:8s} closest {v.min():.3f} m, 5th percentile {np.percentile(v, 5):.3f} m")
    return lines
