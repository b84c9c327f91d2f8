"""The monitor's compiled check of a stop: every row's slack at the setpoint and the stop's samples, and
the bound between samples (see `safety.monitor`), in one call.

Outputs (`OUTPUTS`): the lowest slack over rows and samples, per interval the lowest bound between its
two samples over the rows to conductors and obstacles, the joints' least room to their limits, each
row's closest sample (for a skipped row, a lower bound on it: only a row whose threshold can rise, never
skipped, is read), and how many rows were evaluated in full.

With `broad_phase` (the default) a row is evaluated at the samples only where it can matter. From a
lower bound on its distance at the setpoint (its capsule's and hazard's bounding spheres, or the exact
height for the ground) less its capsules' reach over the joints' largest travel in the whole stop, a
row whose slack stays above `BROAD_PHASE_MARGIN_M` at every sample and between them is skipped, unless
that bound comes below the lowest slack (or an interval's lowest bound) of the rows that were evaluated:
then it is evaluated after all. A row a tight start holds below its threshold is always evaluated. So
every output is the one of all rows evaluated (`broad_phase` False), to the bit: the minima, and the
closest sample of every row whose threshold can rise.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import DDDQ_MAX_RAD_S3, DDQ_MAX_RAD_S2, DH_A_M, DH_D_M, N_JOINTS, Q_MAX_RAD, Q_MIN_RAD, Capsule
from hotstick.safety.constraints import (
    CAPSULE_NAMES,
    ClearanceRows,
    capsule_ends,
    hazard_row,
    row_kinds,
    self_pair_indices,
    self_row,
)

BROAD_PHASE_MARGIN_M = 1e-3
"""A row is skipped only if its slack stays this far above zero everywhere on the stop."""
OUTPUTS = ("lowest", "per_interval", "room", "closest", "evaluated")


def capsule_reach_m(capsules: tuple[Capsule, ...]) -> np.ndarray:
    """(n_capsules, 6): an upper bound, over all configurations, on the distance of any point of each
    capsule from the axis of each joint (0 where the joint does not move it). Joint j turns DH frames
    j+1.. about the z axis through frame j's origin; a point fixed in frame f lies within the DH
    links' translations (|(d_i, a_i)| for i = j..f-1) plus its offset in frame f of that origin."""
    link = np.hypot(DH_D_M, DH_A_M)
    reach = np.zeros((len(capsules), N_JOINTS))
    for c, cap in enumerate(capsules):
        offset = max(float(np.linalg.norm(cap.point_a_m)), float(np.linalg.norm(cap.point_b_m)))
        for j in range(cap.frame):
            reach[c, j] = float(link[j : cap.frame].sum()) + offset
    return reach


def joint_travel_bound(v0, v1, dt, a, fabs=np.abs, fmin=np.minimum, fmax=np.maximum):
    """The largest distance each joint can travel in dt, from speed |v0| to |v1|, with |acceleration|
    <= a: the integral of the highest |v| those allow (it rises at a from both ends to a peak).
    Elementwise; numpy by default, CasADi with its fabs, fmin and fmax."""
    u0, u1 = fabs(v0), fabs(v1)
    t_peak = fmin(fmax((u1 - u0 + a * dt) / (2 * a), 0.0), dt)
    peak = u0 + a * t_peak
    return 0.5 * (t_peak * (u0 + peak) + (dt - t_peak) * (peak + u1))


def _row_function(kind: str, n_caps_row: int, n: int, swept: bool, name: str) -> ca.Function:
    """One row's distances at the n samples from its capsules' ends there (a0, a1, a1 - a0 per sample;
    a0 - b0 too for a self pair): [lowest slack, the n - 1 bounds between samples (inf unless
    `swept`), closest distance]."""
    ends = [ca.SX.sym(f"ends{c}", 9, n) for c in range(n_caps_row)]
    r_ab = ca.SX.sym("r_ab", 3, n) if kind == "self" else None
    hz = ca.SX.sym("hazard", 7)
    radius = [ca.SX.sym(f"radius{c}") for c in range(n_caps_row)]
    floor = ca.SX.sym("floor")
    spans = ca.SX.sym("spans", 1, n - 1)  # the row's reach times each joint's travel, per interval
    zeros = ca.SX(3, N_JOINTS)
    d = []
    for k in range(n):
        e = [x[:, k] for x in ends]
        if kind == "hazard":
            d.append(hazard_row(e[0][0:3], e[0][6:9], zeros, zeros, hz, radius[0])[0])
        elif kind == "ground":
            d.append(ca.fmin(e[0][2], e[0][5]) - radius[0])
        else:
            pa, pb = (e[0][0:3], e[0][6:9], zeros, zeros), (e[1][0:3], e[1][6:9], zeros, zeros)
            d.append(self_row(pa, pb, radius[0], radius[1], r_ab[:, k])[0])
    d = ca.horzcat(*d)
    slack = d - floor
    between = 0.5 * (slack[:, :-1] + slack[:, 1:] - spans) if swept else ca.DM.inf(1, n - 1)
    closest = d[0]
    for k in range(1, n):
        closest = ca.fmin(closest, d[k])
    args = [*ends, *([r_ab] if r_ab is not None else []), *([hz] if kind == "hazard" else []), *radius, floor, spans]
    return ca.Function(name, args, [ca.densify(ca.vertcat(ca.mmin(slack), between.T, closest))])


def stop_check_function(
    kin: Kinematics,
    n_hazards: int,
    rows: ClearanceRows,
    active: np.ndarray,
    n: int,
    *,
    broad_phase: bool = True,
) -> ca.Function:
    """(qs, vs: 6 x n, the setpoint and its stop's samples; a0: the setpoint's acceleration; dt: time
    between samples; tool; hazards; floor: each active row's threshold now; d_min: its full threshold;
    reach: n_active x 6 row-major, the rows' capsules' reach) -> `OUTPUTS`."""
    arm = kin.symbolic
    n_caps, n_act = len(arm.radii), len(active)
    kinds = row_kinds(n_caps, n_hazards, active)
    swept = [bool(rows.is_hazard_row[r]) for r in active]
    qs, vs = ca.SX.sym("qs", N_JOINTS, n), ca.SX.sym("vs", N_JOINTS, n)
    a0, dt = ca.SX.sym("a0", N_JOINTS), ca.SX.sym("dt")
    hazards = ca.SX.sym("hazards", n_hazards, 7)
    floor, d_min = ca.SX.sym("floor", n_act), ca.SX.sym("d_min", n_act)
    reach = ca.SX.sym("reach", n_act * N_JOINTS)
    haz_flat = ca.reshape(hazards.T, -1, 1)

    # Between samples (`safety.monitor`): each row's slack stays >= (s0 + s1 - L) / 2, with L its
    # capsules' reach times each joint's largest travel over the interval.
    acc = ca.repmat(ca.DM(DDQ_MAX_RAD_S2 * (1 + 1e-3)), 1, n - 1)
    travel = joint_travel_bound(vs[:, :-1], vs[:, 1:], dt, acc, ca.fabs, ca.fmin, ca.fmax)
    # No joint is faster anywhere in a stop than |v0| + a0^2 / (2 j) (an acceleration still pushing on
    # ramps down at the jerk limit first; a braking one only slows it): a joint at rest does not move
    # at all, however long the interval.
    top = ca.fabs(vs[:, 0]) + a0 * a0 / (2 * ca.DM(DDDQ_MAX_RAD_S3 * (1 - 1e-3)))
    travel = ca.fmin(travel, dt * ca.repmat(top, 1, n - 1))
    r = ca.reshape(reach, N_JOINTS, n_act).T
    spans = r @ travel  # (rows, intervals)
    room = ca.fmin(qs - ca.repmat(ca.DM(Q_MIN_RAD), 1, n), ca.repmat(ca.DM(Q_MAX_RAD), 1, n) - qs)

    # Each capsule's ends at each sample, and a0 - b0 of each self pair (from the arm's graph, where
    # the differences are simplified as in `rows_sx`).
    ends = capsule_ends(arm)
    pairs = self_pair_indices(CAPSULE_NAMES)
    per_cap = [ca.vertcat(a0_, a1_, a1_ - a0_) for a0_, a1_, _, _ in ends]
    r_pairs = [ends[i][0] - ends[j][0] for i, j in pairs]
    at = ca.Function("ends_at", [arm.q, arm.tool], [*per_cap, *r_pairs])
    samples = [at(qs[:, k], arm.tool) for k in range(n)]
    cap_ends = [ca.horzcat(*[s[c] for s in samples]) for c in range(n_caps)]  # (9, n) each
    pair_r = [ca.horzcat(*[s[n_caps + k] for s in samples]) for k in range(len(pairs))]

    # Lower bounds: the distance at the setpoint (bounding spheres; the ground's exact height), less
    # the reach over the whole stop's travel, then per interval less half its span.
    total = ca.sum2(travel)
    mid = [(e[0:3, 0] + 0.5 * e[6:9, 0], 0.5 * ca.norm_2(e[6:9, 0])) for e in cap_ends]
    lb = []
    for k in kinds:
        kind, caps, j = k.kind, k.capsules, k.hazard
        c = caps[0]
        if kind == "hazard":
            h = hazards[j, :].T
            hm, hh = 0.5 * (h[0:3] + h[3:6]), 0.5 * ca.norm_2(h[3:6] - h[0:3])
            lb.append(ca.norm_2(mid[c][0] - hm) - mid[c][1] - hh - arm.radii[c] - h[6])
        elif kind == "ground":
            lb.append(ca.fmin(cap_ends[c][2, 0], cap_ends[c][5, 0]) - arm.radii[c])
        else:
            a, b = caps
            lb.append(ca.norm_2(mid[a][0] - mid[b][0]) - mid[a][1] - mid[b][1] - arm.radii[a] - arm.radii[b])
    # Less a nanometre: a bound that is exact (collinear segments, no travel) must not round above the
    # row's own value, or a skipped row could raise a minimum by an ulp.
    low = ca.vertcat(*lb) - floor - r @ total - 1e-9 if n_act else ca.DM.zeros(0, 1)
    low_between = ca.repmat(low, 1, n - 1) - 0.5 * spans
    m = BROAD_PHASE_MARGIN_M
    tight = floor < d_min
    worst_between = low_between[:, 0]
    for k in range(1, n - 1):
        worst_between = ca.fmin(worst_between, low_between[:, k])
    clear = (low >= m) * (worst_between >= m) if n_act else ca.DM.zeros(0, 1)
    far = (1 - tight) * clear if broad_phase else ca.DM.zeros(n_act, 1)
    far_values = ca.horzcat(low, ca.if_else(ca.repmat(ca.DM(swept), 1, n - 1), low_between, np.inf), low + floor)

    sx_in = [qs, vs, a0, dt, arm.tool, haz_flat, floor, d_min, reach]
    shared = ca.Function(
        "hs_monitor_shared",
        sx_in,
        [ca.densify(x) for x in (*cap_ends, *pair_r, spans, far, far_values, ca.mmin(room))],
    )
    mx_in = [ca.MX.sym(shared.name_in(i), shared.sparsity_in(i)) for i in range(len(sx_in))]
    out = shared(*mx_in)
    cap_mx, pair_mx = out[:n_caps], out[n_caps : n_caps + len(pairs)]
    spans_mx, far_mx, far_values_mx, room_mx = out[n_caps + len(pairs) :]
    tool, haz_mx, floor_mx = mx_in[4], mx_in[5], mx_in[6]

    def radius(c):
        return tool[1] if c == n_caps - 1 else ca.MX(float(arm.radii[c]))

    width = n + 1
    functions: dict[tuple, tuple[ca.Function, ca.Function]] = {}

    def switches(kind, caps, is_swept):
        key = (kind, caps, is_swept)
        if key not in functions:
            name = f"hs_monitor_row_{kind}_{'_'.join(map(str, caps))}{'_swept' if is_swept else ''}_{n}s"
            exact = _row_function(kind, len(caps), n, is_swept, name)
            ins = [ca.MX.sym(exact.name_in(i), exact.sparsity_in(i)) for i in range(exact.n_in())]
            skip = ca.Function(f"{name}_skip", ins, [ca.DM.inf(width, 1)])
            first = ca.Function.conditional(f"{name}_first", [skip], exact)
            given, kept = ca.MX.sym("given", width), ca.MX.sym("kept", width)
            bound = ca.Function(f"{name}_bound", [given, kept, *ins], [given])
            keep = ca.Function(f"{name}_keep", [given, kept, *ins], [kept])
            exact2 = ca.Function(f"{name}_again", [given, kept, *ins], [exact(*ins)])
            functions[key] = (first, ca.Function.conditional(f"{name}_second", [bound, keep], exact2))
        return functions[key]

    args, firsts = [], []
    for p, row in enumerate(kinds):
        kind, caps, j = row.kind, row.capsules, row.hazard
        a = [cap_mx[c] for c in caps]
        if kind == "self":
            a.append(pair_mx[row.pair])
        if kind == "hazard":
            a.append(haz_mx[7 * j : 7 * j + 7])
        a += [radius(c) for c in caps] + [floor_mx[p], spans_mx[p, :]]
        first, _ = switches(kind, caps, swept[p])
        args.append(a)
        firsts.append(first(1 - far_mx[p], *a))  # index 0: skipped (inf), else evaluated
    if not n_act:
        lowest, per_interval = ca.MX(np.inf), ca.MX(ca.DM.inf(n - 1, 1))
        closest, evaluated = ca.MX(0, 1), ca.MX(0)
    else:
        first_all = ca.horzcat(*firsts)  # (n + 1, rows)
        low_near = ca.mmin(first_all[0, :])
        between_near = [ca.mmin(first_all[1 + k, :]) for k in range(n - 1)]
        finals, again = [], []
        for p, row in enumerate(kinds):
            kind, caps = row.kind, row.capsules
            fv = far_values_mx[p, :].T
            # A skipped row's bounds must not come below what the evaluated rows give.
            short = fv[0] < low_near
            for k in range(n - 1):
                short = short + (fv[1 + k] < between_near[k])
            needed = far_mx[p] * (short > 0)
            _, second = switches(kind, caps, swept[p])
            # index 0: the bounds stand in; 1: the first evaluation is kept; 2: evaluated now.
            finals.append(second((1 - far_mx[p]) + 2 * needed, fv, firsts[p], *args[p]))
            again.append(needed)
        final = ca.horzcat(*finals)
        lowest = ca.mmin(final[0, :])
        per_interval = ca.vertcat(*[ca.mmin(final[1 + k, :]) for k in range(n - 1)])
        closest = final[n, :].T
        evaluated = ca.sum1(1 - far_mx) + ca.sum1(ca.vertcat(*again))
    return ca.Function(
        f"hs_monitor_check_{n_hazards}h_{n_act}r_{n}s{'' if broad_phase else '_all'}",
        mx_in,
        [lowest, per_interval, room_mx, closest, evaluated],
    )
