"""Where a training step's time goes: the default config's parts, timed in one process.

A training step is one control step of the task with the exploring actor, the transitions it adds
to the replay buffer (the step itself and `her_k` relabelled copies), and `updates_per_step` learning
updates (sample a batch, update the critics and, every `policy_delay`, the actor, write the new
priorities). Each part is timed in blocks interleaved with the others, so machine noise hits all
alike; the composite is what one step costs, and its inverse the steps per second a run would make
on this core without evaluations, checkpoints and the loop's
bookkeeping (n-step windows, hindsight relabelling, logs). The peer is the environment step alone.

    python tools/bench_train.py [--family paper] [--steps 600] [--blocks 5] [--json FILE]   (or: hotstick bench train)
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from hotstick.tools.bench_common import MachineWatch, write_bench_json


def main(argv: list[str] | None = None) -> int:
    import torch

    from hotstick.core.observation import LAYOUT
    from hotstick.core.robot import N_JOINTS
    from hotstick.learn.agents import make_agent
    from hotstick.learn.config import TrainConfig, with_family_defaults
    from hotstick.learn.replay import make_replay
    from hotstick.learn.tasks import task_config_for, training_source_for
    from hotstick.sim.task import make_env

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", choices=("paper", "liveline"), default="paper")
    ap.add_argument("--steps", type=int, default=600, help="control steps per block (and half as many updates)")
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--fill", type=int, default=20_000, help="transitions in the buffer before timing")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    cfg = with_family_defaults(TrainConfig(family=args.family))
    torch.manual_seed(0)
    torch.set_num_threads(cfg.torch_threads)
    rng = np.random.default_rng(0)
    env = make_env(training_source_for(cfg), task_config_for(cfg), seed=0)
    agent = make_agent(cfg)
    replay = make_replay(
        "prioritized", cfg.buffer_size, LAYOUT.size, N_JOINTS, alpha=cfg.per_alpha, beta0=cfg.per_beta0
    )
    # A buffer of real observations (random actions), so normalization and priorities are not degenerate.
    ts = env.reset()
    seen = []
    for _ in range(args.fill):
        obs, a = ts.observation["observation"], rng.uniform(-1, 1, N_JOINTS)
        ts = env.reset() if ts.last() else env.step(a)
        replay.add(obs, a, float(ts.reward or 0.0), ts.observation["observation"], 0.0, cfg.n_step)
        seen.append(obs)
    agent.observe(np.stack(seen))
    for _ in range(50):  # warm up the update path
        b = replay.sample(cfg.batch_size, rng)
        replay.update_priorities(b.indices, agent.update(b)[1])

    def env_steps(n: int, with_actor: bool) -> np.ndarray:
        out, ts = np.empty(n), env.reset()
        for i in range(n):
            obs = ts.observation["observation"]
            t0 = time.perf_counter()
            a = agent.act(obs, rng, explore=True) if with_actor else rng.uniform(-0.2, 0.2, N_JOINTS)
            ts = env.step(a)
            out[i] = time.perf_counter() - t0
            if ts.last():
                ts = env.reset()
        return out

    def adds(n: int) -> np.ndarray:
        out, o, a = np.empty(n), np.zeros(LAYOUT.size, np.float32), np.zeros(N_JOINTS)
        for i in range(n):
            t0 = time.perf_counter()
            for _ in range(1 + cfg.her_k):
                replay.add(o, a, 0.0, o, 0.0, cfg.n_step)
            out[i] = time.perf_counter() - t0
        return out

    def updates(n: int) -> np.ndarray:
        out = np.empty(n)
        for i in range(n):
            t0 = time.perf_counter()
            b = replay.sample(cfg.batch_size, rng)
            replay.update_priorities(b.indices, agent.update(b)[1])
            out[i] = time.perf_counter() - t0
        return out

    n_updates = max(1, round(args.steps * cfg.updates_per_step))
    parts = {
        "env step alone (peer)": lambda: env_steps(args.steps, False),
        "env step + exploring actor": lambda: env_steps(args.steps, True),
        f"replay adds (1 + her_k {cfg.her_k})": lambda: adds(args.steps),
        "learning update (sample, update, priorities)": lambda: updates(n_updates),
    }
    times: dict[str, list[np.ndarray]] = {k: [] for k in parts}
    with MachineWatch() as watch:
        for block in range(args.blocks):
            for name, run in parts.items():
                times[name].append(run() * 1e3)
            print(f"block {block + 1}/{args.blocks}", file=sys.stderr)
    med = {k: float(np.median(np.concatenate(v))) for k, v in times.items()}
    names = list(parts)
    per_step = med[names[1]] + med[names[2]] + cfg.updates_per_step * med[names[3]]
    print(
        f"training step, {args.family} default config: batch {cfg.batch_size}, {cfg.updates_per_step} updates "
        f"per step, networks {LAYOUT.size} -> {' -> '.join(map(str, cfg.hidden))}, {cfg.torch_threads} torch thread"
    )
    print(watch.line())
    print(f"{'part':<48}{'median ms':>10}{'p99 ms':>9}{'ms/step':>9}{'share':>7}")
    for name, weight in zip(names[1:], (1.0, 1.0, cfg.updates_per_step)):
        t = np.concatenate(times[name])
        share = weight * med[name] / per_step
        print(f"{name:<48}{med[name]:>10.3f}{np.percentile(t, 99):>9.3f}{weight * med[name]:>9.3f}{share:>7.0%}")
    t = np.concatenate(times[names[0]])
    print(f"{names[0]:<48}{med[names[0]]:>10.3f}{np.percentile(t, 99):>9.3f}")
    print(f"one training step (sum of medians): {per_step:.2f} ms = {1e3 / per_step:.0f} steps/s on one core")
    print(f"training step / env step alone: {per_step / med[names[0]]:.1f}x")
    keys = ("env_ms_median", "env_actor_ms_median", "replay_adds_ms_median", "update_ms_median")
    figures = {"family": args.family, **dict(zip(keys, (med[k] for k in names), strict=True))}
    figures |= {"step_ms": per_step, "steps_per_s": 1e3 / per_step}
    write_bench_json(args.json, "train", figures, watch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
