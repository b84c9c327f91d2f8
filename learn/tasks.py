"""The task and the episodes a run trains on, and those its policy is validated and evaluated on."""

from __future__ import annotations

import dataclasses

from hotstick.learn.config import TrainConfig
from hotstick.learn.far_phase import FarPhaseTargets
from hotstick.learn.near_hazard import NearHazardStarts
from hotstick.learn.revisit import FailureRevisits
from hotstick.sim.episodes import EpisodeSource, FamilyEpisodes, FixedEpisode, default_scenario
from hotstick.sim.task import RewardConfig, SimToReal, TaskConfig


def task_config_for(cfg: TrainConfig) -> TaskConfig:
    """The task a run trains on: the default task with the run's command-path options and reward."""
    reward = RewardConfig(
        collision=cfg.collision_penalty,
        near_clearance=cfg.near_clearance_penalty,
        line_contact=cfg.line_contact_penalty,
    )
    return dataclasses.replace(evaluation_task_for(cfg), reward=reward)


def evaluation_task_for(cfg: TrainConfig) -> TaskConfig:
    """The task a run's policy is validated and evaluated on: its command path, the standard reward
    (the outcome does not depend on the reward; the mean return then compares across runs)."""
    sim2real = dataclasses.replace(SimToReal(), action_delay_steps=cfg.action_delay_steps)
    return TaskConfig(jerk_limited=cfg.jerk_limited, sim2real=sim2real)


def episode_source_for(cfg: TrainConfig) -> EpisodeSource:
    """The episodes of the run's setting, as the periodic evaluation and snapshot selection meet them."""
    if cfg.mode == "single":
        return FixedEpisode(default_scenario(cfg.family), 0)
    return FamilyEpisodes(cfg.family, start=cfg.start)


def training_source_for(cfg: TrainConfig) -> EpisodeSource:
    """The training episodes: the setting's, with targets moved past the nearest phase when
    `far_phase_targets` > 0, starts moved near a hazard when `near_hazard_starts` > 0 and failed
    episodes revisited, as they were, when `revisit_failures` > 0."""
    source = episode_source_for(cfg)
    if cfg.far_phase_targets > 0:
        source = FarPhaseTargets(source, cfg.family, cfg.far_phase_targets, start=cfg.start)
    if cfg.near_hazard_starts > 0:
        source = NearHazardStarts(source, cfg.family, cfg.near_hazard_starts, cfg.near_hazard_band_m)
    if cfg.revisit_failures > 0:
        return FailureRevisits(source, cfg.revisit_failures, cfg.revisit_pool, cfg.revisit_tries)
    return source
