"""`hotstick eval`: a checkpoint or an exported artifact on fresh or listed episodes, alone in the
simulator or through the safety layer, summarized as the paper's tables.

An artifact runs through `deploy.OnnxPolicy` with all its checks, so its figures are those of the
file a controller would run. Either way the policy meets the command path it was trained on. With one
seed every policy meets the same episodes, so two reports compare episode by episode.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hotstick.core.robot import DQ_MAX_RAD_S
from hotstick.deploy.onnx_policy import OnnxPolicy, PolicyLoadError
from hotstick.harness.layered_eval import evaluate_through_layer
from hotstick.harness.staged import StagedPolicy, episode_limit_s
from hotstick.learn.checkpoint import CheckpointError
from hotstick.learn.evaluate import run_episodes, summarize
from hotstick.learn.policies import Policy, deployed_actor_of, load_policy, task_for_training_config
from hotstick.learn.tasks import evaluation_task_for
from hotstick.sim.episodes import (
    EpisodeSource,
    FamilyEpisodes,
    FixedEpisode,
    ListedEpisodes,
    scenario_from_arg,
    with_starts,
)
from hotstick.sim.families import EPISODE_S, FAMILIES
from hotstick.sim.task import TaskConfig


@dataclass(frozen=True)
class PolicyUnderTest:
    act: Policy
    """Raw observation -> normalized action."""
    algo: str
    task: TaskConfig
    """The command path it was trained on."""
    actor: str | None
    """Which of a DDPG run's actors: online or its Polyak-averaged target (None for DQN)."""


def policy_under_test(path: Path, actor: str | None = None) -> PolicyUnderTest:
    """A checkpoint or an .onnx artifact; CheckpointError when it cannot be loaded."""
    if Path(path).suffix == ".onnx":
        if actor is not None:
            raise CheckpointError(f"{path}: an exported artifact holds one actor; --actor is for checkpoints")
        try:
            p = OnnxPolicy(path)
        except PolicyLoadError as exc:
            raise CheckpointError(str(exc)) from None
        training = p.training_config
        return PolicyUnderTest(
            p.normalized, p.algo, task_for_training_config(training), deployed_actor_of(p.algo, training)
        )
    act, cfg = load_policy(path, actor)
    return PolicyUnderTest(act, cfg.algo, evaluation_task_for(cfg), cfg.deployed_actor if cfg.algo != "dqn" else None)


def episodes_for(scenarios: str, episode: int | None = None, start: str | None = None) -> EpisodeSource:
    """A family name (fresh scenes) or a scenario file (its episodes, cycled); with `episode`, that
    listed episode every time (of a family's default scene). `start` draws the arm's starts from that
    envelope (for a file, each listed episode's start drawn again in its scene); None keeps the
    family's ready starts or the file's own."""
    if scenarios in FAMILIES and episode is None:
        return FamilyEpisodes(scenarios, start=start or "ready")
    scenario = scenario_from_arg(scenarios)
    if start is not None:
        scenario = with_starts(scenario, start)
    return FixedEpisode(scenario, episode) if episode is not None else ListedEpisodes(scenario)


def evaluate_policy(
    path: Path,
    scenarios: str,
    episodes: int,
    seed: int,
    *,
    safety: bool = False,
    episode: int | None = None,
    actor: str | None = None,
    progress: Callable[[int], None] | None = None,
    start: str | None = None,
) -> dict:
    """The evaluation report (`learn.evaluate.summarize` and what ran). The policy runs as the stack
    does (`harness.staged`): from a start outside the ready envelope a planned transfer first."""
    policy = policy_under_test(path, actor)
    source = episodes_for(scenarios, episode, start)
    if start is None and not (scenarios in FAMILIES and episode is None):
        # A scenario file's own starts: the longest limit its episodes need, as `hotstick hil` gives.
        listed = scenario_from_arg(scenarios).episodes
        limit_s = max(episode_limit_s(e) for e in ([listed[episode]] if episode is not None else listed))
    else:
        limit_s = EPISODE_S[start or "ready"]
    if safety:
        staged = StagedPolicy(lambda obs: policy.act(obs) * DQ_MAX_RAD_S)
        recs = evaluate_through_layer(staged, source, episodes, seed, limit_s, progress=progress, on_reset=staged.start)
    else:
        staged = StagedPolicy(policy.act, unit_rad_s=DQ_MAX_RAD_S)
        task = dataclasses.replace(policy.task, time_limit_s=limit_s)
        recs = run_episodes(staged, source, episodes, task, seed, progress=progress, on_reset=staged.start)
    s = summarize(recs)
    s.update({"policy": str(path), "scenarios": scenarios, "seed": seed, "algo": policy.algo, "safety": safety})
    s["start"] = start or ("ready" if scenarios in FAMILIES else "listed")
    s["episode_time_limit_s"] = limit_s
    s["actor"] = policy.actor
    s["episode"] = episode
    # The command path the policy was evaluated on (its training's): the layer, when on, drives it instead.
    s["action_delay_steps"] = None if safety else policy.task.sim2real.action_delay_steps
    s["jerk_limited"] = policy.task.jerk_limited
    return s


def describe(report: dict) -> str:
    """The table's title: who ran on what."""
    who = f"{report['algo']} ({report['actor']} actor)" if report["actor"] else report["algo"]
    layer = ", safety layer on" if report["safety"] else ""
    start = f", {report['start']} starts" if report.get("start") not in (None, "ready", "listed") else ""
    return f"{who} on {report['scenarios']} (seed {report['seed']}{start}{layer})"
