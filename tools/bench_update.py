"""One PER-DDPG learning update against Stable-Baselines3's TD3 at the same sizes, and its matmul floor.

Ours is `DDPGAgent.update` of the default config on a fixed batch: twin critics, target noise, an
actor step every second update, observation normalization and the actor's cap inside the networks,
soft updates of the critics every update. SB3's is `TD3.train(gradient_steps=1)` with the same
networks (256 x 256), batch, gamma, tau and policy delay, sampling its own uniform buffer (SB3 has
no other way in; the sample is timed separately and reported). Both run at the same torch thread
count in one process, in interleaved blocks so machine noise hits both alike.

The floor: the update's floating-point operations (counted by torch's FlopCounterMode) over this
core's rate on the update's largest matrix product (batch x 256 x 256) timed here. No update at
these sizes can run faster than that in fp32 on this machine.

    python tools/bench_update.py [--threads 1] [--updates 300] [--blocks 5] [--json FILE]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from hotstick.tools.bench_common import MachineWatch, write_bench_json


def _batch(cfg, n: int, rng: np.random.Generator):
    from hotstick.core.robot import N_JOINTS
    from hotstick.learn.replay import Batch

    b = cfg.batch_size
    return Batch(
        obs=rng.normal(size=(b, n)).astype(np.float32),
        action=rng.uniform(-0.5, 0.5, size=(b, N_JOINTS)).astype(np.float32),
        reward=rng.normal(size=b).astype(np.float32),
        next_obs=rng.normal(size=(b, n)).astype(np.float32),
        done=np.zeros(b, np.float32),
        steps=np.full(b, cfg.n_step, np.float32),
        indices=np.arange(b),
        weights=np.ones(b, np.float32),
    )


def _sb3_td3(cfg, n: int, rng: np.random.Generator):
    """SB3's TD3 of `cfg`'s sizes with a filled buffer, or None without stable-baselines3."""
    try:
        import gymnasium as gym
        from stable_baselines3 import TD3
        from stable_baselines3.common.logger import configure
    except ImportError:
        return None
    from hotstick.core.robot import N_JOINTS

    class Spaces(gym.Env):  # TD3 takes its spaces from an env; this one is never stepped
        observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (N_JOINTS,), np.float32)

    model = TD3(
        "MlpPolicy",
        Spaces(),
        learning_starts=0,
        batch_size=cfg.batch_size,
        gamma=cfg.gamma,
        tau=cfg.tau,
        policy_delay=cfg.policy_delay,
        target_policy_noise=cfg.target_noise,
        policy_kwargs={"net_arch": list(cfg.hidden)},
        learning_rate=cfg.critic_lr,
        device="cpu",
        seed=0,
    )
    model.set_logger(configure(None, []))
    for _ in range(4 * cfg.batch_size):
        model.replay_buffer.add(
            rng.normal(size=(1, n)).astype(np.float32),
            rng.normal(size=(1, n)).astype(np.float32),
            rng.uniform(-1, 1, (1, N_JOINTS)).astype(np.float32),
            np.array([0.1]),
            np.array([0.0]),
            [{}],
        )
    return model


def _matmul_gflops(batch: int, width: int, repeats: int = 400) -> float:
    """This core's fp32 rate on the update's largest product, median of `repeats`."""
    import torch

    x, w, bias = torch.randn(batch, width), torch.randn(width, width), torch.randn(width)
    out = torch.empty(batch, width)
    t = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        torch.addmm(bias, x, w, out=out)
        t[i] = time.perf_counter() - t0
    return 2 * batch * width * width / float(np.median(t)) / 1e9


def _update_flops(agent, batch, updates: int) -> float:
    """Mean floating-point operations of an update over `updates` (the actor's delay alternates)."""
    from torch.utils.flop_counter import FlopCounterMode

    total = 0
    for _ in range(updates):
        with FlopCounterMode(display=False) as fc:
            agent.update(batch)
        total += fc.get_total_flops()
    return total / updates


def _stats(t_ms: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(t_ms)), "p99": float(np.percentile(t_ms, 99))}


def main(argv: list[str] | None = None) -> int:
    import torch

    from hotstick.core.observation import LAYOUT
    from hotstick.learn.agents import make_agent
    from hotstick.learn.config import TrainConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads, for both")
    ap.add_argument("--updates", type=int, default=300, help="updates per block")
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg, n = TrainConfig(), LAYOUT.size
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    agent, batch = make_agent(cfg), _batch(cfg, n, rng)
    sb3 = _sb3_td3(cfg, n, rng)
    runs = {"ours": lambda: agent.update(batch)}
    if sb3 is not None:
        runs["sb3_td3"] = lambda: sb3.train(gradient_steps=1, batch_size=cfg.batch_size)
        runs["sb3_sample"] = lambda: sb3.replay_buffer.sample(cfg.batch_size)
    else:
        print("stable-baselines3 is not installed (pip install -e '.[dev]'): timing ours alone")
    with MachineWatch() as watch:
        for fn in runs.values():  # warm up each
            for _ in range(30):
                fn()
        times: dict[str, list[np.ndarray]] = {k: [] for k in runs}
        for _ in range(args.blocks):
            for k, fn in runs.items():
                t = np.empty(args.updates)
                for i in range(args.updates):
                    t0 = time.perf_counter()
                    fn()
                    t[i] = time.perf_counter() - t0
                times[k].append(t * 1e3)
        gflops = _matmul_gflops(cfg.batch_size, max(cfg.hidden))
    flops = _update_flops(agent, batch, 2 * cfg.policy_delay)
    stats = {k: _stats(np.concatenate(v)) for k, v in times.items()}
    floor_ms = flops / (gflops * 1e9) * 1e3

    print(
        f"one learning update, default config: batch {cfg.batch_size}, networks {n} -> "
        f"{' -> '.join(map(str, cfg.hidden))}, twin critics, policy delay {cfg.policy_delay}; "
        f"{args.threads} torch thread{'s' if args.threads > 1 else ''}"
    )
    print(watch.line())
    labels = {"ours": "ours (DDPGAgent.update)", "sb3_td3": "SB3 TD3.train(1)", "sb3_sample": "  of which SB3's sample"}
    print(f"{'':<26}{'median ms':>10}{'p99 ms':>9}")
    for k, s in stats.items():
        print(f"{labels[k]:<26}{s['median']:>10.2f}{s['p99']:>9.2f}")
    print(
        f"floor: {flops / 1e6:.0f} MFLOP an update at {gflops:.1f} GFLOP/s "
        f"(batch x {max(cfg.hidden)} x {max(cfg.hidden)} product) = {floor_ms:.2f} ms"
    )
    figures = {
        "threads": args.threads,
        "ours_ms_median": stats["ours"]["median"],
        "ours_ms_p99": stats["ours"]["p99"],
        "update_mflop": flops / 1e6,
        "matmul_gflops": gflops,
        "floor_ms": floor_ms,
    }
    if sb3 is not None:
        ratio = stats["ours"]["median"] / stats["sb3_td3"]["median"]
        # SB3's train() samples its own buffer; ours is timed on a fixed batch: the fair peer is
        # SB3's time less its sample's.
        update_only = stats["ours"]["median"] / (stats["sb3_td3"]["median"] - stats["sb3_sample"]["median"])
        print(
            f"ours / SB3 (median): {ratio:.2f}x, {update_only:.2f}x against SB3 less its sample; "
            f"ours / floor: {stats['ours']['median'] / floor_ms:.2f}x"
        )
        figures |= {
            "sb3_td3_ms_median": stats["sb3_td3"]["median"],
            "sb3_td3_ms_p99": stats["sb3_td3"]["p99"],
            "sb3_sample_ms_median": stats["sb3_sample"]["median"],
            "ours_over_sb3": ratio,
            "ours_over_sb3_less_sample": update_only,
        }
    write_bench_json(args.json, "update", figures, watch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
