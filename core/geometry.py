"""Segment and capsule distances, vectorized over all pairs, with the gradients the filter needs.

A capsule is a segment (two end points) swept by a sphere of a radius. The surface distance of two
capsules is the distance between their segments minus both radii (negative when they overlap). Its
gradient with respect to the first segment's end points is ((1 - s) n, s n), with s the closest
point's parameter along that segment and n the unit vector from the other capsule's closest point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_EPS = 1e-12
_PARALLEL_SIN2 = 1e-14  # below an angle of 1e-7 rad: the parallel error is under 0.1 um per metre
_TINY = 1e-300


@dataclass(frozen=True)
class PairDistances:
    """Closest-point results for every pair (i of set A, j of set B); arrays are (N, M, ...)."""

    distance_m: np.ndarray
    """Surface distance (segment distance minus both radii), (N, M)."""
    s: np.ndarray
    """Parameter in [0, 1] of the closest point along segment A_i, (N, M)."""
    t: np.ndarray
    """Parameter in [0, 1] of the closest point along segment B_j, (N, M)."""
    point_a_m: np.ndarray
    """Closest point on segment A_i, (N, M, 3)."""
    point_b_m: np.ndarray
    """Closest point on segment B_j, (N, M, 3)."""
    normal: np.ndarray
    """Unit vector from point_b to point_a (any unit vector when they coincide), (N, M, 3)."""

    def gradient_a(self) -> np.ndarray:
        """d distance / d (end point 0, end point 1) of each A segment, (N, M, 2, 3).

        Chained with the end points' Jacobians (`Kinematics.points_and_jacobians`) this is the
        gradient of a clearance with respect to the joints.
        """
        n = self.normal
        return np.stack([(1.0 - self.s)[..., None] * n, self.s[..., None] * n], axis=-2)


class NumpyOps:
    """Element-wise primitives for `closest_parameters` on numpy arrays."""

    where = staticmethod(np.where)
    maximum = staticmethod(np.maximum)

    @staticmethod
    def clip01(x):
        return np.clip(x, 0.0, 1.0)


class CasadiOps:
    """Element-wise primitives for `closest_parameters` on CasADi expressions."""

    @staticmethod
    def where(cond, a, b):
        import casadi as ca

        return ca.if_else(cond, a, b)

    @staticmethod
    def maximum(a, b):
        import casadi as ca

        return ca.fmax(a, b)

    @staticmethod
    def clip01(x):
        import casadi as ca

        return ca.fmin(ca.fmax(x, 0.0), 1.0)


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def closest_parameters(ops, p1, d1, p2, d2, r=None):
    """Parameters (s, t) in [0, 1] of the closest points p1 + s d1 and p2 + t d2 of two segments.

    After Ericson, Real-Time Collision Detection, 5.1.9, written without branches so that it runs on
    whole arrays at once (numpy) and builds a differentiable expression graph (CasADi) alike. `ops`
    supplies where/maximum/clip01; points and directions are 3-tuples of components. Parallel and
    zero-length segments are handled: a zero-length segment acts as a point. `r`: p1 - p2 if the
    caller has it (a CasADi graph that simplified it symbolically gives the same bits from it).
    """
    if r is None:
        r = (p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2])
    a, e, f = _dot(d1, d1), _dot(d2, d2), _dot(d2, r)
    c, b = _dot(d1, r), _dot(d1, d2)
    denom = a * e - b * b
    a_safe, e_safe = ops.maximum(a, _EPS), ops.maximum(e, _EPS)
    # Parallel (denom ~ 0): any s works; take s = 0 as Ericson does. "Parallel" is relative
    # (denom = a e sin^2 of the angle): an absolute threshold took short, nearly parallel segments
    # as parallel and overstated their distance by up to length x angle (1.25 um found by hypothesis).
    par = ops.maximum(_PARALLEL_SIN2 * a * e, _TINY)
    s = ops.where(denom > par, ops.clip01((b * f - c * e) / ops.maximum(denom, _TINY)), 0.0)
    t = (b * s + f) / e_safe
    s = ops.where(t < 0.0, ops.clip01(-c / a_safe), ops.where(t > 1.0, ops.clip01((b - c) / a_safe), s))
    t = ops.clip01(t)
    # Point-like segments: B a point -> project it on A; A a point -> project it on B; both -> 0, 0.
    s = ops.where(e <= _EPS, ops.clip01(-c / a_safe), s)
    s = ops.where(a <= _EPS, 0.0, s)
    t = ops.where(a <= _EPS, ops.clip01(f / e_safe), t)
    t = ops.where(e <= _EPS, 0.0, t)
    return s, t


def segment_pair_distances(
    seg_a: np.ndarray, radius_a: np.ndarray, seg_b: np.ndarray, radius_b: np.ndarray
) -> PairDistances:
    """Distances between every capsule of A (N, 2, 3) and every capsule of B (M, 2, 3)."""
    p1 = seg_a[:, None, 0, :]
    d1 = seg_a[:, None, 1, :] - p1
    p2 = seg_b[None, :, 0, :]
    d2 = seg_b[None, :, 1, :] - p2
    comps = [tuple(np.broadcast_to(x[..., k], (len(seg_a), len(seg_b))) for k in range(3)) for x in (p1, d1, p2, d2)]
    s, t = closest_parameters(NumpyOps, *comps)
    ca = p1 + s[..., None] * d1
    cb = p2 + t[..., None] * d2
    diff = ca - cb
    dist = np.sqrt(np.einsum("...k,...k->...", diff, diff))
    up = np.array([0.0, 0.0, 1.0])
    normal = np.where(dist[..., None] > 1e-9, diff / np.maximum(dist, 1e-9)[..., None], up)
    surface = dist - radius_a[:, None] - radius_b[None, :]
    return PairDistances(surface, s, t, ca, cb, normal)


def point_segment_distance(point: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Distance of one point (3,) to each segment (M, 2, 3), (M,)."""
    p0 = seg[:, 0]
    d = seg[:, 1] - p0
    t = np.clip(np.einsum("mk,mk->m", point - p0, d) / np.maximum(np.einsum("mk,mk->m", d, d), _EPS), 0.0, 1.0)
    return np.linalg.norm(p0 + t[:, None] * d - point, axis=1)


def box_enclosing_capsule(center: np.ndarray, half_extents: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, float]:
    """The capsule along a box's longest axis that contains the whole box.

    Conservative on purpose: a clearance kept from the capsule is kept from the box. Returns the
    segment (2, 3) and the radius (the half-diagonal of the box's cross-section).
    """
    axis = int(np.argmax(half_extents))
    others = [i for i in range(3) if i != axis]
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    rot = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    direction = rot[:, axis] * half_extents[axis]
    radius = float(np.hypot(half_extents[others[0]], half_extents[others[1]]))
    return np.stack([center - direction, center + direction]), radius
