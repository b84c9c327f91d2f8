"""Numerical inverse kinematics on `core.kinematics` points (damped least squares).

Used to prove targets reachable (the scenario generator keeps a target only when a configuration
reaches it with clearance) and by scripted motions. Not a controller: no limits on the path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import Q_MAX_RAD, Q_MIN_RAD


@dataclass(frozen=True)
class IkResult:
    q_rad: np.ndarray
    error_m: float
    converged: bool
    iterations: int


def solve_point_ik(
    kin: Kinematics,
    point_indices: list[int],
    goals_m: np.ndarray,
    q_seed: np.ndarray,
    *,
    tol_m: float = 1e-4,
    max_iterations: int = 150,
    damping: float = 0.02,
    max_step_rad: float = 0.35,
) -> IkResult:
    """Move the chosen kinematic points (indices into `kin.points`) onto `goals_m` (k, 3).

    Two points of the tool axis (flange origin and tip) fix the tip position and tool direction;
    the tip alone fixes the position only.
    """
    q = np.array(q_seed, dtype=float)
    goals = np.asarray(goals_m, dtype=float).reshape(len(point_indices), 3)
    err_norm = np.inf
    for it in range(1, max_iterations + 1):
        p, jac = kin.points_and_jacobians(q)
        err = (goals - p[point_indices]).ravel()
        err_norm = float(np.max(np.abs(err)))
        if err_norm < tol_m:
            return IkResult(q, err_norm, True, it)
        j = jac[point_indices].reshape(-1, q.size)
        step = j.T @ np.linalg.solve(j @ j.T + damping**2 * np.eye(j.shape[0]), err)
        scale = max(1.0, float(np.max(np.abs(step))) / max_step_rad)
        q = np.clip(q + step / scale, Q_MIN_RAD, Q_MAX_RAD)
    return IkResult(q, err_norm, False, max_iterations)
