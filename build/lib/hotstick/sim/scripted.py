"""A scripted reach: joint-space motion to an inverse-kinematics goal. No learning, no avoidance.

Used where a policy is not given (render, demo) and as a baseline that shows what the scene asks of
a policy: a straight joint-space path can cut through clearance that a learned one must go around.
"""

from __future__ import annotations

import numpy as np

from hotstick.core.observation import SLICES
from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS
from hotstick.core.scenario import Episode, Scenario
from hotstick.sim.families import EpisodeSampler


class ScriptedReach:
    """obs -> normalized joint velocity toward a goal configuration, slowing near it."""

    def __init__(self, scenario: Scenario, episode: Episode, seed: int = 0, gain_per_s: float = 2.0) -> None:
        family = "liveline" if scenario.conductors else "paper"
        sampler = EpisodeSampler(scenario, family)
        goal = sampler.goal_configuration(episode, np.random.default_rng(seed))
        self.goal_q_rad = goal
        self.gain = gain_per_s

    @property
    def has_goal(self) -> bool:
        return self.goal_q_rad is not None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.goal_q_rad is None:
            return np.zeros(N_JOINTS)
        q = np.asarray(obs[SLICES["q_rad"]], dtype=float)
        dq = self.gain * (self.goal_q_rad - q)
        # Scale the whole vector (not per joint) so the joints arrive together, on a straight line.
        scale = max(1.0, float(np.max(np.abs(dq) / (0.5 * DQ_MAX_RAD_S))))
        return dq / scale / DQ_MAX_RAD_S
