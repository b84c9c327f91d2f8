"""The safety filter's per-cycle evaluation: one compiled call from the setpoint to the QP's data.

From (q, v_prev, v_nom, dq, ddq) and the scene's bound inputs, it gives every constrained row's slack,
both barrier rows of each (rate and stop, see `safety.filter`) normalized in the QP's variables with
their right-hand sides, whether each could bind this cycle (`excess` > 0), the joint velocity box,
the cost vector and the flags the filter acts on.

Two builds of the same quantities:

- with `broad_phase` False, every row is evaluated at the setpoint, at its stop's end and one cycle
  on: the reference.
- with `broad_phase` (the default), it first bounds, for each row, how far its distance can move this cycle
  (its gradient's size at the setpoint and at the stop's end from the capsule points' Jacobians, its
  change along the stop from the capsules' reach, `stop_check.capsule_reach_m`). A row that provably
  cannot bind (both barrier rows' `excess` <= 0), cannot trip the stop look-ahead and is not flat
  and unsatisfiable is not evaluated further: its barrier rows are marked unable to bind (excess -1)
  with zero coefficients. Every other row runs the reference's arithmetic (a conditional call in the
  generated C), so the filter's QP, commands and flags are the reference's; what differs is only
  what the filter never reads: the excess, QP rows and right-hand sides of rows that cannot bind (by
  value, not by sign), the value of the finiteness sum (not whether it is finite) and the count of rows
  evaluated. On the bench's liveline cycles about 40 % of
  the ~84 rows are evaluated in full.

Both evaluate each row from its capsules' end points, their differences and Jacobians as values
computed once per configuration (`_CapsuleEnds`), not inlined with the kinematics in one graph.
"""

from __future__ import annotations

import hashlib

import casadi as ca
import numpy as np

from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import DDDQ_MAX_RAD_S3, DDQ_MAX_RAD_S2, DQ_MAX_RAD_S, N_JOINTS, Q_MAX_RAD, Q_MIN_RAD
from hotstick.safety.config import SafetyConfig
from hotstick.safety.constraints import (
    CAPSULE_NAMES,
    capsule_ends,
    ground_row,
    hazard_row,
    row_kinds,
    rows_sx,
    self_pair_indices,
    self_row,
)

MID_STOP_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""Where along a stop (fractions of its joint-space displacement) the rows that must hold over the whole
stop are looked at, besides its end; the closest of these is kept (see `_mid_stop_rows`)."""
WHOLE_STOP_CLEAR_M = 0.01
"""... while the row is this far beyond its requirement: closer, the tool touches its line and may
slide along it."""
BROAD_PHASE_MARGIN_M = 1e-3
"""A row is skipped only with this much to spare in each of its bounds (floating-point rounding in the
bounds is ~1e-15 m; the margin also keeps a skipped row's slack well above zero)."""
OUTPUTS = (
    "slack",
    "excess",
    "rows",
    "rhs",
    "rhs_braking",
    "box_l",
    "box_u",
    "qvec",
    "lo",
    "hi",
    "flags",
    "aim",
)
"""The cycle function's outputs, in order (see `SafetyFilter.cycle_terms`)."""


def stop_speed(room, a, j, sqrt=np.sqrt):
    """The highest speed from which a joint can still stop within `room` with acceleration limit a and
    jerk limit j, from any acceleration up to a toward the limit: solves v^2/(2a) + v a/j = room.

    v^2/(2a) alone (constant deceleration) ignores the jerk-limited ramps, and the monitor, which checks
    the true jerk-limited stop, then refused setpoints the filter had allowed near a joint limit. The
    term v a/j covers ramping a full acceleration down and the deceleration up (each a/j long)."""
    c = a / j
    return a * (sqrt(c * c + 2.0 * room / a) - c)


def stop_displacement(v, acc, a, j):
    """Signed travel of the time-optimal jerk-limited stop from velocity v and acceleration acc to rest
    (CasADi expressions, elementwise): Ruckig's stop in the velocity interface, which the monitor checks.

    With v >= 0 (the other sign mirrors it) the jerk is bang-bang. Normally the acceleration ramps
    down to a peak deceleration -A (A = sqrt(j v + acc^2 / 2), held at -a if that is larger) and back
    to zero. When the joint is already braking so hard that ramping the deceleration out would carry
    the speed through zero (acc < 0 and j v < acc^2 / 2), the acceleration instead ramps up through
    zero to a small peak and back: the speed dips below zero and returns. The earlier estimate always
    ramped the acceleration to zero first, exact when it pushes the joint on but up to 0.15 rad long
    for a joint already braking: the filter then guarded a stop end the arm never reached, while the
    true one crept into the monitor's threshold (12 of 30 paper episodes braked so)."""
    sgn = ca.if_else(v >= 0, 1.0, -1.0)
    vn, an = sgn * v, sgn * acc

    def phase(p, w, c, jerk, t):  # constant jerk for t from position p, velocity w, acceleration c
        return p + w * t + c * t * t / 2 + jerk * t * t * t / 6, w + c * t + jerk * t * t / 2

    # Decelerating peak: -j down to -peak, hold at -a if the peak is capped, +j back to zero.
    peak = ca.fmin(ca.sqrt(j * vn + an * an / 2), a)
    t1 = (an + peak) / j
    p1, v1 = phase(0.0, vn, an, -j, t1)
    t2 = ca.fmax(0.0, (v1 - peak * peak / (2 * j)) / ca.fmax(peak, 1e-12))
    p2, v2 = phase(p1, v1, -peak, 0.0, t2)
    p_down, _ = phase(p2, v2, -peak, j, peak / j)
    # Over-braking: +j up to a positive peak, -j back to zero.
    up = ca.sqrt(ca.fmax(0.0, an * an / 2 - j * vn))
    t1u = (up - an) / j
    p1u, v1u = phase(0.0, vn, an, j, t1u)
    p_up, _ = phase(p1u, v1u, up, -j, up / j)
    over = (an < 0) * (j * vn < an * an / 2)
    return sgn * ca.if_else(over, p_up, p_down)


def stop_travel_function() -> ca.Function:
    """`stop_displacement` of the six joints at their limits, compiled once: (dq, ddq) -> travel."""
    v, acc = ca.SX.sym("dq", N_JOINTS), ca.SX.sym("ddq", N_JOINTS)
    travel = stop_displacement(v, acc, ca.DM(DDQ_MAX_RAD_S2), ca.DM(DDDQ_MAX_RAD_S3))
    return ca.Function("stop_travel", [v, acc], [travel])


class _Box:
    """The joint velocity box of one cycle and what the barrier rows need of it (expressions)."""

    def __init__(self, q, v_prev, v_nom, dq, ddq, cfg: SafetyConfig) -> None:
        a, jmax, dt, buf = DDQ_MAX_RAD_S2, DDDQ_MAX_RAD_S3, cfg.cycle_s, cfg.position_buffer_rad
        self.da = da = ca.DM(a * dt)
        a_dm, j_dm = ca.DM(a), ca.DM(jmax)
        # The stop starts from the setpoint being sent (velocity dq, acceleration ddq, which lag the
        # command): an acceleration still pushing the joint on first ramps to zero (|ddq|/j long),
        # carrying the joint further (at 1.7 rad/s and full acceleration, 0.17 rad more than from rest).
        v_eff = dq + ddq * ca.fabs(ddq) / (2 * j_dm)
        self.stop_disp = stop_displacement(dq, ddq, a_dm, j_dm)
        self.stop_gain = ca.fabs(v_eff) / a_dm + a_dm / (2 * j_dm)
        q1 = q + dq * dt + 0.5 * ddq * dt * dt  # the setpoint one cycle on, acceleration held
        self.q_ahead = q1 + stop_displacement(dq + ddq * dt, ddq, a_dm, j_dm)
        self.v_brake = v_prev - ca.fmin(ca.fmax(v_prev, -da), da)
        room_hi = ca.fmax(0.0, ca.DM(Q_MAX_RAD) - buf - q)
        room_lo = ca.fmax(0.0, q - ca.DM(Q_MIN_RAD) - buf)
        k = cfg.acceleration_hard_factor  # the QP's hard cap on one cycle's change (see SafetyFilter)
        self.top = top = ca.DM(DQ_MAX_RAD_S * cfg.speed_headroom)  # the drives correct their following error above it
        speed_hi = ca.fmin(top, stop_speed(room_hi, a_dm, j_dm, ca.sqrt))
        speed_lo = ca.fmax(-top, -stop_speed(room_lo, a_dm, j_dm, ca.sqrt))
        hi = ca.fmin(speed_hi, v_prev + k * da)
        lo = ca.fmax(speed_lo, v_prev - k * da)
        # A reference faster toward a limit than its stopping speed by more than the box (after a cycle
        # on the stop, the reference is the setpoint's velocity, which lags): the speed bound wins, and
        # the smoother brakes toward it within its own limits.
        lo = ca.if_else(v_prev - k * da > speed_hi, hi, lo)
        hi = ca.if_else(v_prev + k * da < speed_lo, lo, hi)

        # One cycle's look-ahead at the joint limits: the speed bound above assumes the setpoint's
        # acceleration can still be turned, but a setpoint accelerating at full rate toward a limit can be
        # committed past it while the command is within the bound (the smoother lags the command; the
        # monitor refused 7 of 20 trained liveline episodes so). If the setpoint one cycle on, still
        # accelerating, could no longer stop short of the limit, the command drops below the setpoint's
        # speed so the smoother starts braking that joint now; the command box gives way to that.
        def stop_end_pushed(sign: float):
            """Where the stop ends if the setpoint's acceleration is pushed one more cycle toward `sign`."""
            acc1 = ca.fmin(ca.fmax(ddq + sign * jmax * dt, -a_dm), a_dm)
            return q1 + stop_displacement(dq + ddq * dt + sign * 0.5 * jmax * dt * dt, acc1, a_dm, j_dm)

        up = stop_end_pushed(1.0) > ca.DM(Q_MAX_RAD) - buf
        down = stop_end_pushed(-1.0) < ca.DM(Q_MIN_RAD) + buf
        hi = ca.if_else(up, ca.fmin(hi, dq - da), hi)
        lo = ca.if_else(up, ca.fmin(lo, hi), lo)
        lo = ca.if_else(down, ca.fmax(lo, dq + da), lo)
        hi = ca.if_else(down, ca.fmax(hi, lo), hi)
        self.lo, self.hi = lo, hi
        self.centre, self.half = (lo + hi) / 2, (hi - lo) / 2
        w = ca.DM(cfg.joint_weights)
        pscale = 1.0 / float(np.max(a * dt)) ** 2
        # The cost aims at the nominal command as far as one cycle of acceleration reaches toward it.
        v_aim = ca.fmin(ca.fmax(v_nom, v_prev - da), v_prev + da)
        self.v_aim = ca.fmin(ca.fmax(v_aim, -top), top)
        self.qvec = da * w * (v_prev - self.v_aim) * pscale
        self.box_l, self.box_u = (lo - v_prev) / da, (hi - v_prev) / da


def _barrier_rows(g, b, inside, v_prev, da, v_brake, centre, half):
    """Barrier rows g v >= b (one per row of g) in the QP's variables u = (v - v_prev) / (a dt), each
    normalized: (excess, rows, rhs, rhs_braking, uncorrectable, raw rows).

    Never demand more of a row than one cycle of braking gives it: where a barrier asks for a
    faster retreat (inside the margin, or approaching faster than it allows after a gradient
    turned), the row must do at least as well as braking would. Braking toward rest then
    satisfies every row at once, so the QP is always feasible, and the monitor still checks the
    jerk-limited stop of whatever is sent. (Without this, 1 in 3 episodes with the trained policy
    ended in a "primal infeasible" stop: the barrier's demand lay outside the acceleration box.)
    Inside the margin the row must also gain: braking plus half a cycle of acceleration spent on
    it, so that from rest only motions that increase clearance are allowed (DESIGN: inside the
    margin, move away or stop). There, rows in conflict can still make the QP infeasible: a stop.
    `excess` > 0: some v in the box violates the row, so it can bind this cycle."""
    rows_u = g @ ca.diag(da)
    norm = ca.sqrt(ca.sum2(rows_u * rows_u))
    braking = g @ v_brake
    bound = ca.fmin(b, braking + ca.if_else(inside, 0.5 * norm, 0.0))
    worst = g @ centre - ca.fabs(g) @ half
    # Each row scaled to unit norm in u: the rows' sensitivities span four orders of magnitude (a
    # wrist capsule against a far conductor, the forearm at its obstacle) and ADMM converges on
    # equally scaled rows in a fraction of the iterations.
    flat = norm < 1e-9  # a row no joint can move: this cycle's command cannot change it
    rhs = bound - g @ v_prev
    inv = 1.0 / ca.fmax(norm, 1e-9)
    excess = ca.if_else(flat, -1.0, bound - worst)
    uncorrectable = ca.if_else(flat, rhs > 0, 0)
    return (
        excess,
        rows_u * ca.repmat(inv, 1, N_JOINTS),
        rhs * inv,
        (ca.fmin(b, braking) - g @ v_prev) * inv,  # the retry's: braking alone
        uncorrectable,
        rows_u,
    )


def _row_barriers(slack, jac, d_stop, jac_stop, d_ahead, d_min, d_floor, box: _Box, v_prev, cfg: SafetyConfig):
    """Both barrier rows of each clearance row (rate rows first, then stop rows) and the stop
    look-ahead's test, from the rows' slacks and gradients (n x 6) at the setpoint and their
    distances and gradients at its stop's end and at the stop's end one cycle on.

    Two constraints per row, each g v >= b:
    - rate barrier: J v >= -gamma s, the approach slows in proportion to the distance left;
    - stop barrier: where a jerk-limited stop from v would end keeps the row. Each joint's stopping
      displacement is S_i(v) = v|v|/(2 a_i) + v a_i/(2 j_i); the row is evaluated exactly at the
      stop's end from the last command, q + S(v_prev), and linearized there in v:
      d(q_stop) + J(q_stop) S'(v_prev) (v - v_prev) >= d_min. This is the monitor's check (the stop of
      what is sent) inside the QP: a bound on J v alone let joints whose braking turns a retreat into
      an approach (the wrist spinning at full speed beside the forearm) and long stops over curved
      paths carry the arm into the monitor's refusal.
    The look-ahead: the same stop seen one cycle on with the setpoint's acceleration held. The stop
    rows are linear in the command, but the setpoint follows the command with the smoother's lag: a
    row the QP satisfies by a lower command can still see the setpoint's own stop creep inward (the
    monitor refused 16 of 30 paper episodes so, at the end of the stop). A row that is kept now but
    would be lost a cycle on asks for the setpoint itself to brake (see SafetyFilter.filter). Already
    below the monitor's threshold (d_ahead < d_floor) any creep at all fires, and so does a slowly
    receding stop end: the monitor would refuse it anyway."""
    creep = (d_stop - d_ahead) * cfg.stop_creep_horizon_cycles > d_ahead - d_floor
    crossing = (d_ahead < d_min) * (d_stop >= d_min) + (d_ahead < d_floor + cfg.stop_lookahead_buffer_m) * creep
    g_stop = jac_stop @ ca.diag(box.stop_gain)
    g = ca.vertcat(jac, g_stop)
    b = ca.vertcat(-cfg.barrier_rate_per_s * slack, d_min - d_stop + g_stop @ v_prev)
    inside = ca.vertcat(slack, d_stop - d_min) < 0
    return g, b, inside, crossing


def _mid_stop_rows(at_sel, q, tool, hazards, d_sel, d_min_sel, box: _Box, v_prev):
    """The stop's closest point to the rows of `at_sel` (the tool against its own conductor): a stop
    over a curved path can pass through a row and out again, so its end keeps the row while the
    middle does not. For the tool at its line that middle is contact: the line holds the tool, the
    arm lags its setpoints and the layer brakes on the tracking error (the tool swung at 0.65 m/s
    into its line where the stop from each cycle dipped 10-28 mm into it and ended outside). The
    stop's point at a fraction f of its joint-space displacement, q + f S(v), stands for the path;
    of `MID_STOP_FRACTIONS` the closest is kept, one row (rows at every fraction, nearly parallel,
    slowed the QP to its iteration limit). Returns (g, b, slack-like) for the barrier rows."""
    d_low, g_low = None, None
    for f in MID_STOP_FRACTIONS:
        d_f, jac_f = at_sel(q + f * box.stop_disp, tool, hazards)
        g_f = jac_f @ ca.diag(f * box.stop_gain)
        if d_low is None:
            d_low, g_low = d_f, g_f
        else:
            closer = d_f < d_low
            d_low = ca.if_else(closer, d_f, d_low)
            g_low = ca.if_else(ca.repmat(closer, 1, N_JOINTS), g_f, g_low)
    # Only while the tool is still clear of its line: touching it, the tool may slide along it,
    # and the stop of a sliding tool dips into the line by its curvature alone.
    clear = d_sel - d_min_sel > WHOLE_STOP_CLEAR_M
    return g_low, ca.if_else(clear, d_min_sel - d_low + g_low @ v_prev, -1e3), ca.if_else(clear, d_low - d_min_sel, 1.0)


def _selected_rows(arm, hazards, rows, grads, sel):
    return ca.Function(
        "rows_sel",
        [arm.q, arm.tool, hazards],
        [ca.vertcat(*[rows[i] for i in sel]), ca.horzcat(*[grads[i] for i in sel]).T],
    )


def _function_name(kind: str, n_hazards: int, n_active: int, active: np.ndarray, whole_stop: np.ndarray) -> str:
    layout = hashlib.sha1(active.tobytes() + whole_stop.tobytes()).hexdigest()[:8]
    return f"hs_safety_{kind}_{n_hazards}h_{n_active}r_{layout}"


class _CapsuleEnds:
    """One capsule's end data as the row functions take it: a0, a1, a1 - a0 (9 values), then the
    nonzeros of J_a0, J_a1 (3 x 6) and of dz_a0/dq, dz_a1/dq (1 x 6).

    The differences (and a0 - b0 of each self pair) come from the arm's graph, where they are
    simplified symbolically as in the reference (the tool's a1 - a0 is its axis times its length),
    and the Jacobians keep the reference's sparsity (a single nonzero makes sqrt(x^2) |x| there):
    from plain values either would round differently, and the QP would see other bits."""

    def __init__(self, a0: ca.SX, a1: ca.SX, j0: ca.SX, j1: ca.SX, q: ca.SX) -> None:
        jz0, jz1 = ca.jacobian(a0[2], q), ca.jacobian(a1[2], q)
        self.sparsities = tuple(m.sparsity() for m in (j0, j1, jz0, jz1))
        self.values = ca.vertcat(a0, a1, a1 - a0, *(ca.reshape(m.nz[:], -1, 1) for m in (j0, j1, jz0, jz1)))
        self.size = self.values.numel()

    def split(self, e: ca.SX) -> tuple:
        """(a0, a1, a1 - a0, J_a0, J_a1, dz_a0/dq, dz_a1/dq) from `values`-shaped `e`."""
        out, k = [e[0:3], e[3:6], e[6:9]], 9
        for sp in self.sparsities:
            out.append(ca.SX(sp, e[k : k + sp.nnz()]))
            k += sp.nnz()
        return tuple(out)


_ROW_OUT = 21
"""Per row: excess (rate, stop), the two normalized rows (6 + 6), rhs (2), rhs_braking (2), the
look-ahead's crossing, uncorrectable rows, and the sum of the raw rows (for the finiteness check)."""


def _row_function(kind: str, caps: tuple[_CapsuleEnds, ...], cfg: SafetyConfig, name: str) -> ca.Function:
    """The reference's arithmetic for one row of `kind` (hazard, ground or self) on the capsules
    `caps` (one, two for a self pair), from their ends at the setpoint, at its stop's end and one
    cycle on (for a self pair also a0 - b0 at each): the `_ROW_OUT` values."""
    e_q = [ca.SX.sym(f"e_q{c}", cap.size) for c, cap in enumerate(caps)]
    e_s = [ca.SX.sym(f"e_s{c}", cap.size) for c, cap in enumerate(caps)]
    e_a = [ca.SX.sym(f"e_a{c}", cap.size) for c, cap in enumerate(caps)]
    r_ab = [ca.SX.sym(f"r_{w}", 3) for w in ("q", "s", "a")] if kind == "self" else []
    radius = [ca.SX.sym(f"radius{c}") for c in range(len(caps))]
    hz = ca.SX.sym("hazard", 7)
    slack, d_min, d_floor = ca.SX.sym("slack"), ca.SX.sym("d_min"), ca.SX.sym("d_floor")
    shared = ca.SX.sym("shared", 5 * N_JOINTS)
    v_prev, stop_gain, centre, half, v_brake = (shared[k * N_JOINTS : (k + 1) * N_JOINTS] for k in range(5))

    def row(es, r=None):
        ends = [cap.split(e) for cap, e in zip(caps, es, strict=True)]
        if kind == "hazard":
            a0, _, d1, j0, j1, _, _ = ends[0]
            return hazard_row(a0, d1, j0, j1, hz, radius[0])
        if kind == "ground":
            a0, a1, _, _, _, jz0, jz1 = ends[0]
            return ground_row(a0[2], a1[2], jz0, jz1, radius[0])
        (a0, _, d1, ja0, ja1, _, _), (b0, _, d2, jb0, jb1, _, _) = ends
        return self_row((a0, d1, ja0, ja1), (b0, d2, jb0, jb1), radius[0], radius[1], r)

    _, jac = row(e_q, r_ab[0] if r_ab else None)
    d_stop, jac_stop = row(e_s, r_ab[1] if r_ab else None)
    d_ahead, _ = row(e_a, r_ab[2] if r_ab else None)  # its gradient is not used: not computed
    box = _SharedBox(ca.DM(DDQ_MAX_RAD_S2 * cfg.cycle_s), stop_gain, centre, half, v_brake)
    g, b, inside, crossing = _row_barriers(slack, jac.T, d_stop, jac_stop.T, d_ahead, d_min, d_floor, box, v_prev, cfg)
    excess, rows_n, rhs, rhs_braking, unc, rows_u = _barrier_rows(
        g, b, inside, v_prev, box.da, box.v_brake, box.centre, box.half
    )
    out = ca.vertcat(excess, ca.vec(rows_n.T), rhs, rhs_braking, crossing, ca.sum1(unc), ca.sum1(ca.vec(rows_u)))
    args = [*e_q, *e_s, *e_a, *r_ab, *([hz] if kind == "hazard" else []), *radius, slack, d_min, d_floor, shared]
    return ca.Function(name, args, [ca.densify(out)])


class _SharedBox:
    """What `_row_barriers` and `_barrier_rows` read of `_Box`, as one row function's inputs."""

    def __init__(self, da, stop_gain, centre, half, v_brake) -> None:
        self.da, self.stop_gain, self.centre, self.half, self.v_brake = da, stop_gain, centre, half, v_brake


def cycle_function(
    kin: Kinematics,
    n_hazards: int,
    n_active: int,
    active: np.ndarray,
    cfg: SafetyConfig,
    whole_stop: np.ndarray,
    *,
    broad_phase: bool = True,
) -> ca.Function:
    """Everything the QP needs from (q, v_prev, v_nom, dq, ddq, tool, hazards, d_min, d_floor: the
    monitor's thresholds now, reach) in one compiled call (numpy on this machine costs ~2 us an
    operation; this graph replaces ~80 of them). `active`: the constrained rows of `ClearanceRows`;
    `whole_stop`: positions in `active` of the rows whose stop barrier is also kept part-way along the
    stop (`MID_STOP_FRACTIONS`); `reach` (n_active x 6, row-major): a bound on each row's distance
    change per radian of each joint over all configurations (`stop_check.capsule_reach_m` of the row's
    capsules). Outputs: `OUTPUTS`; flags are (uncorrectable rows, joint bounds that cannot hold, a sum
    that is finite iff every input and row is, stop look-ahead rows firing, rows evaluated).

    With `broad_phase` False every row is evaluated: the reference the broad phase is held to.

    A row is skipped when, with `BROAD_PHASE_MARGIN_M` to spare:
    - rate row: gamma s > sum_j G_j max(|lo_j|, |hi_j|), G_j >= |dd/dq_j| at the setpoint (the
      largest Jacobian column of the row's capsule end points there; the sum over both capsules of a
      self pair): no v in the box approaches faster than the barrier allows, so its excess < 0;
    - stop row: s - reach |S| > sum_j G'_j gain_j max(|v_prev_j - lo_j|, |hi_j - v_prev_j|), G' at the
      stop's end: the stop end's slack (at least s less the reach over the stop's displacement S)
      exceeds what any v in the box can take from it;
    - look-ahead: d - reach |q_ahead - q| >= max(d_min, d_floor + buffer): the stop end one cycle on
      keeps both the row and the buffer above the monitor's threshold, so it cannot fire.
    Nor can a skipped row be flat and unsatisfiable (the uncorrectable flag): its stop row's
    right-hand side is at most d_min - d_stop < 0, its rate row's at most -gamma s + |g| |v_prev|, and a
    flat row's |g| is below 1e-9 / (a dt). With non-finite inputs the outputs agree too (fmin and fmax
    drop NaN in C, so some tests can still pass; the finiteness sum is non-finite in both). `reach` and
    the bound tool must describe the same tool (both come from one `Kinematics`)."""
    arm = kin.symbolic
    n_caps = len(arm.radii)
    hazards = ca.SX.sym("hazards", n_hazards, 7)
    d_min = ca.SX.sym("d_min", n_active)
    d_floor = ca.SX.sym("d_floor", n_active)
    reach = ca.SX.sym("reach", n_active * N_JOINTS)
    v_prev = ca.SX.sym("v_prev", N_JOINTS)
    v_nom = ca.SX.sym("v_nom", N_JOINTS)
    dq, ddq = ca.SX.sym("dq", N_JOINTS), ca.SX.sym("ddq", N_JOINTS)
    box = _Box(arm.q, v_prev, v_nom, dq, ddq, cfg)
    rows, grads = rows_sx(arm, hazards)
    d = ca.vertcat(*[rows[i] for i in active])
    slack = d - d_min

    # The capsules' ends (and their Jacobians) at the setpoint, at its stop's end, and one cycle on.
    ends = capsule_ends(arm)
    caps = [_CapsuleEnds(a0, a1, j0, j1, arm.q) for a0, a1, j0, j1 in ends]
    kinds = row_kinds(n_caps, n_hazards, active)
    pairs = self_pair_indices(CAPSULE_NAMES)
    flat = ca.vertcat(*[cap.values for cap in caps])
    offsets = np.cumsum([0] + [cap.size for cap in caps])
    r_flat = ca.vertcat(*[ends[i][0] - ends[j][0] for i, j in pairs]) if pairs else ca.DM.zeros(0, 1)
    ends_at = ca.Function("ends_at", [arm.q, arm.tool], [flat, r_flat])
    e_q, r_q = flat, r_flat
    e_s, r_s = ends_at(arm.q + box.stop_disp, arm.tool)
    e_a, r_a = ends_at(box.q_ahead, arm.tool)

    # The broad phase's bounds.
    def gradient_bound(q_at):  # per capsule and joint: the larger end point Jacobian column
        out = []
        for _, _, j0, j1 in ends:
            col = ca.Function("cols", [arm.q, arm.tool], [ca.densify(j0), ca.densify(j1)])
            m0, m1 = col(q_at, arm.tool)
            out.append(ca.fmax(ca.sqrt(ca.sum1(m0 * m0)), ca.sqrt(ca.sum1(m1 * m1))))
        return ca.vertcat(*out)  # (n_caps, 6)

    rc_np = np.zeros((n_active, n_caps))
    for p, k in enumerate(kinds):
        rc_np[p, list(k.capsules)] = 1.0
    rc = ca.DM(rc_np)  # which capsules each row moves with
    g_q, g_s = rc @ gradient_bound(arm.q), rc @ gradient_bound(arm.q + box.stop_disp)
    r = ca.reshape(reach, N_JOINTS, n_active).T
    lo, hi = box.lo, box.hi
    v_box = ca.fmax(ca.fabs(lo), ca.fabs(hi))
    w_box = ca.fmax(ca.fabs(v_prev - lo), ca.fabs(hi - v_prev))
    m = BROAD_PHASE_MARGIN_M
    rate_ok = cfg.barrier_rate_per_s * slack > g_q @ v_box + m
    stop_ok = slack - r @ ca.fabs(box.stop_disp) > g_s @ (box.stop_gain * w_box) + m
    ahead_ok = d - r @ ca.fabs(box.q_ahead - arm.q) - ca.fmax(d_min, d_floor + cfg.stop_lookahead_buffer_m) >= m
    near = 1 - rate_ok * stop_ok * ahead_ok if broad_phase else ca.DM.ones(n_active)

    shared_v = ca.vertcat(v_prev, box.stop_gain, box.centre, box.half, box.v_brake)
    outs = [e_q, e_s, e_a, ca.vertcat(r_q, r_s, r_a), near, slack, shared_v]
    n_mid = len(whole_stop)
    if n_mid:
        at_sel = _selected_rows(arm, hazards, rows, grads, [int(active[k]) for k in whole_stop])
        d_sel = ca.vertcat(*[d[int(k)] for k in whole_stop])
        d_min_sel = ca.vertcat(*[d_min[int(k)] for k in whole_stop])
        g_mid, b_mid, s_mid = _mid_stop_rows(at_sel, arm.q, arm.tool, hazards, d_sel, d_min_sel, box, v_prev)
        ex, rn, rh, rb, unc, ru = _barrier_rows(
            g_mid, b_mid, s_mid < 0, v_prev, box.da, box.v_brake, box.centre, box.half
        )
        outs += [ex, ca.reshape(rn.T, -1, 1), rh, rb, ca.sum1(unc), ca.sum1(ca.vec(ru))]
    else:
        outs += [ca.DM.zeros(0, 1)] * 4 + [ca.DM(0), ca.DM(0)]
    inputs = ca.vertcat(arm.q, v_prev, v_nom, dq, ddq)
    outs += [
        box.box_l,
        box.box_u,
        box.qvec,
        lo,
        hi,
        box.v_aim,
        ca.sum1(lo > hi + 1e-12),
        ca.sum1(inputs) + ca.sum1(slack),
    ]
    sx_in = [arm.q, v_prev, v_nom, dq, ddq, arm.tool, ca.reshape(hazards.T, -1, 1), d_min, d_floor, reach]
    shared_fn = ca.Function("hs_safety_shared", sx_in, [ca.densify(o) for o in outs])

    # The MX graph: the shared part once, then each row's reference arithmetic only where it is near.
    mx_in = [ca.MX.sym(shared_fn.name_in(i), shared_fn.sparsity_in(i)) for i in range(len(sx_in))]
    (
        e_q,
        e_s,
        e_a,
        r_all,
        near,
        slack,
        shared,
        ex_mid,
        rows_mid,
        rhs_mid,
        rhsb_mid,
        unc_mid,
        check_mid,
        box_l,
        box_u,
        qvec,
        lo,
        hi,
        aim,
        bad_box,
        check_in,
    ) = shared_fn(*mx_in)
    tool, hz_flat, d_min_in, d_floor_in = mx_in[5], mx_in[6], mx_in[7], mx_in[8]
    far = ca.Function("hs_safety_row_far", [], [ca.DM([-1.0, -1.0] + [0.0] * (_ROW_OUT - 2))])
    n_pairs = len(pairs)
    functions: dict[tuple, ca.Function] = {}

    def row_switch(kind: str, which: tuple[int, ...]) -> ca.Function:
        """The conditional call of one row function: the reference's arithmetic where near, else far."""
        if (kind, which) not in functions:
            name = f"hs_safety_row_{kind}_{'_'.join(map(str, which))}"
            fn = _row_function(kind, tuple(caps[c] for c in which), cfg, name)
            functions[(kind, which)] = ca.Function.conditional(f"{name}_near", [_far_like(fn, far)], fn)
        return functions[(kind, which)]

    def capsule(c):
        return tuple(e[int(offsets[c]) : int(offsets[c + 1])] for e in (e_q, e_s, e_a))

    def pair_r(k):  # a0 - b0 of self pair k at the setpoint, the stop's end and one cycle on
        return [r_all[3 * (w * n_pairs + k) : 3 * (w * n_pairs + k) + 3] for w in range(3)]

    def radius(c):
        return tool[1] if c == n_caps - 1 else ca.MX(float(arm.radii[c]))

    per_row = []
    for p, k in enumerate(kinds):
        common = [slack[p], d_min_in[p], d_floor_in[p], shared]
        if k.kind == "hazard":
            (c,), j = k.capsules, k.hazard
            args = [*capsule(c), hz_flat[7 * j : 7 * j + 7], radius(c), *common]
        elif k.kind == "ground":
            (c,) = k.capsules
            args = [*capsule(c), radius(c), *common]
        else:
            a, b = k.capsules
            ea, eb = capsule(a), capsule(b)
            args = [ea[0], eb[0], ea[1], eb[1], ea[2], eb[2], *pair_r(k.pair), radius(a), radius(b), *common]
        switch = row_switch(k.kind, k.capsules)
        per_row.append(switch(near[p], *args))
    out = ca.horzcat(*per_row) if per_row else ca.MX(_ROW_OUT, 0)  # (_ROW_OUT, n_active)
    excess = ca.vertcat(out[0, :].T, out[1, :].T, ex_mid)
    rows_n = ca.vertcat(ca.vec(out[2:8, :]), ca.vec(out[8:14, :]), rows_mid)
    rhs = ca.vertcat(out[14, :].T, out[15, :].T, rhs_mid)
    rhs_braking = ca.vertcat(out[16, :].T, out[17, :].T, rhsb_mid)
    losing = ca.sum2(out[18, :])
    uncorrectable = ca.sum2(out[19, :]) + unc_mid
    check = check_in + ca.sum2(out[20, :]) + check_mid
    flags = ca.vertcat(uncorrectable, bad_box, check, losing, ca.sum1(near))
    return ca.Function(
        _function_name("cycle" if broad_phase else "cycle_all", n_hazards, n_active, active, whole_stop),
        mx_in,
        [slack, excess, rows_n, rhs, rhs_braking, box_l, box_u, qvec, lo, hi, flags, aim],
    )


def _far_like(fn: ca.Function, far: ca.Function) -> ca.Function:
    """`far`'s constant output with `fn`'s inputs (a conditional's branches share their signature)."""
    args = [ca.MX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    return ca.Function(f"{fn.name()}_far", args, [far()["o0"]])
