"""The stack as the simulator runs it: at each episode's start a planned transfer to a pose the policy
was trained from (`safety.transfer`), then the learned policy, shown the joints as it knows them.

The controller does the same on its own (`deploy.controller`); this is its counterpart for
`hotstick eval` (alone and through the layer) and `verify-safety`'s trained policy. A start already
in the ready envelope needs no transfer: the policy acts from the first step, exactly as before.
A start from which no transfer is found stays where it is, as the controller refuses it (an
incomplete episode), and the episode's record says why.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hotstick.core.observation import SLICES
from hotstick.core.robot import N_JOINTS
from hotstick.safety.filter import SafetyConfig, filter_rows
from hotstick.safety.transfer import (
    JointSpacePlanner,
    PlanStatus,
    Transfer,
    TransferConfig,
    in_ready_envelope,
    policy_view,
    revolutions_from_ready,
)
from hotstick.sim.families import EPISODE_S

Policy = Callable[[np.ndarray], np.ndarray]
"""Raw observation (float32) -> joint velocity, in the caller's unit (`StagedPolicy.unit_rad_s`)."""


class StagedPolicy:
    """Call `start(task)` after each reset, then call it with each observation."""

    def __init__(
        self,
        policy: Policy,
        unit_rad_s: np.ndarray | float = 1.0,
        transfer: TransferConfig | None = None,
        safety: SafetyConfig | None = None,
    ) -> None:
        """`unit_rad_s`: what one unit of `policy`'s output is in rad/s (the speed limits for the
        task's normalized actions, 1 for rad/s); the transfer's commands are given in it, the
        policy's passed on untouched."""
        self.policy = policy
        self.unit_rad_s = unit_rad_s
        self.cfg = transfer or TransferConfig()
        self.safety = safety or SafetyConfig()
        self._planners: dict[tuple[int, int], tuple[object, JointSpacePlanner]] = {}
        self.transfer: Transfer | None = None
        self.status = PlanStatus.IN_ENVELOPE
        """How the current episode started: no transfer needed, a transfer, or no path found."""
        self.moving = True
        """False when the start was refused: the arm stays where it is."""
        self.transfer_steps = 0
        """Observations answered by the transfer in this episode."""
        self.revolutions_rad = np.zeros(N_JOINTS)
        """Taken off the joint angles the policy is shown (`safety.transfer.policy_view`)."""

    def _planner(self, task) -> JointSpacePlanner:
        # One planner per scene and target (a planner holds the scene's compiled rows). The scenario
        # is held beside it, so its id cannot be reused by a later scene while the entry lives.
        key = (id(task.scenario), task.target_conductor)
        held = self._planners.get(key)
        if held is None or held[0] is not task.scenario:
            if len(self._planners) > 8:
                self._planners.clear()
            rows = filter_rows(
                task.kinematics,
                task.surveyed,
                task.scenario.position_uncertainty_m,
                task.target_conductor,
                self.safety,
            )
            held = self._planners[key] = (task.scenario, JointSpacePlanner(rows, self.cfg, self.safety))
        return held[1]

    def start(self, task) -> str:
        """Plan the transfer of the task's new episode from its start configuration; how it starts."""
        plan = self._planner(task).plan(task.episode.q0_rad)
        self.status = plan.status
        self.moving = plan.ok
        self.transfer = Transfer(plan, self.cfg) if plan.status == PlanStatus.OK else None
        self.transfer_steps = 0
        self.revolutions_rad = revolutions_from_ready(task.episode.q0_rad)
        return plan.status.value

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if not self.moving:
            return np.zeros(N_JOINTS)  # the controller refuses such a start: the arm stays where it is
        if self.transfer is not None:
            v = self.transfer.command(obs[SLICES["q_rad"]])
            if v is not None:
                self.transfer_steps += 1
                return v / self.unit_rad_s
            self.transfer = None  # the handoff: the policy takes over where the arm stands
            self.revolutions_rad = revolutions_from_ready(obs[SLICES["q_rad"]])
        if not np.any(self.revolutions_rad):
            return self.policy(obs)
        shown = np.array(obs, np.float32, copy=True)
        shown[SLICES["q_rad"]] = policy_view(obs[SLICES["q_rad"]], self.revolutions_rad)
        return self.policy(shown)


def episode_limit_s(episode) -> float:
    """An episode's simulated time limit: the policy's 10 s from the ready envelope; from anywhere
    else the transfer's time on top (`sim.families.EPISODE_S`)."""
    return EPISODE_S["ready"] if in_ready_envelope(episode.q0_rad) else EPISODE_S["any"]
