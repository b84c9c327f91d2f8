"""`hotstick eval`: a checkpoint or an exported artifact on fresh or listed episodes, alone in the
simulator or through the safety layer, summarized as the paper's tables.

An artifact runs through `deploy.OnnxPolicy` with all its checks, so its figures are those of the
file a controller would run. Either way the policy meets the command path it was trained on. With one
seed every policy meets the same episodes, so two reports compare episode by episode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hotstick.core.robot import DQ_MAX_RAD_S
from hotstick.deploy.onnx_policy import OnnxPolicy, PolicyLoadError
from hotstick.harness.layered_eval import evaluate_through_layer
from hotstick.learn.checkpoint import CheckpointError
from hotstick.learn.evaluate import run_episodes, summarize
from hotstick.learn.policies import Policy, deployed_actor_of, load_policy, task_for_training_config
from hotstick.learn.tasks import evaluation_task_for
from hotstick.sim.episodes import EpisodeSource, FamilyEpisodes, FixedEpisode, ListedEpisodes, scenario_from_arg
from hotstick.sim.families import FAMILIES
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


def episodes_for(scenarios: str, episode: int | None = None) -> EpisodeSource:
    """A family name (fresh scenes) or a scenario file (its episodes, cycled); with `episode`, that
    listed episode every time (of a family's default scene)."""
    if episode is not None:
        return FixedEpisode(scenario_from_arg(scenarios), episode)
    return FamilyEpisodes(scenarios) if scenarios in FAMILIES else ListedEpisodes(scenario_from_arg(scenarios))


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
) -> dict:
    """The evaluation report (`learn.evaluate.summarize` and what ran)."""
    policy = policy_under_test(path, actor)
    source = episodes_for(scenarios, episode)
    if safety:
        recs = evaluate_through_layer(
            lambda obs: policy.act(obs) * DQ_MAX_RAD_S, source, episodes, seed, progress=progress
        )
    else:
        recs = run_episodes(policy.act, source, episodes, policy.task, seed, progress=progress)
    s = summarize(recs)
    s.update({"policy": str(path), "scenarios": scenarios, "seed": seed, "algo": policy.algo, "safety": safety})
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
    return f"{who} on {report['scenarios']} (seed {report['seed']}{layer})"
