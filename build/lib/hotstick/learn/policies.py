"""A trained policy as evaluation runs it: from a checkpoint, with the task it was trained on.

A checkpoint's deterministic policy maps a raw observation to a normalized action. Its task is the
command path its training config names (`learn.tasks.evaluation_task_for`), so a policy is judged on
the path it learned. A config recorded before an option existed takes the value training had then
(`learn.config.BEFORE_THE_OPTION`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from hotstick.learn.agents import load_agent
from hotstick.learn.config import BEFORE_THE_OPTION, TrainConfig, from_jsonable
from hotstick.learn.tasks import evaluation_task_for
from hotstick.sim.task import TaskConfig

Policy = Callable[[np.ndarray], np.ndarray]
"""Raw observation (float32) -> normalized action in [-1, 1]."""


def load_policy(path: Path, actor: str | None = None) -> tuple[Policy, TrainConfig]:
    """A checkpoint's deterministic policy and its training config. `actor` ("online" or "target")
    overrides the run's deployed actor, as in `learn.agents.load_agent`."""
    agent, cfg, ck = load_agent(path, older_layout_ok=True, actor=actor)
    rng = np.random.default_rng(0)
    n = ck["layout"].size  # a policy of an older layout gets the fields it was trained on
    return (lambda obs: agent.act(obs[:n], rng, explore=False)), cfg


def deployed_actor_of(algo: str, training_config: dict | None) -> str | None:
    """Which DDPG actor an artifact holds, from its training config (a config from before the option
    holds the online one); None for DQN or an artifact that does not say."""
    if training_config is None or algo == "dqn":
        return None
    return training_config.get("deployed_actor", BEFORE_THE_OPTION["deployed_actor"])


def task_for_training_config(training_config: dict | None) -> TaskConfig:
    """The task a policy was trained on (its command-path options), for its evaluation; the default
    task for an artifact that does not say."""
    if training_config is None:
        return TaskConfig()
    known = {k: v for k, v in training_config.items() if k in TrainConfig.__dataclass_fields__}
    return evaluation_task_for(from_jsonable(known))
