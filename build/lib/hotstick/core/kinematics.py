"""Forward kinematics and Jacobians of the UR10 in CasADi: the one source of kinematics.

The symbolic expressions are public so the safety filter can differentiate through them; compiled
CasADi Functions (`core.compiled`) are called from numpy everywhere else.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from hotstick.core.compiled import CompiledFunction
from hotstick.core.robot import DH_A_M, DH_ALPHA_RAD, DH_D_M, N_JOINTS, Capsule, RobotDescription


def dh_transform(q: ca.SX, d: float, a: float, alpha: float) -> ca.SX:
    """Standard DH link transform Rz(q) Tz(d) Tx(a) Rx(alpha) as a 4x4 SX matrix."""
    cq, sq = ca.cos(q), ca.sin(q)
    ca_, sa = float(np.cos(alpha)), float(np.sin(alpha))
    # Exact zeros keep the expression graph small (alpha is 0 or +-pi/2).
    ca_ = 0.0 if abs(ca_) < 1e-12 else ca_
    sa = 0.0 if abs(sa) < 1e-12 else sa
    return ca.vertcat(
        ca.horzcat(cq, -sq * ca_, sq * sa, a * cq),
        ca.horzcat(sq, cq * ca_, -cq * sa, a * sq),
        ca.horzcat(0.0, sa, ca_, d),
        ca.horzcat(0.0, 0.0, 0.0, 1.0),
    )


def link_transform_numeric(i: int) -> np.ndarray:
    """The constant part Tz(d_i) Tx(a_i) Rx(alpha_i) of link i (0-based), as a numpy 4x4."""
    d, a, al = DH_D_M[i], DH_A_M[i], DH_ALPHA_RAD[i]
    c, s = np.cos(al), np.sin(al)
    return np.array([[1, 0, 0, a], [0, c, -s, 0], [0, s, c, d], [0, 0, 0, 1.0]])


@dataclass(frozen=True)
class SymbolicArm:
    """The arm's kinematics as CasADi expressions of q (6) and the tool's (length, radius) (2).

    Built once per capsule set and shared: tools differ by parameter values, not by graphs, so
    compiled functions serve every tool.
    """

    q: ca.SX
    tool: ca.SX
    frames: tuple[ca.SX, ...]
    points: ca.SX
    """(n_points, 3): both end points of each capsule, then the tip."""
    radii: tuple[ca.SX | float, ...]
    """Per capsule; the tool's is the symbol tool[1]."""


@lru_cache(maxsize=4)
def symbolic_arm(arm_capsules: tuple[Capsule, ...]) -> SymbolicArm:
    q = ca.SX.sym("q", N_JOINTS)
    tool = ca.SX.sym("tool", 2)  # length_m, radius_m (0, 0 without a tool)
    frames = [ca.SX.eye(4)]
    for i in range(N_JOINTS):
        frames.append(frames[-1] @ dh_transform(q[i], DH_D_M[i], DH_A_M[i], DH_ALPHA_RAD[i]))
    pts = []
    for cap in arm_capsules:
        t = frames[cap.frame]
        for p in (cap.point_a_m, cap.point_b_m):
            pts.append(t[:3, :3] @ ca.DM(p) + t[:3, 3])
    flange = frames[N_JOINTS]
    tip = flange[:3, 3] + flange[:3, 2] * tool[0]
    pts += [flange[:3, 3], tip, tip]  # tool capsule (flange to tip), then the tip itself
    radii = (*tuple(c.radius_m for c in arm_capsules), tool[1])
    return SymbolicArm(q, tool, tuple(frames), ca.horzcat(*pts).T, radii)


@lru_cache(maxsize=4)
def _functions(arm_capsules: tuple[Capsule, ...]) -> tuple[CompiledFunction, CompiledFunction, CompiledFunction]:
    s = symbolic_arm(arm_capsules)
    flat = ca.reshape(s.points.T, -1, 1)  # x0 y0 z0 x1 ...
    # Outputs are dense and row-major (CasADi flattens column-major, so transpose first): numpy
    # then reshapes them without a copy.
    jac = ca.densify(ca.jacobian(flat, s.q))
    frames = ca.densify(ca.vertcat(*[ca.reshape(f.T, 16, 1) for f in s.frames]))
    return (
        CompiledFunction(ca.Function("hs_points", [s.q, s.tool], [ca.densify(flat)])),
        CompiledFunction(ca.Function("hs_points_jac", [s.q, s.tool], [ca.densify(flat), ca.reshape(jac.T, -1, 1)])),
        CompiledFunction(ca.Function("hs_frames", [s.q], [frames])),
    )


class Kinematics:
    """Frames, capsule segments, tool tip and their Jacobians for one robot description.

    Point layout: for each capsule of `robot.all_capsules` its two end points, then the tool tip
    (the flange origin when no tool is mounted). `points(q)` returns them as an (n_points, 3) array.
    The symbolic graph (`symbolic`) is shared by all tools; `tool_params` holds this robot's values.
    """

    def __init__(self, robot: RobotDescription) -> None:
        self.robot = robot
        self.capsules = robot.all_capsules
        self.n_capsules = len(self.capsules)
        self.n_points = 2 * self.n_capsules + 1
        tool = robot.tool
        self.tool_params = np.array([tool.length_m, tool.radius_m] if tool is not None else [0.0, 0.0])
        self.symbolic = symbolic_arm(robot.capsules)
        self.q = self.symbolic.q
        self._points_fn, self._points_jac_fn, self._frames_fn = _functions(robot.capsules)

    def points(self, q: np.ndarray) -> np.ndarray:
        """Capsule end points and tip, (n_points, 3), base frame, metres."""
        return self._points_fn(q, self.tool_params)[0].reshape(self.n_points, 3)

    def points_and_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (n_points, 3) and their Jacobians d point / d q, (n_points, 3, 6)."""
        p, j = self._points_jac_fn(q, self.tool_params)
        return p.reshape(self.n_points, 3), j.reshape(self.n_points, 3, N_JOINTS)

    def segments(self, q: np.ndarray) -> np.ndarray:
        """Capsule segments, (n_capsules, 2, 3)."""
        return self.points(q)[:-1].reshape(self.n_capsules, 2, 3)

    def tip(self, q: np.ndarray) -> np.ndarray:
        """Tool tip (or flange origin), (3,)."""
        return self.points(q)[-1]

    def tip_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Positional Jacobian of the tip, (3, 6)."""
        return self.points_and_jacobians(q)[1][-1]

    def frames(self, q: np.ndarray) -> np.ndarray:
        """Homogeneous transforms of DH frames 0..6 in the base frame, (7, 4, 4)."""
        return self._frames_fn(q)[0].reshape(N_JOINTS + 1, 4, 4)
