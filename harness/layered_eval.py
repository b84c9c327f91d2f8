"""Evaluation through the safety layer (`hotstick eval --safety on`): a policy's episodes with the
layer at the physics rate between it and the simulated drives, as the controller runs it.

Outcomes as in `learn.evaluate`, so the two reports compare episode by episode: success when the tip
reaches the target, collision when any physics step broke clearance, contact or a limit, incomplete
otherwise (a stop of the layer counts as incomplete).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hotstick.harness.adversaries import LayerPerScene
from hotstick.harness.verify import run_episode
from hotstick.learn.evaluate import EpisodeRecord, scene_number, start_tool_clearance_m
from hotstick.safety.filter import SafetyConfig
from hotstick.sim.episodes import EpisodeSource
from hotstick.sim.task import Outcome, TaskConfig, make_env

EPISODE_S = 10.0
"""Simulated seconds an episode may last: the task's time limit."""


def evaluate_through_layer(
    policy_rad_s: Callable[[np.ndarray], np.ndarray],
    source: EpisodeSource,
    n: int,
    seed: int,
    duration_s: float = EPISODE_S,
    progress: Callable[[int], None] | None = None,
    on_reset: Callable[[object], str] | None = None,
    position: dict | None = None,
    layer_for: Callable[[object], object] | None = None,
) -> list[EpisodeRecord]:
    """`n` episodes of `policy_rad_s` (observation -> rad/s) from `source`, drawn with `seed`;
    `on_reset(task)` at each episode's start (a staged policy plans there) says how it started.
    With `position` (`LiveLineReach.stream_position`), the episodes are the seed's from there on.
    `layer_for(task)` gives the layer of the task's scene (default: `SafetyLayer`, one per scene;
    `harness.layer_ablation` passes parts of it)."""
    env = make_env(source, TaskConfig(time_limit_s=duration_s), seed=seed)
    if position is not None:
        env.task.seek(position)
    layer_for = layer_for or LayerPerScene(SafetyConfig())
    rng = np.random.default_rng(seed)
    records: list[EpisodeRecord] = []
    scenes: list = []
    started = [""]
    tool_start_m = [float("inf")]

    def reset(task) -> None:
        tool_start_m[0] = start_tool_clearance_m(task)
        started[0] = on_reset(task) if on_reset is not None else ""

    for k in range(n):
        c = run_episode(env, layer_for, "trained", rng, duration_s, lambda obs, _: policy_rad_s(obs), on_reset=reset)
        failed = c.clearance_violations + c.collisions + c.limit_violations > 0
        outcome = Outcome.COLLISION if failed else (Outcome.SUCCESS if c.successes else Outcome.INCOMPLETE)
        task = env.task
        layer = layer_for(task)
        stop = layer.cause if layer.braking and outcome == Outcome.INCOMPLETE else ""
        records.append(
            EpisodeRecord(
                outcome,
                task.episode.region,
                c.episode_return,
                c.physics_steps,
                c.min_clearance_m,
                c.min_clearance_m,
                line_contact_steps=int(task.line_contact_steps),  # judged by the task at each control step
                start_clearance_m=float(task.start_clearance_m),
                scene=scene_number(scenes, task.scenario),
                duration_s=c.physics_steps * env.physics.timestep(),
                start=started[0],
                stop=stop,
                start_tool_clearance_m=tool_start_m[0],
                target_conductor=task.episode.target_conductor,
            )
        )
        if progress:
            progress(k + 1)
    return records
