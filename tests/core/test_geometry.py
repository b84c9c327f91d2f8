import casadi as ca
import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hotstick.core.geometry import (
    CasadiOps,
    box_enclosing_capsule,
    closest_parameters,
    point_segment_distance,
    segment_pair_distances,
)


def brute_force(a, b, n=801):
    s = np.linspace(0, 1, n)
    pa = a[0] + s[:, None] * (a[1] - a[0])
    pb = b[0] + s[:, None] * (b[1] - b[0])
    return np.linalg.norm(pa[:, None] - pb[None], axis=-1).min()


coord = st.floats(-2, 2, allow_nan=False)
segment = st.lists(coord, min_size=6, max_size=6).map(lambda v: np.array(v).reshape(2, 3))


@settings(max_examples=300, deadline=None)
@given(segment, segment)
@example(  # short and nearly parallel: an absolute parallel threshold overstated this by 1.25 um
    a=np.array([0.0, 0.0, -1.8125, 0.0, 0.0, -1.75]).reshape(2, 3),
    b=np.array([0.0, 1e-05, -2.0, 0.0, 0.0, -1.5]).reshape(2, 3),
)
def test_segment_distance_matches_brute_force(a, b):
    d = segment_pair_distances(a[None], np.zeros(1), b[None], np.zeros(1)).distance_m[0, 0]
    ref = brute_force(a, b)
    # The exact minimum is never above a sampled one, and sampling at 1/800 is close to it.
    span = np.linalg.norm(a[1] - a[0]) + np.linalg.norm(b[1] - b[0])
    assert d <= ref + 1e-6  # segments under 1 um long are treated as points
    assert ref - d <= span / 800 + 1e-9


def test_parallel_degenerate_and_crossing_cases():
    x = np.array([[0.0, 0, 0], [1, 0, 0]])
    cases = [
        (x, x + [0, 1, 0], 1.0),  # parallel, overlapping span
        (x, x + [3, 1, 0], np.hypot(2, 1)),  # parallel, apart
        (x, np.array([[0.5, -1, 1], [0.5, 1, 1]]), 1.0),  # skew, crossing above
        (x, np.array([[2.0, 0, 0], [2.0, 0, 0]]), 1.0),  # a point
        (np.array([[0.0, 0, 0], [0, 0, 0]]), np.array([[1.0, 1, 0], [1, 1, 0]]), np.sqrt(2)),  # two points
    ]
    for a, b, expected in cases:
        got = segment_pair_distances(a[None], np.zeros(1), b[None], np.zeros(1)).distance_m[0, 0]
        assert abs(got - expected) < 1e-12, (a, b, got)


def test_radii_are_subtracted_and_gradient_is_the_normal():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 2, 3))
    b = rng.normal(size=(4, 2, 3))
    ra, rb = rng.uniform(0, 0.1, 5), rng.uniform(0, 0.1, 4)
    pd = segment_pair_distances(a, ra, b, rb)
    bare = segment_pair_distances(a, np.zeros(5), b, np.zeros(4))
    np.testing.assert_allclose(pd.distance_m, bare.distance_m - ra[:, None] - rb[None, :])
    # d distance / d a0 = (1 - s) n, checked by moving a0 a little.
    i, j, h = 2, 1, 1e-7
    n = pd.normal[i, j]
    moved = a.copy()
    moved[i, 0] += h * n
    d2 = segment_pair_distances(moved, ra, b, rb).distance_m[i, j]
    assert abs((d2 - pd.distance_m[i, j]) / h - (1 - pd.s[i, j])) < 1e-5


def test_gradient_with_respect_to_both_end_points_matches_finite_differences():
    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(6, 2, 3)), rng.normal(size=(3, 2, 3))
    ra, rb = np.full(6, 0.05), np.full(3, 0.02)
    pd = segment_pair_distances(a, ra, b, rb)
    grad = pd.gradient_a()
    h = 1e-7
    for end in (0, 1):
        for k in range(3):
            moved = a.copy()
            moved[:, end, k] += h
            fd = (segment_pair_distances(moved, ra, b, rb).distance_m - pd.distance_m) / h
            np.testing.assert_allclose(grad[:, :, end, k], fd, atol=1e-5)


def test_casadi_graph_gives_the_same_parameters_as_numpy():
    rng = np.random.default_rng(4)
    syms = [ca.SX.sym(n, 3) for n in ("p1", "d1", "p2", "d2")]
    s, t = closest_parameters(CasadiOps, *[tuple(v[k] for k in range(3)) for v in syms])
    fn = ca.Function("st", syms, [s, t])
    for _ in range(200):
        a, b = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
        if rng.random() < 0.2:
            b = a + rng.normal(size=3)  # parallel
        pd = segment_pair_distances(a[None], np.zeros(1), b[None], np.zeros(1))
        cs, ct = fn(a[0], a[1] - a[0], b[0], b[1] - b[0])
        pa = a[0] + float(cs) * (a[1] - a[0])
        pb = b[0] + float(ct) * (b[1] - b[0])
        assert abs(np.linalg.norm(pa - pb) - pd.distance_m[0, 0]) < 1e-9


def test_box_capsule_contains_every_corner_and_point_distance():
    rng = np.random.default_rng(5)
    for _ in range(50):
        c, h, yaw = rng.normal(size=3), rng.uniform(0.02, 1.0, 3), rng.uniform(-np.pi, np.pi)
        seg, r = box_enclosing_capsule(c, h, yaw)
        rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        for corner in np.array(np.meshgrid(*[[-1, 1]] * 3)).T.reshape(-1, 3):
            p = c + rot @ (corner * h)
            assert point_segment_distance(p, seg[None])[0] <= r + 1e-12
