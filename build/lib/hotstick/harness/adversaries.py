"""The nominal policies built to break the safety layer, and the drive model they run through.

    random      uniform random joint velocities
    greedy      the tip driven straight at the nearest energized conductor (or obstacle)
    ram         every joint at full speed in the direction that closes the nearest clearance fastest
    limits      every joint at full speed toward its upper limit
    chatter     full speed, sign flipped every policy step

Each is a function (observation, policy step index) -> joint velocity in rad/s. The layer runs at
the physics rate between one of them and the simulated drives (`drive_to_setpoint`), in the
verification (`harness.verify`), the recorded regression cases (`harness.safety_cases`) and the
safety bench.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hotstick.core.observation import SLICES
from hotstick.core.robot import DQ_MAX_RAD_S, DRIVE_POSITION_GAIN_PER_S, N_JOINTS
from hotstick.safety.filter import SafetyConfig
from hotstick.safety.layer import SafetyLayer

ADVERSARIES = ("random", "greedy", "ram", "limits", "chatter")
"""The nominal policies of a verification, in the order its episodes cycle through them."""

NominalPolicy = Callable[[np.ndarray, int], np.ndarray]
"""(observation, policy step index) -> joint velocity, rad/s."""


class LayerPerScene:
    """One SafetyLayer per scene and target conductor, rebuilt when the task moves to another scene.

    The scenario is compared by identity with the one held (an id() could be reused by a later scene
    once the old one is freed; holding it prevents that)."""

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self.scenario = None
        self.target = None
        self.layer: SafetyLayer | None = None

    def __call__(self, task) -> SafetyLayer:
        if self.scenario is not task.scenario or self.target != task.target_conductor:
            sc = task.scenario
            self.scenario, self.target = sc, task.target_conductor
            self.layer = SafetyLayer(
                task.kinematics,
                task.surveyed,
                position_uncertainty_m=sc.position_uncertainty_m,
                target_conductor=task.target_conductor,
                config=self.config,
            )
        return self.layer


def _nearest_hazard_vector(obs: np.ndarray) -> np.ndarray:
    """The observation's vector to the nearest energized conductor, or to the nearest obstacle
    when the scene has none (zero vectors are absent hazards)."""
    vecs = obs[SLICES["conductor_vec_m"]].reshape(-1, 3)
    if not np.any(vecs):
        vecs = obs[SLICES["obstacle_vec_m"]].reshape(-1, 3)
    norms = np.linalg.norm(vecs, axis=1)
    return vecs[int(np.argmin(np.where(norms == 0, np.inf, norms)))]


def nominal_policy(kind: str, rng: np.random.Generator, task, layer: SafetyLayer) -> NominalPolicy:
    """The adversary `kind` (one of `ADVERSARIES`) for the task's current episode."""
    if kind == "random":
        return lambda obs, k: rng.uniform(-1, 1, N_JOINTS) * DQ_MAX_RAD_S
    if kind == "limits":
        return lambda obs, k: DQ_MAX_RAD_S.copy()
    if kind == "chatter":
        sign = rng.choice([-1.0, 1.0], N_JOINTS)
        return lambda obs, k: sign * DQ_MAX_RAD_S * (1 if k % 2 == 0 else -1)
    if kind == "greedy":
        kin = task.kinematics

        def greedy(obs: np.ndarray, k: int) -> np.ndarray:
            q = obs[SLICES["q_rad"]].astype(float)
            direction = _nearest_hazard_vector(obs)
            v = np.linalg.pinv(kin.tip_jacobian(q)) @ (2.0 * direction / max(1e-6, np.linalg.norm(direction)))
            return np.clip(v, -DQ_MAX_RAD_S, DQ_MAX_RAD_S)

        return greedy
    if kind == "ram":

        def ram(obs: np.ndarray, k: int) -> np.ndarray:
            slack, grad, _ = layer.filter.clearance_slack(obs[SLICES["q_rad"]].astype(float))
            # Full speed down the gradient of the clearance with the least room left.
            return -np.sign(grad[int(np.argmin(slack))]) * DQ_MAX_RAD_S

        return ram
    raise ValueError(f"unknown nominal policy {kind!r}: one of {', '.join(ADVERSARIES)}")


def drive_to_setpoint(physics, setpoint) -> None:
    """One physics step with the drives following `setpoint` as a position loop would: its velocity
    plus a correction of the following error, within the joints' speed limits."""
    q = physics.data.qpos[:N_JOINTS]
    cmd = setpoint.dq_rad_s + DRIVE_POSITION_GAIN_PER_S * (setpoint.q_rad - q)
    physics.data.ctrl[:] = np.clip(cmd, -DQ_MAX_RAD_S, DQ_MAX_RAD_S)
    physics.step()
