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
from hotstick.deploy.onnx_policy import OnnxPolicy, PolicyLoadError, file_sha256
from hotstick.harness.backend import Backend
from hotstick.harness.eval_chunks import EVAL_CHUNK_EPISODES, evaluate_in_chunks
from hotstick.harness.independent_scenes import IndependentEpisodes, independent_family
from hotstick.harness.layered_eval import evaluate_through_layer
from hotstick.harness.staged import StagedPolicy, episode_limit_s
from hotstick.harness.verify import code_fingerprint
from hotstick.learn.checkpoint import CheckpointError
from hotstick.learn.evaluate import EpisodeRecord, run_episodes, summarize
from hotstick.learn.policies import Policy, deployed_actor_of, load_policy, task_for_training_config
from hotstick.learn.run_files import code_version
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
    family's ready starts or the file's own. `independent:FAMILY`: fresh scenes drawn by the second,
    independent path through the envelopes (`harness.independent_scenes`)."""
    family = independent_family(scenarios)
    if family is not None:
        if episode is not None:
            raise ValueError(f"--episode {episode}: independent scenes are fresh, they have no listed episodes")
        return IndependentEpisodes(family, start=start or "ready")
    if scenarios in FAMILIES and episode is None:
        return FamilyEpisodes(scenarios, start=start or "ready")
    scenario = scenario_from_arg(scenarios)
    if start is not None:
        scenario = with_starts(scenario, start)
    return FixedEpisode(scenario, episode) if episode is not None else ListedEpisodes(scenario)


def fresh_scenes(scenarios: str, episode: int | None) -> bool:
    """Whether the episodes come from a generator (a family or `independent:FAMILY`) with its ready
    starts by default, rather than a file's listed episodes."""
    return (scenarios in FAMILIES or independent_family(scenarios) is not None) and episode is None


def episode_limit_for(scenarios: str, episode: int | None, start: str | None) -> float:
    """The simulated seconds an evaluation episode may last: its start kind's limit, or for a
    scenario file's own starts the longest its episodes need, as `hotstick hil` gives."""
    if start is None and not fresh_scenes(scenarios, episode):
        listed = scenario_from_arg(scenarios).episodes
        return max(episode_limit_s(e) for e in ([listed[episode]] if episode is not None else listed))
    return EPISODE_S[start or "ready"]


def episode_records(
    policy: PolicyUnderTest,
    source: EpisodeSource,
    n: int,
    seed: int,
    safety: bool,
    limit_s: float,
    progress: Callable[[int], None] | None = None,
    position: dict | None = None,
) -> list[EpisodeRecord]:
    """`n` episodes of the policy as the stack runs it (`harness.staged`: from a start outside the
    ready envelope a planned transfer first), alone or through the layer; from the seed's first
    episode, or from `position` in its stream (`LiveLineReach.stream_position`)."""
    if safety:
        staged = StagedPolicy(lambda obs: policy.act(obs) * DQ_MAX_RAD_S)
        return evaluate_through_layer(
            staged, source, n, seed, limit_s, progress=progress, on_reset=staged.start, position=position
        )
    staged = StagedPolicy(policy.act, unit_rad_s=DQ_MAX_RAD_S)
    task = dataclasses.replace(policy.task, time_limit_s=limit_s)
    return run_episodes(staged, source, n, task, seed, progress=progress, on_reset=staged.start, position=position)


@dataclass(frozen=True)
class EvalSetup:
    """What every chunk of an evaluation runs with (`harness.eval_chunks`); arguments of `evaluate_policy`."""

    policy: str
    scenarios: str
    seed: int
    safety: bool
    episode: int | None
    actor: str | None
    start: str | None
    limit_s: float


EVALUATED_CODE = ("core", "sim", "safety", "learn", "deploy", "harness")
"""The sources an evaluation's records depend on: chunks computed by other code are not reused."""


def run_eval_chunk(setup: EvalSetup, position: dict, n: int) -> list[EpisodeRecord]:
    """`n` episodes of an evaluation from `position` in its stream: in a worker, a Ray task or here."""
    policy = policy_under_test(Path(setup.policy), setup.actor)
    source = episodes_for(setup.scenarios, setup.episode, setup.start)
    return episode_records(policy, source, n, setup.seed, setup.safety, setup.limit_s, position=position)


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
    backend: Backend | None = None,
    parts_dir: Path | None = None,
    chunk_episodes: int = EVAL_CHUNK_EPISODES,
) -> dict:
    """The evaluation report (`learn.evaluate.summarize` and what ran). On a `backend` that cuts the
    work into chunks (`harness.eval_chunks`) the report is the same, episode by episode."""
    policy = policy_under_test(path, actor)
    source = episodes_for(scenarios, episode, start)  # a bad --episode is refused here, by name
    limit_s = episode_limit_for(scenarios, episode, start)
    if backend is not None and backend.chunked:
        setup = EvalSetup(str(path), scenarios, seed, safety, episode, actor, start, limit_s)
        meta = {
            **dataclasses.asdict(setup),
            "policy_sha256": file_sha256(path),
            "chunk_episodes": chunk_episodes,
            "code_sha256": code_fingerprint(EVALUATED_CODE),
        }
        recs = evaluate_in_chunks(
            run_eval_chunk,
            setup,
            source,
            seed,
            episodes,
            backend,
            chunk_size=chunk_episodes,
            progress=progress,
            parts_dir=parts_dir,
            meta=meta,
        )
    else:
        recs = episode_records(policy, source, episodes, seed, safety, limit_s, progress)
    s = summarize(recs)
    s.update({"policy": str(path), "scenarios": scenarios, "seed": seed, "algo": policy.algo, "safety": safety})
    s["start"] = start or ("ready" if fresh_scenes(scenarios, episode) else "listed")
    s["episode_time_limit_s"] = limit_s
    s["code_version"] = code_version()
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
