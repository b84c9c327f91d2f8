"""Which part of the safety layer costs a policy success: the same episodes alone and through the
layer's command path built up one part at a time, each compared episode by episode with alone.

Every part runs at the layer's cycle between the policy and the simulated drives, as
`hotstick eval --safety on` runs the whole layer (`harness.layered_eval`):

- `smoother`: the jerk-limited smoother heading for the policy's command, nothing else. It is the
  task's own command path (`TaskConfig.jerk_limited`) stepped from outside, so it should match alone.
- `acceleration limit`: the smoother heading for the command the filter aims at when no row binds:
  the policy's command approached by at most one cycle of acceleration a cycle, within the filter's
  speed headroom.
- `filter`: the smoother heading for the safety filter's command, every cycle, with no monitor, no
  tracking checks and nothing latched (a filter fallback heads for rest that cycle only).
- `layer`: the whole `safety.layer.SafetyLayer`.

Only `layer` is the stack; the other parts are for finding causes and are never sent to a drive.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hotstick.core.robot import DDQ_MAX_RAD_S2, DQ_MAX_RAD_S
from hotstick.core.smoothing import JerkLimitedSmoother, Setpoint, SmoothStatus
from hotstick.harness.adversaries import LayerPerScene
from hotstick.harness.evaluation import episode_limit_for, episode_records, episodes_for, policy_under_test
from hotstick.harness.layered_eval import evaluate_through_layer
from hotstick.harness.staged import StagedPolicy
from hotstick.learn.compare import compare
from hotstick.learn.evaluate import summarize
from hotstick.learn.run_files import code_version
from hotstick.safety.filter import SafetyConfig, SafetyFilter
from hotstick.safety.layer import CycleResult

PARTS = ("smoother", "acceleration limit", "filter", "layer")
"""The layer's command path, one part more at a time (see the module docstring)."""


class _PartialLayer:
    """A part of the layer's command path with the interface `harness.verify.run_episode` drives:
    `rearm` from the measured state, `step` each cycle; it never brakes."""

    braking = False
    cause = ""

    def __init__(self, part: str, task, config: SafetyConfig) -> None:
        self.part, self.cfg = part, config
        self.smoother = JerkLimitedSmoother(config.cycle_s)
        self.filter = None
        if part == "filter":
            sc = task.scenario
            self.filter = SafetyFilter(
                task.kinematics,
                task.surveyed,
                position_uncertainty_m=sc.position_uncertainty_m,
                target_conductor=task.target_conductor,
                config=config,
            )
        self._command = np.zeros(len(DQ_MAX_RAD_S))
        self._top = config.speed_headroom * DQ_MAX_RAD_S
        self._one_cycle = DDQ_MAX_RAD_S2 * config.cycle_s

    def rearm(self, q_measured: np.ndarray, dq_measured: np.ndarray | None = None) -> None:
        self.smoother.reset(q_measured, dq_measured)
        if self.filter is not None:
            self.filter.reset()
        self._command = np.array(self.smoother.state.dq_rad_s)

    def step(
        self, v_nominal: np.ndarray, q_measured: np.ndarray | None = None, dq_measured: np.ndarray | None = None
    ) -> CycleResult:
        t0 = time.perf_counter()
        previous = self.smoother.state
        v = np.asarray(v_nominal, float)
        fr = None
        if self.part == "acceleration limit":
            v = np.clip(v, self._command - self._one_cycle, self._command + self._one_cycle)
            v = np.clip(v, -self._top, self._top)
        elif self.part == "filter":
            fr = self.filter.filter(previous.q_rad, v, self._command, previous.dq_rad_s, previous.ddq_rad_s2)
            v = fr.command_rad_s
        status, sp = self.smoother.step(v)
        if status != SmoothStatus.OK:  # a non-finite command: hold still
            sp = Setpoint(previous.q_rad.copy(), np.zeros_like(v), np.zeros_like(v))
            self.smoother.state = sp
        self._command = sp.dq_rad_s if (fr is not None and fr.stop_cycle) else v
        return CycleResult(sp, False, "", fr, None, False, time.perf_counter() - t0)


class PartPerScene:
    """`harness.adversaries.LayerPerScene` for a part of the layer: one per scene and target conductor."""

    def __init__(self, part: str, config: SafetyConfig) -> None:
        if part not in PARTS:
            raise ValueError(f"unknown part {part!r}; the parts are {', '.join(PARTS)}")
        self.part, self.config = part, config
        self._whole = LayerPerScene(config) if part == "layer" else None
        self._key: tuple | None = None
        self._layer: _PartialLayer | None = None

    def __call__(self, task):
        if self._whole is not None:
            return self._whole(task)
        key = (task.scenario, task.target_conductor)
        if self._key is None or self._key[0] is not key[0] or self._key[1] != key[1]:
            self._key, self._layer = key, _PartialLayer(self.part, task, self.config)
        return self._layer


def safety_config(assignments: list[str]) -> SafetyConfig:
    """`SafetyConfig()` with "FIELD=VALUE" assignments of its numeric fields; ValueError naming a bad one."""
    fields = {f.name: f for f in dataclasses.fields(SafetyConfig)}
    changes: dict[str, float] = {}
    for a in assignments:
        name, sep, value = a.partition("=")
        if not sep or name not in fields:
            raise ValueError(f"--set {a!r}: not FIELD=VALUE with a SafetyConfig field ({', '.join(fields)})")
        default = getattr(SafetyConfig(), name)
        if isinstance(default, bool) or not isinstance(default, (int, float)):
            raise ValueError(f"--set {a!r}: {name} is not a number")
        try:
            changes[name] = type(default)(value)
        except ValueError:
            kind = "an integer" if isinstance(default, int) else "a number"
            raise ValueError(f"--set {a!r}: {value!r} is not {kind}") from None
    return dataclasses.replace(SafetyConfig(), **changes)


def layer_ablation(
    policy_path: Path,
    scenarios: str,
    episodes: int,
    seed: int,
    parts: tuple[str, ...] = PARTS,
    progress: Callable[[str, int], None] | None = None,
    config: SafetyConfig | None = None,
) -> dict:
    """The report: the policy alone and through each part on the same `episodes` (drawn with `seed`),
    each part's rates, outcomes and layer stops, and its paired comparison with alone
    (`learn.compare.compare`: A is alone, B the part). `config`: the layer's (default `SafetyConfig()`)."""
    config = config or SafetyConfig()
    for part in parts:
        PartPerScene(part, config)  # an unknown part is refused before any episode runs
    policy = policy_under_test(Path(policy_path))
    limit_s = episode_limit_for(scenarios, None, None)

    def report(recs) -> dict:
        s = summarize(recs)
        keep = ("success_rate", "collision_rate", "incomplete_rate", "episode_outcomes", "starts")
        out = {k: s[k] for k in keep if k in s}
        out.update(seed=seed, scenarios=scenarios, stops=sorted({r.stop for r in recs if r.stop}))
        return out

    alone = report(
        episode_records(
            policy, episodes_for(scenarios), episodes, seed, False, limit_s, lambda k: progress and progress("alone", k)
        ),
    )
    result = {
        "policy": str(policy_path),
        "scenarios": scenarios,
        "seed": seed,
        "episodes": episodes,
        "code_version": code_version(),
        "safety_config": dataclasses.asdict(config),
        "alone": alone,
        "parts": {},
    }
    for part in parts:
        staged = StagedPolicy(lambda obs: policy.act(obs) * DQ_MAX_RAD_S)
        recs = evaluate_through_layer(
            staged,
            episodes_for(scenarios),
            episodes,
            seed,
            limit_s,
            progress=lambda k, p=part: progress and progress(p, k),
            on_reset=staged.start,
            layer_for=PartPerScene(part, config),
        )
        r = report(recs)
        r["against_alone"] = compare(alone, r)
        result["parts"][part] = r
    return result
