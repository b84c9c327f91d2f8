"""Prioritized replay: sample + priority update per training step, ours against cpprb.

Same capacity, same stored data (84-float observations, 6-float actions), same batch, one process,
blocks interleaved. Each measured step samples a batch (indices, IS weights and the transitions
themselves) and writes new priorities for it, which is what a PER-DDPG update costs the buffer.

    python tools/bench_replay.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from hotstick.tools.bench_common import MachineWatch, write_bench_json

OBS, ACT = 84, 6


def _ours(capacity: int):
    from hotstick.learn.replay import PrioritizedReplay

    buf = PrioritizedReplay(capacity, OBS, ACT, alpha=0.6, beta0=0.4)
    st = buf.storage
    st.size = capacity  # filled in bulk below: same data as cpprb's
    rng = np.random.default_rng(0)
    st.data["obs"][:] = rng.standard_normal((capacity, OBS), dtype=np.float32)
    st.data["next_obs"][:] = st.data["obs"]
    buf.tree.update(np.arange(capacity), rng.random(capacity) + 0.01)

    def step(batch: int, rng: np.random.Generator) -> None:
        b = buf.sample(batch, rng)
        buf.update_priorities(b.indices, rng.standard_normal(batch))

    return step


def _cpprb(capacity: int):
    from cpprb import PrioritizedReplayBuffer

    rb = PrioritizedReplayBuffer(
        capacity,
        {"obs": {"shape": OBS}, "act": {"shape": ACT}, "rew": {}, "next_obs": {"shape": OBS}, "done": {}},
        alpha=0.6,
        eps=1e-3,
    )
    rng = np.random.default_rng(0)
    chunk = 100_000
    for s in range(0, capacity, chunk):
        k = min(chunk, capacity - s)
        o = rng.standard_normal((k, OBS), dtype=np.float32)
        rb.add(obs=o, act=np.zeros((k, ACT)), rew=np.zeros(k), next_obs=o, done=np.zeros(k))

    def step(batch: int, rng: np.random.Generator) -> None:
        s = rb.sample(batch, beta=0.4)
        rb.update_priorities(s["indexes"], np.abs(rng.standard_normal(batch)))

    return step


def _time(step, batch: int, n: int, rng) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        step(batch, rng)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    n, blocks = (200, 2) if args.quick else (1000, 5)
    rows = []
    watch = MachineWatch()
    print(f"{'capacity':>9} {'batch':>5} | {'ours med':>9} {'p99':>8} | {'cpprb med':>9} {'p99':>8} | ratio cpprb/ours")
    for capacity in (200_000, 1_000_000):
        ours, theirs = _ours(capacity), _cpprb(capacity)
        for batch in (64, 256):
            rng = np.random.default_rng(1)
            a, b = [], []
            _time(ours, batch, 50, rng), _time(theirs, batch, 50, rng)
            with watch:
                for _ in range(blocks):
                    a.append(_time(ours, batch, n, rng))
                    b.append(_time(theirs, batch, n, rng))
            a, b = np.concatenate(a), np.concatenate(b)
            rows.append(
                {
                    "capacity": capacity,
                    "batch": batch,
                    "ours_us_median": float(np.median(a)),
                    "ours_us_p99": float(np.percentile(a, 99)),
                    "cpprb_us_median": float(np.median(b)),
                    "cpprb_us_p99": float(np.percentile(b, 99)),
                }
            )
            print(
                f"{capacity:>9} {batch:>5} | {np.median(a):>9.1f} {np.percentile(a, 99):>8.1f} | "
                f"{np.median(b):>9.1f} {np.percentile(b, 99):>8.1f} | {np.median(b) / np.median(a):.2f}"
            )
    print("times in microseconds per sample + priority update; ratio > 1 means ours is faster")
    print(watch.line() + " (of the last timed case)")
    write_bench_json(args.json, "replay", {"cases": rows}, watch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
