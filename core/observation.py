"""The observation: one function from joint state, scene and target to the policy's input vector.

The simulator and the controller both call `ObservationBuilder.build`; its layout (names and sizes,
in order) is data (`LAYOUT`) that the ONNX artifact carries, so a controller can refuse a policy
trained on another layout.

Per capsule (the seven conductive arm capsules, then the tool) the vector holds how far the nearest
hazard is and where it is: for the arm, the margin to the nearest energized conductor beyond the
minimum approach distance; for arm and tool, the distance to the nearest obstacle (obstacles, the
ground, and for the tool every conductor but its target). Vectors run from the capsule's closest
point to the hazard's, and everything is clipped to `RANGE_M`: what is farther is "far".

The whole computation (kinematics, every capsule-hazard distance, the nearest-hazard reductions) is
one CasADi expression graph per scene shape (numbers of conductors and obstacles; the geometry and
the tool are inputs), compiled to C once per machine (`core.compiled`): a few microseconds a call,
where the same in numpy costs ~170 us.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import casadi as ca
import numpy as np

from hotstick.core.compiled import CompiledFunction
from hotstick.core.geometry import CasadiOps, closest_parameters
from hotstick.core.kinematics import Kinematics, SymbolicArm
from hotstick.core.robot import N_JOINTS
from hotstick.core.scene import SceneGeometry

RANGE_M = 1.5
"""Distances and vectors beyond this are reported as this far: the policy needs nearby hazards."""
N_ARM = 7
N_CAPS = N_ARM + 1
NO_HAZARD_M = 1e3
"""Stands for "no such hazard" where a finite distance is needed: inside the graph, and as the margin
reported for a scene without energized conductors (whose true margin is +inf)."""
_FREE = (0, 2, 3)  # inputs that change every call: q, dq, target


@dataclass(frozen=True)
class ObservationLayout:
    """Names and sizes of the observation's parts, in order."""

    fields: tuple[tuple[str, int], ...]
    version: str = "hotstick.obs/2"

    @property
    def size(self) -> int:
        return sum(n for _, n in self.fields)

    def slices(self) -> dict[str, slice]:
        out, i = {}, 0
        for name, n in self.fields:
            out[name] = slice(i, i + n)
            i += n
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"version": self.version, "size": self.size, "fields": [[n, k] for n, k in self.fields]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObservationLayout:
        return cls(tuple((str(n), int(k)) for n, k in d["fields"]), str(d["version"]))

    def mismatch(self, policy: ObservationLayout) -> str | None:
        """Why this (the builder's) layout cannot feed a policy trained on `policy`, or None.

        A layout whose fields are the leading fields of this one is fed those (`policy.size` first
        entries): layouts only ever grow at the end, so a policy trained before a field was added
        keeps running unchanged. Anything else (a field renamed, resized, reordered, or one this
        builder does not have) is refused, naming the first difference."""
        for i, (mine, theirs) in enumerate(zip(self.fields, policy.fields)):
            if mine != theirs:
                return f"observation field {i}: policy {theirs[0]}[{theirs[1]}], controller {mine[0]}[{mine[1]}]"
        if len(policy.fields) > len(self.fields):
            extra = ", ".join(f"{n}[{k}]" for n, k in policy.fields[len(self.fields) :])
            return f"observation fields: the policy also wants {extra}, which this controller does not build"
        if len(policy.fields) == len(self.fields) and policy.version != self.version:
            return f"observation layout version: policy {policy.version!r}, controller {self.version!r}"
        return None


LAYOUT = ObservationLayout(
    (
        ("q_rad", N_JOINTS),
        ("dq_rad_s", N_JOINTS),
        ("tip_xyz_m", 3),
        ("tip_to_target_m", 3),
        ("conductor_margin_m", N_ARM),
        ("conductor_vec_m", N_ARM * 3),
        ("obstacle_distance_m", N_CAPS),
        ("obstacle_vec_m", N_CAPS * 3),
        ("last_command_rad_s", N_JOINTS),
        # Added in obs/2: with jerk-limited commands the setpoint's acceleration is part of the state
        # (a joint at the same speed may be speeding up or braking); obs/1 policies get the fields above.
        ("setpoint_accel_rad_s2", N_JOINTS),
    )
)
SLICES = LAYOUT.slices()
_N_GEO = SLICES["last_command_rad_s"].start  # the part the compiled graph computes
_CMD, _ACC = SLICES["last_command_rad_s"], SLICES["setpoint_accel_rad_s2"]


@dataclass(frozen=True)
class Clearances:
    """Unclipped clearances of one configuration, for rewards, termination and safety checks."""

    conductor_margin_m: np.ndarray
    """Per arm capsule: surface distance to the nearest energized conductor minus the MAD, (7,).
    +inf when the scene has no conductors."""
    obstacle_distance_m: np.ndarray
    """Per capsule (arm then tool): surface distance to the nearest obstacle or ground, (8,)."""
    tip_xyz_m: np.ndarray
    ground_distance_m: np.ndarray
    """Per capsule: height of its lowest surface point above the ground, (8,). The shoulder and upper
    arm sit near the ground by construction; shaping terms leave them out."""

    @property
    def min_conductor_margin_m(self) -> float:
        return float(self.conductor_margin_m.min())


def pair_distances_sx(arm: SymbolicArm, hazards: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Surface distance (N_CAPS, H) and closest-point vectors (3 SX of (N_CAPS, H)) as expressions of
    `arm.q`, `arm.tool` and the hazard table `hazards` (H, 7): p0 xyz, p1 xyz, radius per row."""
    n_h = hazards.shape[0]
    pts = arm.points
    dist = ca.SX.zeros(N_CAPS, n_h)
    vx, vy, vz = (ca.SX.zeros(N_CAPS, n_h) for _ in range(3))
    for i, radius in enumerate(arm.radii):
        a0, a1 = pts[2 * i, :], pts[2 * i + 1, :]
        p1 = (a0[0], a0[1], a0[2])
        d1 = (a1[0] - a0[0], a1[1] - a0[1], a1[2] - a0[2])
        for j in range(n_h):
            h = hazards[j, :]
            p2 = (h[0], h[1], h[2])
            d2 = (h[3] - h[0], h[4] - h[1], h[5] - h[2])
            s, t = closest_parameters(CasadiOps, p1, d1, p2, d2)
            diff = [p2[k] + t * d2[k] - p1[k] - s * d1[k] for k in range(3)]
            # The tiny term keeps the gradient finite when the segments touch.
            norm = ca.sqrt(diff[0] ** 2 + diff[1] ** 2 + diff[2] ** 2 + 1e-18)
            dist[i, j] = norm - radius - h[6]
            vx[i, j], vy[i, j], vz[i, j] = diff
    return dist, (vx, vy, vz)


def _nearest(cands: list[tuple[ca.SX, ca.SX]]) -> tuple[ca.SX, ca.SX]:
    """The smallest distance of a list of (distance, vector) and its vector."""
    best, vec = cands[0]
    for d, v in cands[1:]:
        take = d < best
        best = ca.if_else(take, d, best)
        vec = ca.if_else(take, v, vec)
    return best, vec


def _clip(x: ca.SX) -> ca.SX:
    return ca.fmin(ca.fmax(x, -RANGE_M), RANGE_M)


def _clip_norm(v: ca.SX) -> ca.SX:
    return v * ca.fmin(1.0, RANGE_M / ca.fmax(ca.norm_2(v), 1e-9))


def _build_function(arm: SymbolicArm, n_cond: int, n_obst: int) -> ca.Function:
    q, dq, target = arm.q, ca.SX.sym("dq", N_JOINTS), ca.SX.sym("target", 3)
    hazards = ca.SX.sym("hazards", n_cond + n_obst, 7)
    tool_skip = ca.SX.sym("tool_skip", n_cond)  # 1 for the target conductor: the tool may touch it
    clearance = ca.SX.sym("clearance")
    dist, (vx, vy, vz) = pair_distances_sx(arm, hazards)
    pts = arm.points
    tip = pts[-1, :].T

    margins, c_vecs, o_dists, o_vecs, grounds = [], [], [], [], []
    for i, radius in enumerate(arm.radii):
        vec = [ca.vertcat(vx[i, j], vy[i, j], vz[i, j]) for j in range(n_cond + n_obst)]
        if i < N_ARM:
            if n_cond:
                m, v = _nearest([(dist[i, j] - clearance, vec[j]) for j in range(n_cond)])
            else:
                m, v = ca.SX(NO_HAZARD_M), ca.SX.zeros(3)
            margins.append(m)
            c_vecs.append(v)
        cands = [(dist[i, j], vec[j]) for j in range(n_cond, n_cond + n_obst)]
        if i == N_ARM:
            cands += [(dist[i, j] + NO_HAZARD_M * tool_skip[j], vec[j]) for j in range(n_cond)]
        a, b = pts[2 * i, :], pts[2 * i + 1, :]
        low = ca.fmin(a[2], b[2])
        cands.append((low - radius, ca.vertcat(0.0, 0.0, -low)))
        grounds.append(low - radius)
        d, v = _nearest(cands)
        o_dists.append(d)
        o_vecs.append(v)

    margin = ca.vertcat(*margins)
    o_dist = ca.vertcat(*o_dists)
    obs = ca.vertcat(
        q,
        dq,
        tip,
        target - tip,
        _clip(margin),
        *[_clip_norm(v) for v in c_vecs],
        _clip(o_dist),
        *[_clip_norm(v) for v in o_vecs],
    )
    return ca.Function(
        f"hs_observation_{n_cond}c{n_obst}o",
        [q, arm.tool, dq, target, ca.reshape(hazards.T, -1, 1), tool_skip, clearance],
        [ca.densify(obs), ca.densify(margin), ca.densify(o_dist), ca.densify(tip), ca.densify(ca.vertcat(*grounds))],
    )


class ObservationBuilder:
    """Builds observations and clearances for one robot, in any scene set with `set_scene`."""

    _cache: ClassVar[dict[tuple, CompiledFunction]] = {}

    def __init__(self, kinematics: Kinematics, scene: SceneGeometry) -> None:
        if kinematics.n_capsules != N_CAPS:
            raise ValueError(f"observation expects {N_CAPS} capsules, kinematics has {kinematics.n_capsules}")
        self.kin = kinematics
        self._key: tuple | None = None
        self.set_scene(scene)

    def set_scene(self, scene: SceneGeometry) -> None:
        """Switch scenes; the graph is rebuilt only for a scene of a new shape (hazard counts)."""
        self.scene = scene
        nc, no = scene.n_conductors, len(scene.obstacle_names)
        key = (self.kin.robot.capsules, nc, no)
        if key not in self._cache:
            self._cache[key] = CompiledFunction(_build_function(self.kin.symbolic, nc, no))
        if self._key != key:
            # Buffers of this builder's own: its scene stays bound while other builders of the same
            # shape (the task's true scene beside its surveyed one) evaluate the same function.
            self._fn, self._key = self._cache[key].twin(), key
        self._bound_target: int | None = None  # the new scene's inputs are bound on the next build
        table = np.concatenate([scene.hazard_segments_m.reshape(-1, 6), scene.hazard_radii_m[:, None]], axis=1)
        self._hazards = table.ravel()
        self._clearance = np.array([scene.clearance_m])
        self._nc = nc
        self._tool_skip = {-1: np.zeros(nc)}
        for j in range(nc):
            self._tool_skip[j] = np.eye(nc)[j]

    def _bind(self, target_conductor: int) -> None:
        fn = self._fn
        fn.bind(1, self.kin.tool_params)
        fn.bind(4, self._hazards)
        fn.bind(5, self._tool_skip[target_conductor])
        fn.bind(6, self._clearance)
        self._bound_target = target_conductor

    def build(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        target_xyz: np.ndarray,
        target_conductor: int = -1,
        last_command_rad_s: np.ndarray | None = None,
        setpoint_accel_rad_s2: np.ndarray | None = None,
    ) -> tuple[np.ndarray, Clearances]:
        """The observation vector (float64, `LAYOUT`) and the clearances it was built from.

        `last_command_rad_s` is the setpoint velocity most recently sent to the drives and
        `setpoint_accel_rad_s2` that setpoint's acceleration (zeros at rest, and the acceleration zero
        without jerk limiting): with a command in flight, (q, dq) alone do not say where the arm is going."""
        with self._fn.lock:  # a builder may be used from more than one thread (the arm's clock too)
            if self._bound_target != target_conductor:
                self._bind(target_conductor)
            geo, margin, o_dist, tip, ground = self._fn.call_free(_FREE, q, dq, target_xyz)
        obs = np.empty(LAYOUT.size)
        obs[:_N_GEO] = geo
        obs[_CMD] = 0.0 if last_command_rad_s is None else last_command_rad_s
        obs[_ACC] = 0.0 if setpoint_accel_rad_s2 is None else setpoint_accel_rad_s2
        if self._nc == 0:
            margin[:] = np.inf
        return obs, Clearances(margin, o_dist, tip, ground)
