"""Control steps per second of `LiveLineReach` against a bare dm_control Environment.

Same MJCF, same physics timestep and substeps; the bare task only writes the action to the drives
and returns joint positions. The difference is the task's own work (observation, clearance,
contacts, reward), reported as a share of the whole step. Blocks of both run interleaved in one
process so that machine noise hits both alike.

    python tools/bench_env.py [--steps 2000] [--repeats 5] [--json FILE]   (or: hotstick bench env)
"""

from __future__ import annotations

import collections
import sys
import time

import numpy as np

from hotstick.tools.bench_common import MachineWatch, write_bench_json


def _bare_env(scenario, control_timestep_s: float, time_limit_s: float):
    from dm_control import mujoco
    from dm_control.rl import control
    from dm_control.suite import base
    from dm_env import specs

    from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS
    from hotstick.sim.mjcf import build_mjcf

    class Bare(base.Task):
        def action_spec(self, physics):
            return specs.BoundedArray((N_JOINTS,), np.float64, -1.0, 1.0)

        def initialize_episode(self, physics):
            physics.data.qpos[:N_JOINTS] = scenario.episodes[0].q0_rad

        def before_step(self, action, physics):
            physics.data.ctrl[:] = np.clip(action, -1, 1) * DQ_MAX_RAD_S

        def get_observation(self, physics):
            return collections.OrderedDict(q=physics.data.qpos[:N_JOINTS].copy())

        def get_reward(self, physics):
            return 0.0

    physics = mujoco.Physics.from_xml_string(build_mjcf(scenario))
    return control.Environment(physics, Bare(random=0), time_limit=time_limit_s, control_timestep=control_timestep_s)


def _time_steps(env, n: int, rng: np.random.Generator) -> np.ndarray:
    out = np.empty(n)
    ts = env.reset()
    for i in range(n):
        if ts.last():
            ts = env.reset()
        a = rng.uniform(-0.2, 0.2, env.action_spec().shape[0])
        t0 = time.perf_counter()
        ts = env.step(a)
        out[i] = time.perf_counter() - t0
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    from hotstick.sim.episodes import ListedEpisodes, default_scenario
    from hotstick.sim.task import TaskConfig, make_env

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="control steps per measured block")
    ap.add_argument("--repeats", type=int, default=5, help="blocks per variant, interleaved")
    ap.add_argument("--scenario", default="liveline")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    steps, repeats, scenario_name = args.steps, args.repeats, args.scenario

    scenario = default_scenario(scenario_name)
    cfg = TaskConfig()
    task_env = make_env(ListedEpisodes(scenario), cfg, seed=0)
    # The same task with the commands acceleration-clipped once per step instead of jerk-limited
    # every physics step: the cost of the controller's command path.
    clip_env = make_env(ListedEpisodes(scenario), TaskConfig(jerk_limited=False), seed=0)
    bare_env = _bare_env(scenario, cfg.control_timestep_s, cfg.time_limit_s)
    rng = np.random.default_rng(0)
    _time_steps(task_env, 200, rng), _time_steps(clip_env, 200, rng), _time_steps(bare_env, 200, rng)  # warm up
    task_t, clip_t, bare_t = [], [], []
    with MachineWatch() as watch:
        for _ in range(repeats):
            task_t.append(_time_steps(task_env, steps, rng))
            clip_t.append(_time_steps(clip_env, steps, rng))
            bare_t.append(_time_steps(bare_env, steps, rng))
    task_t, clip_t, bare_t = (np.concatenate(t) * 1e6 for t in (task_t, clip_t, bare_t))
    substeps = round(cfg.control_timestep_s / task_env.physics.timestep())
    print(watch.line())
    print(f"scenario {scenario.name}: {substeps} physics substeps of {task_env.physics.timestep() * 1e3:g} ms a step")
    print(f"{'variant':<22}{'median us':>11}{'p99 us':>10}{'steps/s':>10}")
    variants = (("LiveLineReach", task_t), ("  acceleration clip", clip_t), ("bare dm_env", bare_t))
    for name, t in variants:
        print(f"{name:<22}{np.median(t):>11.1f}{np.percentile(t, 99):>10.1f}{1e6 / np.median(t):>10.0f}")
    med_task, med_clip, med_bare = np.median(task_t), np.median(clip_t), np.median(bare_t)
    share = (med_task - med_bare) / med_task
    print(f"ratio task/bare (median): {med_task / med_bare:.3f}; task's own work: {share * 100:.1f} % of a step")
    print(f"ratio jerk-limited/acceleration clip (median): {med_task / med_clip:.3f}")
    figures = {
        "scenario": scenario.name,
        "task_us_median": float(med_task),
        "task_us_p99": float(np.percentile(task_t, 99)),
        "acceleration_clip_us_median": float(med_clip),
        "bare_us_median": float(med_bare),
        "bare_us_p99": float(np.percentile(bare_t, 99)),
        "task_over_bare": float(med_task / med_bare),
    }
    write_bench_json(args.json, "env", figures, watch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
