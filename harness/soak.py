"""`hotstick soak`: realtime HIL over a stream of fresh liveline episodes for a stretch of wall time.

A controller runs for hours, not for one episode. Each episode here is a whole start of the stack in
realtime, the simulated arm in a process of its own on the udp_multicast bus, as `hotstick hil
--mode realtime` runs it: the CANopen master and its bus, the ONNX session, the safety layer, the
arm's process. Between episodes the controller's process is measured: its resident memory, its open
file descriptors and its threads. A leak in any of the per-episode resources shows as growth over the
run. Deadline misses are counted per minute of wall time, and the invariants per episode.

    OUT/soak.json  soak.png   (`hotstick soak --out OUT`)

An episode's deadline misses count in the minute the episode ended (episodes last at most 30 s).
"""

from __future__ import annotations

import gc
import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hotstick.core.io import atomic_write_text
from hotstick.harness.hil import run_episode
from hotstick.harness.staged import episode_limit_s
from hotstick.sim.families import generate

EPISODES_PER_SCENE = 10
"""Episodes drawn in each fresh scene of the stream."""


def process_resources() -> dict[str, float]:
    """This process's resident memory (MiB), live Python objects, open file descriptors and threads,
    after a full collection: the controller keeps the collector out of its cycle (`deploy.gc_quiet`),
    and on a heap this large the interpreter seldom runs a full collection on its own, so garbage
    from earlier episodes would otherwise read as growth."""
    gc.collect()
    rss_kib = 0
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss_kib = int(line.split()[1])
    return {
        "rss_mib": rss_kib / 1024,
        "python_objects": len(gc.get_objects()),
        "open_fds": len(os.listdir("/proc/self/fd")),
        "threads": threading.active_count(),
    }


def growth(values: list[float], skip: int = 3) -> float:
    """Least-squares slope per episode of `values` after the first `skip` (warm-up: caches, the
    compiled functions, the first scenes' allocations), 0 for too few points."""
    v = np.asarray(values[skip:], float)
    if v.size < 3:
        return 0.0
    return float(np.polyfit(np.arange(v.size), v, 1)[0])


def soak(
    policy: Path,
    out: Path,
    minutes: float,
    cycle_s: float = 0.01,
    seed: int = 0,
    rt_priority: int = 50,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Realtime episodes, one after another from fresh liveline scenes (seeds `seed`, `seed` + 1, ...),
    until `minutes` of wall time have passed; soak.json and soak.png in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    start = process_resources()
    rows: list[dict] = []
    scene_seed = seed
    while time.monotonic() - t_start < 60.0 * minutes:
        scenario = generate("liveline", scene_seed, EPISODES_PER_SCENE)
        scene_seed += 1
        for k in range(len(scenario.episodes)):
            if time.monotonic() - t_start >= 60.0 * minutes:
                break
            scratch = Path(tempfile.mkdtemp(prefix="soak-", dir=out))  # the episode's logs: not kept
            try:
                t0 = time.monotonic() - t_start
                r = run_episode(
                    scenario,
                    k,
                    policy,
                    scratch,
                    episode_limit_s(scenario.episodes[k]),
                    cycle_s,
                    mode="realtime",
                    arm_process=True,
                    rt_priority=rt_priority,
                )
            finally:
                shutil.rmtree(scratch, ignore_errors=True)
            row = {
                "scene_seed": scene_seed - 1,
                "episode": k,
                "started_s": t0,
                "ended_s": time.monotonic() - t_start,
                "cycles": r["cycles"],
                "deadline_misses": r["overruns"],
                "success": r["success"],
                "clearance_violations": r["clearance_violations"],
                "collisions": r["collisions"],
                "limit_violations": r["limit_violations"],
                "invariants_ok": r["clearance_violations"] == r["collisions"] == r["limit_violations"] == 0,
                **process_resources(),
            }
            rows.append(row)
            if progress is not None:
                progress(row)
    report = summarize(rows, start, minutes, cycle_s, str(policy))
    atomic_write_text(out / "soak.json", json.dumps(report, indent=1))
    plot(rows, out / "soak.png")
    return report


def summarize(rows: list[dict], start: dict, minutes: float, cycle_s: float, policy: str) -> dict:
    """The run's figures: resources at the start and the end and their growth per episode, deadline
    misses per minute of wall time, invariants per episode."""
    wall_min = int(np.ceil(max((r["ended_s"] for r in rows), default=0.0) / 60.0))
    per_minute = [0] * wall_min
    cycles_per_minute = [0] * wall_min
    for r in rows:
        m = min(int(r["ended_s"] // 60), wall_min - 1)
        per_minute[m] += r["deadline_misses"]
        cycles_per_minute[m] += r["cycles"]
    end = {k: rows[-1][k] for k in start} if rows else start
    cycles = sum(r["cycles"] for r in rows)
    misses = sum(r["deadline_misses"] for r in rows)
    return {
        "policy": policy,
        "minutes": minutes,
        "cycle_s": cycle_s,
        "episodes": len(rows),
        "cycles": cycles,
        "control_s": cycles * cycle_s,
        "success_rate": sum(r["success"] for r in rows) / max(1, len(rows)),
        "invariants_ok_episodes": sum(r["invariants_ok"] for r in rows),
        "invariants_ok": all(r["invariants_ok"] for r in rows),
        "deadline_misses": misses,
        "deadline_miss_rate": misses / max(1, cycles),
        "deadline_misses_per_minute": per_minute,
        "cycles_per_minute": cycles_per_minute,
        "start": start,
        "end": end,
        "growth_per_episode": {k: growth([r[k] for r in rows]) for k in start},
        "per_episode": rows,
    }


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r["ended_s"] for r in rows]) / 60.0
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), dpi=110, sharex=True)
    axes[0].plot(t, [r["rss_mib"] for r in rows], ".-")
    axes[0].set_ylabel("RSS (MiB)")
    axes[1].plot(t, [r["open_fds"] for r in rows], ".-", label="open fds")
    axes[1].plot(t, [r["threads"] for r in rows], ".-", label="threads")
    axes[1].legend(loc="best")
    axes[2].bar(t, [r["deadline_misses"] for r in rows], width=0.05)
    axes[2].set_ylabel("deadline misses")
    axes[2].set_xlabel("wall time (min)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
