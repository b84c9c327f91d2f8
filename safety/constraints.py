"""Clearance constraint rows for the safety filter: distances and their Jacobians in joint space.

One row per (capsule, hazard) pair and one per capsule for the ground, all from `core`'s CasADi
kinematics and capsule distances (the same expressions the observation uses), differentiated
symbolically and compiled once per scene shape. Each row i has a required minimum d_min_i:

- conductive arm capsule to each energized conductor: MAD + position uncertainty + margin;
- arm capsule and tool to each obstacle, the links past the elbow to the ground: the contact margin;
- the tool to every conductor but its target: the contact margin + position uncertainty (conductors
  lie up to that far from where they were surveyed; obstacles are where the scene says);
- the tool to its target conductor: touching allowed, pushing into it not (`target_touch_m`).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from hotstick.core.compiled import CompiledFunction
from hotstick.core.geometry import CasadiOps, closest_parameters
from hotstick.core.kinematics import Kinematics, SymbolicArm
from hotstick.core.observation import N_ARM, N_CAPS
from hotstick.core.robot import ARM_CAPSULES, N_JOINTS, SELF_PAIRS
from hotstick.core.scene import SceneGeometry

NO_LIMIT = -1e9  # d_min of a row that constrains nothing (OSQP takes it as -inf in practice)


_cache: dict[tuple, CompiledFunction] = {}


def _closest(a0: ca.SX, d1: ca.SX, b0: ca.SX, d2: ca.SX, r: ca.SX | None = None) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """Closest-point parameters of two segments (start, direction), their difference vector and its
    norm (`r`: a0 - b0, if the caller has it)."""
    comps = [tuple(v[k] for k in range(3)) for v in (a0, d1, b0, d2)]
    s_, t_ = closest_parameters(CasadiOps, *comps, r=None if r is None else tuple(r[k] for k in range(3)))
    diff = a0 + s_ * d1 - (b0 + t_ * d2)
    # The tiny term keeps the gradient finite when the segments touch.
    return s_, t_, diff, ca.sqrt(ca.sumsqr(diff) + 1e-18)


def hazard_row(a0: ca.SX, d1: ca.SX, j0: ca.SX, j1: ca.SX, hazard: ca.SX, radius) -> tuple[ca.SX, ca.SX]:
    """One capsule (start a0, direction d1 = a1 - a0, the ends' Jacobians j0, j1, 3 x 6 each) against
    one hazard (segment start, end, radius: 7): the distance beyond both radii and its gradient (6 x 1).
    The direction is an input because a graph of the arm simplifies a1 - a0 symbolically (the tool's
    a1 is a0 plus its axis times its length), which rounds differently from the subtraction.

    The gradient of a capsule distance is n' ((1 - s) J_a0 + s J_a1) (n the unit vector between the
    closest points, s the closest point's parameter): exact wherever the distance is differentiable,
    and ~5x cheaper to evaluate than differentiating through the closest-point computation."""
    p2, d2 = hazard[0:3], hazard[3:6] - hazard[0:3]
    s_, _, diff, norm = _closest(a0, d1, p2, d2)
    n = diff / norm
    return norm - radius - hazard[6], ((1 - s_) * (n.T @ j0) + s_ * (n.T @ j1)).T


def ground_row(z0: ca.SX, z1: ca.SX, jz0: ca.SX, jz1: ca.SX, radius) -> tuple[ca.SX, ca.SX]:
    """One capsule's height above the ground (z = 0) beyond its radius, from its end points' heights
    and their gradients (1 x 6), and its gradient."""
    low = ca.if_else(z0 <= z1, 0.0, 1.0)  # which end is lower
    return ca.fmin(z0, z1) - radius, ((1 - low) * jz0 + low * jz1).T


def self_row(
    a: tuple[ca.SX, ca.SX, ca.SX, ca.SX],
    b: tuple[ca.SX, ca.SX, ca.SX, ca.SX],
    radius_a,
    radius_b,
    r: ca.SX | None = None,
) -> tuple[ca.SX, ca.SX]:
    """Two of the arm's own capsules, each (start, direction, the ends' Jacobians) as in `hazard_row`:
    their distance beyond both radii and its gradient (both capsules move); `r`: a0 - b0, if known."""
    a0, d1, ja0, ja1 = a
    b0, d2, jb0, jb1 = b
    s_, t_, diff, norm = _closest(a0, d1, b0, d2, r)
    n = diff / norm
    jac_a = (1 - s_) * ja0 + s_ * ja1
    jac_b = (1 - t_) * jb0 + t_ * jb1
    return norm - radius_a - radius_b, (n.T @ (jac_a - jac_b)).T


def capsule_ends(arm: SymbolicArm) -> list[tuple[ca.SX, ca.SX, ca.SX, ca.SX]]:
    """Per capsule: its end points (3 x 1) and their Jacobians (3 x 6), as expressions of arm.q."""
    pts = arm.points
    out = []
    for i in range(len(arm.radii)):
        a0, a1 = pts[2 * i, :].T, pts[2 * i + 1, :].T
        out.append((a0, a1, ca.jacobian(a0, arm.q), ca.jacobian(a1, arm.q)))
    return out


def rows_sx(
    arm: SymbolicArm, hazards: ca.SX, arm_capsule_names: tuple[str, ...] = ()
) -> tuple[list[ca.SX], list[ca.SX]]:
    """Row distances and their gradients (6 x 1 each) as expressions of arm.q, arm.tool, hazards, in
    the rows' order: each capsule against each hazard, each capsule to the ground, the self pairs."""
    n_hazards = hazards.shape[0]
    arm_capsule_names = arm_capsule_names or CAPSULE_NAMES
    ends = capsule_ends(arm)
    rows, grads = [], []
    for i, radius in enumerate(arm.radii):
        a0, a1, j0, j1 = ends[i]
        for j in range(n_hazards):
            d, g = hazard_row(a0, a1 - a0, j0, j1, hazards[j, :].T, radius)
            rows.append(d)
            grads.append(g)
    for i, radius in enumerate(arm.radii):
        a0, a1 = ends[i][0], ends[i][1]
        d, g = ground_row(a0[2], a1[2], ca.jacobian(a0[2], arm.q), ca.jacobian(a1[2], arm.q), radius)
        rows.append(d)
        grads.append(g)
    for i, j in self_pair_indices(arm_capsule_names):
        (a0, a1, ja0, ja1), (b0, b1, jb0, jb1) = ends[i], ends[j]
        d, g = self_row((a0, a1 - a0, ja0, ja1), (b0, b1 - b0, jb0, jb1), arm.radii[i], arm.radii[j])
        rows.append(d)
        grads.append(g)
    return rows, grads


def self_pair_indices(names: tuple[str, ...]) -> list[tuple[int, int]]:
    return [(names.index(a), names.index(b)) for a, b in SELF_PAIRS]


CAPSULE_NAMES = (*(c.name for c in ARM_CAPSULES), "tool")


@dataclass(frozen=True)
class RowKind:
    """What one row of `rows_sx` measures: a capsule against hazard `hazard`, a capsule above the
    ground, or self pair `pair` (two capsules)."""

    kind: str
    """'hazard', 'ground' or 'self'."""
    capsules: tuple[int, ...]
    hazard: int = -1
    pair: int = -1


def row_kinds(n_capsules: int, n_hazards: int, rows: np.ndarray) -> list[RowKind]:
    """The kind of each of `rows` (indices into `rows_sx`'s order), and the capsules it moves with."""
    pairs = self_pair_indices(CAPSULE_NAMES)
    out = []
    for r in (int(x) for x in rows):
        if r < n_capsules * n_hazards:
            c, j = divmod(r, n_hazards)
            out.append(RowKind("hazard", (c,), hazard=j))
        elif r < n_capsules * n_hazards + n_capsules:
            out.append(RowKind("ground", (r - n_capsules * n_hazards,)))
        else:
            k = r - n_capsules * n_hazards - n_capsules
            out.append(RowKind("self", tuple(pairs[k]), pair=k))
    return out


def _rows_function(arm: SymbolicArm, n_hazards: int) -> ca.Function:
    hazards = ca.SX.sym("hazards", n_hazards, 7)
    rows, grads = rows_sx(arm, hazards)
    return ca.Function(
        f"hs_safety_rows_{n_hazards}h",
        [arm.q, arm.tool, ca.reshape(hazards.T, -1, 1)],
        [ca.densify(ca.vertcat(*rows)), ca.densify(ca.vertcat(*grads))],  # grads: row-major (n_rows, 6)
    )


@dataclass(frozen=True)
class RowNames:
    names: tuple[str, ...]

    def __getitem__(self, i: int) -> str:
        return self.names[i]


class ClearanceRows:
    """d(q) and dd/dq for every row, and each row's d_min, for one scene and target conductor."""

    def __init__(
        self,
        kinematics: Kinematics,
        scene: SceneGeometry,
        *,
        clearance_m: float,
        contact_margin_m: float,
        target_conductor: int = -1,
        target_touch_m: float = 0.0,
        position_uncertainty_m: float = 0.0,
        self_margin_m: float | None = None,
    ) -> None:
        """`self_margin_m` is kept between the arm's own links (default: `contact_margin_m`).
        `position_uncertainty_m` widens the tool's rows to the conductors it must not touch: the
        true conductor may lie that much nearer than the surveyed one the rows see (verify-safety's
        10,000-episode run found the tool stopped 30 mm from a surveyed non-target conductor, pressed
        on the true one for 1.25 s). The arm's rows to energized conductors carry it in `clearance_m`."""
        self.kin, self.scene = kinematics, scene
        nc, h = scene.n_conductors, scene.n_conductors + len(scene.obstacle_names)
        key = (kinematics.robot.capsules, h)
        if key not in _cache:
            _cache[key] = CompiledFunction(_rows_function(kinematics.symbolic, h))
        self._fn = _cache[key]
        table = np.concatenate([scene.hazard_segments_m.reshape(-1, 6), scene.hazard_radii_m[:, None]], axis=1)
        self._hazards = table.ravel()
        pairs = self_pair_indices(tuple(c.name for c in kinematics.capsules))
        self.n_rows = N_CAPS * h + N_CAPS + len(pairs)
        self.tool_off_conductor_m = contact_margin_m + position_uncertainty_m
        """What the tool keeps from a conductor it must not touch (every one but its target)."""
        d_min = np.full(self.n_rows, NO_LIMIT)
        names = []
        hazard_names = [f"conductor {n}" for n in scene.conductor_names] + list(scene.obstacle_names)
        caps = [c.name for c in kinematics.capsules]
        for i in range(N_CAPS):
            for j in range(h):
                r = i * h + j
                names.append(f"{caps[i]} / {hazard_names[j]}")
                if j < nc:
                    if i < N_ARM:
                        d_min[r] = clearance_m
                    elif j != target_conductor:
                        d_min[r] = self.tool_off_conductor_m
                    elif kinematics.tool_params[0] > 0:
                        # The tool may touch its conductor but not push into it: a blocked tool with
                        # its setpoints running on makes the drives wrench the arm (seen in
                        # verify-safety: 1.4 m of tracking error, then the wrist inside the MAD).
                        d_min[r] = target_touch_m
                elif i < N_ARM or kinematics.tool_params[0] > 0:
                    d_min[r] = contact_margin_m
        for i in range(N_CAPS):
            names.append(f"{caps[i]} / ground")
            # Every capsule keeps off the ground. The shoulder and upper arm sit near it by construction
            # but never closer than 0.049 m and 0.063 m at their base ends, so the margin holds there.
            if i < N_ARM or kinematics.tool_params[0] > 0:
                d_min[N_CAPS * h + i] = contact_margin_m
        own = contact_margin_m if self_margin_m is None else self_margin_m
        for k, (i, j) in enumerate(pairs):
            names.append(f"{caps[i]} / {caps[j]}")
            if j < N_ARM or kinematics.tool_params[0] > 0:
                d_min[N_CAPS * h + N_CAPS + k] = own
        self.d_min = d_min
        self.target_row = (
            (N_CAPS - 1) * h + target_conductor if 0 <= target_conductor < nc and kinematics.tool_params[0] > 0 else -1
        )
        """The tool's row to its target conductor (-1 without a target or a tool)."""
        self.active = d_min > NO_LIMIT / 2
        self.names = RowNames(tuple(names))
        self.is_conductor_row = np.zeros(self.n_rows, bool)
        for i in range(N_ARM):
            self.is_conductor_row[i * h : i * h + nc] = True
        # Which capsules each row's distance moves with (one, or both of a self pair): a row changes
        # no faster than the capsules' points move (the monitor's bound between its stop samples).
        self.is_hazard_row = np.zeros(self.n_rows, bool)
        self.is_hazard_row[: N_CAPS * h] = True  # capsule to conductor or obstacle (not ground, not self)
        self.is_self_row = np.zeros(self.n_rows, bool)
        self.is_self_row[N_CAPS * h + N_CAPS :] = True  # between two of the arm's own capsules
        self.row_capsules = np.zeros((self.n_rows, N_CAPS))
        for i in range(N_CAPS):
            self.row_capsules[i * h : (i + 1) * h, i] = 1.0
            self.row_capsules[N_CAPS * h + i, i] = 1.0
        for k, (i, j) in enumerate(pairs):
            self.row_capsules[N_CAPS * h + N_CAPS + k, [i, j]] = 1.0

    def evaluate(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (n_rows,) and their Jacobians (n_rows, 6) at q."""
        d, jt = self._fn(q, self.kin.tool_params, self._hazards)
        return d, jt.reshape(self.n_rows, N_JOINTS)
