"""Per-cycle cost of the safety layer on cycles recorded from the task, against the policy alone.

Recording: episodes of the liveline family with the layer in the loop at the physics rate, driven by
two of the verification's adversaries (`harness.adversaries`) (`greedy`, straight at the nearest conductor, which keeps
barrier rows active, and `random`); every cycle's filter input and the layer's command sequence are
kept. Replay, in the recorded order (so warm starts carry over as they do in the loop), each stage
timed on the same cycles in one process:

    constraints   the filter's compiled call: rows, Jacobians, barrier bounds, box (CasADi, C)
    filter        constraints + the OSQP update and solve (SafetyFilter.filter)
    smoothing     one Ruckig step (JerkLimitedSmoother.step)
    monitor       the setpoint and its jerk-limited stop checked (Monitor.check)
    whole layer   the tracking check and yield, filter, smoothing, monitor (SafetyLayer.step, given the
                  recorded measured joint state as the controller gives it)
    every row     the same layer with `SafetyConfig.broad_phase` off (every clearance row evaluated),
                  cycle by cycle alternating with the one above: the peer of the broad phase
    policy        OnnxPolicy.infer of the default-size actor, for comparison

Reported: median, p99 and max in microseconds, OSQP iterations, how often the filter fell back, and
the whole layer against the policy.

    python tools/bench_safety.py [--episodes 6] [--seconds 2] [--rt-priority 50] [--json FILE]

The replay runs SCHED_FIFO where permitted (`deploy.scheduling`), as the controller's loop does: on a
shared machine the normal scheduler's preemptions otherwise dominate p99 and max.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hotstick.tools.bench_common import MachineWatch, write_bench_json


class Cycle(NamedTuple):
    """One recorded cycle: the filter's inputs, and the measured joint state the layer was given."""

    q: np.ndarray
    v_nom: np.ndarray
    v_prev: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    q_measured: np.ndarray
    dq_measured: np.ndarray


def _idle() -> None:
    """Between timed cycles, as in the loop: a SCHED_FIFO thread that never sleeps is throttled by
    the kernel for 50 ms of every second (sched_rt_runtime_us), which would show up as the maximum."""
    time.sleep(5e-5)


def _stats(t: np.ndarray) -> str:
    return f"{np.median(t):>9.1f}{np.percentile(t, 99):>9.1f}{t.max():>9.1f}"


def _record(episodes: int, seconds: float):
    """Per episode: the layer, its start, each cycle's (q, v_nom, v_prev, dq, ddq, measured q, measured
    dq), and the same layer with every row evaluated. The layer is given the measured joint state, as
    the controller gives it: the tracking check and the yield are part of its cycle."""
    from hotstick.core.robot import N_JOINTS
    from hotstick.harness.adversaries import LayerPerScene, drive_to_setpoint, nominal_policy
    from hotstick.safety.filter import SafetyConfig
    from hotstick.sim.episodes import FamilyEpisodes
    from hotstick.sim.task import TaskConfig, make_env

    env = make_env(FamilyEpisodes("liveline"), TaskConfig(), seed=7)
    layers = LayerPerScene(SafetyConfig())
    peers = LayerPerScene(SafetyConfig(broad_phase=False))
    rng = np.random.default_rng(7)
    runs = []
    for e in range(episodes):
        env.reset()
        task, physics = env.task, env.physics
        layer = layers(task)
        q0 = physics.data.qpos[:N_JOINTS].copy()
        layer.rearm(q0)
        nominal = nominal_policy(("greedy", "random")[e % 2], rng, task, layer)
        substeps = round(task.config.control_timestep_s / physics.timestep())
        cycles, v_nom = [], np.zeros(N_JOINTS)
        for i in range(int(seconds / physics.timestep())):
            if i % substeps == 0:
                v_nom = np.asarray(nominal(task.get_observation(physics)["observation"], i // substeps), float)
            s = layer.smoother.state
            q_meas, dq_meas = physics.data.qpos[:N_JOINTS].copy(), physics.data.qvel[:N_JOINTS].copy()
            cycles.append(
                Cycle(
                    s.q_rad.copy(),
                    v_nom.copy(),
                    layer.last_command_rad_s.copy(),
                    s.dq_rad_s.copy(),
                    s.ddq_rad_s2.copy(),
                    q_meas,
                    dq_meas,
                )
            )
            r = layer.step(v_nom, q_meas, dq_meas)
            drive_to_setpoint(physics, r.setpoint)
            if layer.braking:
                break
        runs.append((layer, q0, cycles, peers(task)))
    return runs


def main(argv: list[str] | None = None) -> int:
    from hotstick.deploy.scheduling import realtime_priority

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated time recorded per episode")
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=50,
        help="SCHED_FIFO priority for the timed replay, as the controller runs (0: the normal scheduler, "
        "whose preemptions by other work on a shared machine then show in p99 and max)",
    )
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)

    runs = _record(args.episodes, args.seconds)  # untimed: the normal scheduler
    with MachineWatch() as watch, realtime_priority(args.rt_priority) as scheduling:
        figures = _replay(runs, scheduling)
    print(watch.line())
    write_bench_json(args.json, "safety", figures, watch)
    return 0


def _replay(runs, scheduling: str) -> dict:
    import torch

    from hotstick.core.observation import LAYOUT
    from hotstick.deploy.onnx_policy import OnnxPolicy
    from hotstick.learn.export import export_policy, policy_metadata
    from hotstick.learn.networks import Actor
    from hotstick.safety.filter import FilterStatus

    n_cycles = sum(len(c) for _, _, c, _ in runs)
    cons, filt, smooth, mon, lay, every, iters, fallbacks = [], [], [], [], [], [], [], 0
    for layer, q0, cycles, peer in runs:
        f = layer.filter
        f.reset()
        for c in cycles:
            t0 = time.perf_counter()
            f.cycle_terms(c.q, c.v_prev, c.v_nom, c.dq, c.ddq)
            t1 = time.perf_counter()
            r = f.filter(c.q, c.v_nom, c.v_prev, c.dq, c.ddq)
            t2 = time.perf_counter()
            cons.append(t1 - t0)
            filt.append(t2 - t1)
            _idle()
            iters.append(f.last_iterations)
            fallbacks += r.status == FilterStatus.FALLBACK
        # The whole layer, and its smoothing and monitor, on the recorded nominal sequence; the peer
        # (every row evaluated) on the same cycles, alternating, so machine noise hits both alike.
        layer.rearm(q0)
        peer.rearm(q0)
        for c in cycles:
            t0 = time.perf_counter()
            layer.step(c.v_nom, c.q_measured, c.dq_measured)
            t1 = time.perf_counter()
            _idle()
            peer.step(c.v_nom, c.q_measured, c.dq_measured)
            every.append(time.perf_counter() - t1)
            lay.append(t1 - t0)
            _idle()
        layer.rearm(q0)
        for c in cycles:
            prev = layer.smoother.state
            t0 = time.perf_counter()
            _, sp = layer.smoother.step(np.clip(c.v_nom, -1.0, 1.0))
            t1 = time.perf_counter()
            layer.monitor.check(sp, prev)
            t2 = time.perf_counter()
            smooth.append(t1 - t0)
            mon.append(t2 - t1)
            _idle()

    torch.manual_seed(0)
    actor = Actor(LAYOUT.size, (256, 256))
    obs = np.random.default_rng(0).normal(size=(2000, LAYOUT.size)).astype(np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "p.onnx"
        export_policy(actor, path, metadata=policy_metadata({}, "per-ddpg", "paper", 0, {}), parity_obs=obs[:500])
        policy = OnnxPolicy(path)
        pol = []
        for o in obs:
            t0 = time.perf_counter()
            policy.infer(o)
            pol.append(time.perf_counter() - t0)
            _idle()

    us = {
        k: np.array(v) * 1e6 for k, v in (("c", cons), ("f", filt), ("s", smooth), ("m", mon), ("l", lay), ("e", every))
    }
    pol_us = np.array(pol) * 1e6
    print(f"{n_cycles} cycles recorded from {len(runs)} liveline episodes (greedy and random nominal policies)")
    print(f"timed under {scheduling}")
    print(f"{'stage':<13}{'median us':>9}{'p99 us':>9}{'max us':>9}")
    names = ("constraints", "filter (QP)", "smoothing", "monitor", "whole layer", "every row")
    for name, t in zip(names, us.values(), strict=True):
        print(f"{name:<13}{_stats(t)}")
    print(f"{'policy':<13}{_stats(pol_us)}")
    it = np.array(iters)
    print(
        f"OSQP iterations median {np.median(it):.0f}, p99 {np.percentile(it, 99):.0f}, max {it.max()}; "
        f"filter fell back on {100 * fallbacks / max(1, len(iters)):.2f} % of cycles"
    )
    print(
        f"whole layer / every row evaluated: median {np.median(us['l']) / np.median(us['e']):.2f}x, "
        f"p99 {np.percentile(us['l'], 99) / np.percentile(us['e'], 99):.2f}x"
    )
    print(
        f"whole layer / policy: median {np.median(us['l']) / np.median(pol_us):.1f}x, "
        f"p99 {np.percentile(us['l'], 99) / np.percentile(pol_us, 99):.1f}x"
    )
    figures: dict = {"cycles": n_cycles, "scheduling": scheduling}
    for key, t in (("constraints", us["c"]), ("qp", us["f"]), ("smoothing", us["s"]), ("monitor", us["m"])):
        figures |= {f"{key}_us_median": float(np.median(t)), f"{key}_us_p99": float(np.percentile(t, 99))}
    figures |= {
        "layer_us_median": float(np.median(us["l"])),
        "layer_us_p99": float(np.percentile(us["l"], 99)),
        "layer_us_max": float(us["l"].max()),
        "every_row_layer_us_median": float(np.median(us["e"])),
        "every_row_layer_us_p99": float(np.percentile(us["e"], 99)),
        "policy_us_median": float(np.median(pol_us)),
        "osqp_iterations_p99": float(np.percentile(it, 99)),
        "filter_fallback_rate": fallbacks / max(1, len(iters)),
    }
    return figures


if __name__ == "__main__":
    sys.exit(main())
