"""One PER-DDPG learning update (critics, delayed actor, soft updates) at 1 torch thread against N.

The update is the largest part of training here: at the default config (one update every two
environment steps) about half of a training step's time, and most of it matrix products
(batch x 256 x 256), which is what extra intra-op threads can share. One process, one agent of
the default config, the same batch; thread counts interleaved in blocks so machine noise hits each
alike. Run it on an idle machine:
a second busy process takes the core the extra thread would use.

    python tools/bench_update.py [--threads 2] [--updates 300] [--blocks 5]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    import torch

    from hotstick.core.observation import LAYOUT
    from hotstick.core.robot import N_JOINTS
    from hotstick.learn.agents import make_agent
    from hotstick.learn.config import TrainConfig
    from hotstick.learn.replay import Batch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="the thread count compared with 1")
    ap.add_argument("--updates", type=int, default=300, help="updates per block")
    ap.add_argument("--blocks", type=int, default=5)
    args = ap.parse_args(argv)
    cfg = TrainConfig()
    torch.manual_seed(0)
    agent = make_agent(cfg)
    rng = np.random.default_rng(0)
    n, b = LAYOUT.size, cfg.batch_size
    batch = Batch(
        obs=rng.normal(size=(b, n)).astype(np.float32),
        action=rng.uniform(-0.5, 0.5, size=(b, N_JOINTS)).astype(np.float32),
        reward=rng.normal(size=b).astype(np.float32),
        next_obs=rng.normal(size=(b, n)).astype(np.float32),
        done=np.zeros(b, np.float32),
        steps=np.full(b, cfg.n_step, np.float32),
        indices=np.arange(b),
        weights=np.ones(b, np.float32),
    )
    counts = [1, args.threads]
    times: dict[int, list[np.ndarray]] = {k: [] for k in counts}
    for k in counts:  # warm up each
        torch.set_num_threads(k)
        for _ in range(30):
            agent.update(batch)
    for _ in range(args.blocks):
        for k in counts:
            torch.set_num_threads(k)
            t = np.empty(args.updates)
            for i in range(args.updates):
                t0 = time.perf_counter()
                agent.update(batch)
                t[i] = time.perf_counter() - t0
            times[k].append(t * 1e3)
    print(
        f"PER-DDPG update, default config: batch {b}, critics and actor {n} -> "
        f"{' -> '.join(map(str, cfg.hidden))}, twin critics, policy delay {cfg.policy_delay}"
    )
    print(f"{'threads':<9}{'median ms':>10}{'p99 ms':>9}")
    med = {}
    for k in counts:
        t = np.concatenate(times[k])
        med[k] = float(np.median(t))
        print(f"{k:<9}{med[k]:>10.2f}{np.percentile(t, 99):>9.2f}")
    print(f"1 thread / {args.threads} threads: {med[1] / med[args.threads]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
