"""The safety filter's hardest cycles as regression cases for tests/safety.

The adversarial nominal policies of `harness.adversaries` run through the layer in the MuJoCo task;
per episode the cycles hardest for the filter are kept: the most OSQP iterations, the tightest slack,
and every cycle where the monitor refused a setpoint. Each case holds the filter's inputs (setpoint
q, dq, ddq, the nominal command, the last command) and the index of its scenario, whose JSON is stored
beside the cases, so a test rebuilds the exact filter.
"""

from __future__ import annotations

import json

import numpy as np

from hotstick.core.robot import N_JOINTS
from hotstick.harness.adversaries import LayerPerScene, drive_to_setpoint, nominal_policy
from hotstick.safety.filter import SafetyConfig
from hotstick.sim.episodes import FamilyEpisodes
from hotstick.sim.task import TaskConfig, make_env


def record(episodes: int, seed: int, seconds: float, per_episode: int = 6) -> dict[str, np.ndarray]:
    """Per episode the filter's hardest cycles (`per_episode` at most, plus every monitor refusal),
    as arrays of inputs and the scenarios they came from."""
    kinds = ("greedy", "ram", "chatter", "random")
    layers = LayerPerScene(SafetyConfig())
    rng = np.random.default_rng(seed)
    cases: dict[str, list] = {k: [] for k in ("q", "dq", "ddq", "v_nom", "v_prev", "scene", "target", "why")}
    scenes: list[str] = []
    for e in range(episodes):
        family = ("paper", "liveline")[e % 2]
        env = make_env(FamilyEpisodes(family), TaskConfig(), seed=seed + e)
        env.reset()
        task, physics = env.task, env.physics
        layer = layers(task)
        layer.rearm(physics.data.qpos[:N_JOINTS].copy())
        nominal = nominal_policy(kinds[(e // 2) % len(kinds)], rng, task, layer)
        substeps = round(task.config.control_timestep_s / physics.timestep())
        scenes.append(json.dumps(task.scenario.to_dict()))
        seen = []
        v_nom = np.zeros(N_JOINTS)
        for i in range(int(seconds / physics.timestep())):
            if i % substeps == 0:
                v_nom = np.asarray(nominal(task.get_observation(physics)["observation"], i // substeps), float)
            s = layer.smoother.state
            inputs = (
                s.q_rad.copy(),
                s.dq_rad_s.copy(),
                s.ddq_rad_s2.copy(),
                v_nom.copy(),
                layer.last_command_rad_s.copy(),
            )
            r = layer.step(v_nom)
            if r.filter is not None:
                refused = r.monitor is not None and not r.monitor.ok
                seen.append((refused, layer.filter.last_iterations, -r.filter.min_slack_m, inputs))
            drive_to_setpoint(physics, r.setpoint)
            if layer.braking:
                break
        picked = {id(c): ("monitor refused", c) for c in seen if c[0]}
        for key, why in ((lambda c: c[1], "most iterations"), (lambda c: c[2], "tightest slack")):
            for c in sorted(seen, key=key, reverse=True)[: per_episode // 2]:
                picked.setdefault(id(c), (why, c))
        for why, c in picked.values():
            for k, v in zip(("q", "dq", "ddq", "v_nom", "v_prev"), c[3], strict=True):
                cases[k].append(v)
            cases["scene"].append(len(scenes) - 1)
            cases["target"].append(task.target_conductor)
            cases["why"].append(why)
    out = {k: np.array(v) for k, v in cases.items()}
    out["scenarios"] = np.array(scenes)
    return out
