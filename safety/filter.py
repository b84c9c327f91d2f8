"""The safety filter: the joint velocity closest to the policy's that keeps every clearance and limit.

Each cycle one quadratic program in u = (v - v_prev) / (a dt), solved by OSQP:

    minimize    1/2 (u - u_aim)' W (u - u_aim)          u_aim: the nominal command, |u_aim| <= 1
    subject to  rate barrier   J_i v >= -gamma s_i        every clearance row i, s_i = d_i - d_min_i
                stop barrier   d_i(q_stop) + J_i(q_stop) S'(v - v_prev) >= d_min_i
                lo <= v <= hi  speed, three cycles of acceleration, joint position with room to stop

The rate barrier lets a hazard be approached no faster than gamma times the distance left; the stop
barrier keeps where a jerk-limited stop would end (the monitor's check, linearized). Neither demands
more of a row than one cycle of braking gives it (inside the margin: braking plus half a cycle of
acceleration toward clearance), so braking satisfies every row and the QP is feasible by
construction outside the margin. Both are hard; there is no slack.

Of the ~140 rows, a row that no velocity inside the box can violate is redundant and left out: the
box is small, so usually only a few rows remain. The QP holds a fixed block of `max_rows` dense rows
(unused ones are 0 >= -inf) and the identity for the box: set up once with that sparsity, then per
cycle only values and vectors are updated, the solver warm-started and capped in iterations. More
rows able to bind than the block holds is a FALLBACK, never a silently dropped constraint.

Only OSQP's "solved" is used. Anything else (infeasible, inaccurate, iteration or time limit), a
non-finite input, or bounds that cannot all hold returns FALLBACK: the caller brakes to rest
(`core.smoothing`). Nothing here raises inside the cycle.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass
from enum import IntEnum

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from hotstick.core.compiled import CompiledFunction
from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import DDDQ_MAX_RAD_S3, DDQ_MAX_RAD_S2, DQ_MAX_RAD_S, N_JOINTS, Q_MAX_RAD, Q_MIN_RAD
from hotstick.core.scene import SceneGeometry
from hotstick.safety.constraints import NO_LIMIT, ClearanceRows, rows_sx
from hotstick.safety.monitor import monitor_rows

_INF = osqp.constant("OSQP_INFTY")  # OSQP reads bounds at or beyond this as absent
_SOLVED = osqp.constant("OSQP_SOLVED")
_INFEASIBLE = osqp.constant("OSQP_PRIMAL_INFEASIBLE")
_RHO = 0.1  # OSQP's initial ADMM step size


@dataclass(frozen=True)
class SafetyConfig:
    """Parameters of the safety layer (filter, smoothing, monitor)."""

    cycle_s: float = 0.002
    """Control cycle (500 Hz)."""
    clearance_margin_m: float = 0.05
    """Kept by the filter beyond the MAD and the scene's position uncertainty. It contains the tracking
    budget below; the rest absorbs the filter's linearization over a cycle."""
    contact_margin_m: float = 0.05
    """Kept by the filter from obstacles, the ground and conductors the tool must not touch (contains
    the tracking budget too). 20 mm beyond the monitor's 30, as for the conductors: with 10 mm, the
    tool's curved stop path dipped up to 5 mm past the monitor's threshold at cross-arms, insulators
    and poles, a refusal (a stop) in 6 of 20 trained liveline episodes."""
    self_margin_m: float = 0.04
    """Kept by the filter between the arm's own links (the monitor's tracking budget plus 10 mm). Two
    links of one arm lag their setpoints together, so less than `contact_margin_m` is needed; with
    50 mm wrist 2 could not pass 0 rad (wrist 3 passes the forearm 47 mm away there), which split its
    range in two and left half of the collision-free joint space unreachable from the other half."""
    tracking_error_m: float = 0.03
    """How far any point of the real arm may lag the setpoints sent (the drives' following error, as a
    distance). The monitor checks setpoints, so its thresholds are the MAD + uncertainty + this, and
    this for contact; `hotstick verify-safety` measures the largest deviation and fails above it."""
    tracking_brake_fraction: float = 0.6
    """Given the measured positions, the layer brakes once the lag passes this fraction of the budget:
    free motion lagged by at most 16 mm in the adversarial runs, and a hard stop (the drives at their
    torque limits) adds ~10 mm before the arm settles."""
    tracking_yield_fraction: float = 0.4
    """Below the brake, a lag past this fraction of the budget makes the setpoint yield: its position is
    pulled back toward the measured arm (velocity and acceleration kept, so the jerk limits hold) until
    the lag is back at this fraction. A held arm then presses with a bounded force instead of the
    setpoints running away from it: the tool on its target conductor, which lies up to the scene's
    position uncertainty nearer than surveyed, held the arm back 18-20 mm and braked half the
    trained liveline episodes before."""
    stop_lookahead_buffer_m: float = 0.005
    """The stop look-ahead (see `_cycle_function`) brakes the setpoint where its stop end is about to
    cross the filter's requirement, and again where it is about to come within this distance of the
    monitor's threshold: inside the margin, the rows ask only what braking gives, and the smoother's
    lag let stop ends slide from there into the monitor's refusal (7 of 30 paper episodes)."""
    stop_creep_horizon_cycles: float = 25.0
    """... but only where the stop end comes closer fast enough to reach the monitor's threshold within
    this many cycles. A setpoint starting from rest first moves every joint at its own jerk limit (the
    smoother synchronizes them only out of a tight start), not along the command, so for a few cycles its stop end can
    creep inward by fractions of a micrometre even where the command moves away; braking on any
    creep at all held an arm that started inside the buffer (a ready start 22-33 mm from a post) at
    rest for the whole episode."""
    monitor_backup_cycles: int = 50
    """A monitor refusal sends the next setpoint of the last verified stop (the backup) and lets the
    filter try again next cycle; this many refusals in a row (0.1 s at 500 Hz) latch the brake, as
    does a backup that has come to rest."""
    barrier_rate_per_s: float = 2.0
    """gamma: a hazard may be approached at most this many times the distance left per second. At 4 the
    one-cycle acceleration box could not always slow a fast approach in time (QP infeasible, a brake);
    2 keeps the barrier reachable at full speed."""
    speed_headroom: float = 0.95
    """The filter's commands stay within this fraction of each joint's speed limit: a drive's position
    loop adds a correction of its following error to the setpoint velocity, and at the limit itself
    it has none left (an arm driven at every joint's limit from beside a joint limit lagged its
    setpoints past the tracking budget while braking)."""
    position_buffer_rad: float = 0.02
    """Joint limits are treated as this much narrower."""
    acceleration_hard_factor: float = 3.0
    """The QP never changes a joint's velocity by more than this many cycles of acceleration."""
    max_rows: int = 16
    """Barrier rows the QP holds at once (those that can bind this cycle; two per clearance)."""
    max_iterations: int = 400
    tolerance: float = 1e-3
    """OSQP's absolute and relative tolerance: 1 mrad/s in the command, far below what the drives resolve."""
    time_limit_s: float | None = None
    """OSQP stops and reports a time limit past this; the caller then brakes. None: the iteration cap
    alone bounds the solve, so the same inputs give the same result on any machine load (simulation,
    verification); the controller's loop counts overruns on its own clock."""
    joint_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 0.5, 0.5, 0.5)
    """W: deviations on the big joints cost more than on the wrists."""


MID_STOP_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""Where along a stop (fractions of its joint-space displacement) the rows that must hold over the whole
stop are looked at, besides its end; the closest of these is kept (see `_cycle_function`)."""
OPPOSITE_ROWS_TOL = 1e-3
"""Two QP rows whose unit normals' dot product is below -1 + this count as nearly opposite (see
`SafetyFilter._fold_opposite_rows`)."""
WHOLE_STOP_CLEAR_M = 0.01
"""... while the row is this far beyond its requirement: closer, the tool touches its line and may
slide along it."""


class FilterStatus(IntEnum):
    PASS = 0
    """Solved; the command is the nominal one limited to one cycle of acceleration (within 1e-3 rad/s)."""
    MODIFIED = 1
    """Solved; the command was changed to keep a constraint."""
    FALLBACK = 2
    """Not solved, non-finite input or infeasible bounds: brake."""


@dataclass(frozen=True)
class FilterResult:
    status: FilterStatus
    command_rad_s: np.ndarray
    """The safe velocity (zeros on FALLBACK: the smoother brakes toward it)."""
    change_rad_s: float
    """|v - v_nom|, the size of the intervention."""
    min_slack_m: float
    """Smallest d_i - d_min_i over the clearance rows: the tightest clearance beyond its requirement."""
    min_conductor_slack_m: float
    """The same over the arm-to-energized-conductor rows only (inf without conductors)."""
    active: str
    """The row with the smallest slack, by name, or the bound that limits the command."""
    reason: str
    """Why FALLBACK ('' otherwise): the solver status or the input that was refused."""
    solve_s: float
    stop_cycle: bool = False
    """The command is zero for one cycle (the stop look-ahead): the smoother then moves the setpoint
    along its own jerk-limited stop, so where that stop ends does not move. The next cycle's reference
    command is the setpoint's velocity, not this zero."""


def stop_speed(room, a, j, sqrt=np.sqrt):
    """The highest speed from which a joint can still stop within `room` with acceleration limit a and
    jerk limit j, from any acceleration up to a toward the limit: solves v^2/(2a) + v a/j = room.

    v^2/(2a) alone (constant deceleration) ignores the jerk-limited ramps, and the monitor, which checks
    the true jerk-limited stop, then refused setpoints the filter had allowed near a joint limit. The
    term v a/j covers ramping a full acceleration down and the deceleration up (each a/j long)."""
    c = a / j
    return a * (sqrt(c * c + 2.0 * room / a) - c)


def _stop_displacement(v, acc, a, j):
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


class _Solver:
    """OSQP's solver object, called without the Python wrapper's per-call bookkeeping.

    `osqp.OSQP.update/solve` copy and re-wrap results on every call (~60 us here, against ~10 us
    of actual solving); the wrapper's own extension object does the same work directly. Falls back
    to the public API if a future osqp renames it.
    """

    def __init__(self, prob: osqp.OSQP) -> None:
        self.prob = prob
        self.ext = getattr(prob, "_solver", None)
        self.direct = all(hasattr(self.ext, a) for a in ("update_data_vec", "update_data_mat", "solve", "info"))

    def update(self, q: np.ndarray, l: np.ndarray, u: np.ndarray, ax: np.ndarray) -> None:  # noqa: E741
        if self.direct:
            self.ext.update_data_vec(q=q, l=l, u=u)
            self.ext.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)
        else:
            self.prob.update(q=q, l=l, u=u, Ax=ax)

    def cold_start(self) -> None:
        n, m = self.prob.n, self.prob.m
        self.prob.warm_start(x=np.zeros(n), y=np.zeros(m))

    def restart(self, rho: float) -> None:
        """As set up: a cold start and the initial step size (adaptive rho changes it as it solves, and
        keeps it from one solve to the next, so an episode's solves depended on the episodes before)."""
        self.cold_start()
        if self.direct and hasattr(self.ext, "update_rho"):
            self.ext.update_rho(rho)
        else:
            self.prob.update_settings(rho=rho)

    def solve(self) -> tuple[int, str, np.ndarray, int]:
        if self.direct:
            self.ext.solve()
            info = self.ext.info
            return info.status_val, info.status, self.ext.solution.x, info.iter
        res = self.prob.solve(raise_error=False)
        return res.info.status_val, res.info.status, res.x, res.info.iter


def _cycle_function(
    kin: Kinematics, n_hazards: int, n_active: int, active: np.ndarray, cfg: SafetyConfig, whole_stop: np.ndarray
):
    """Everything the QP needs from (q, v_prev, v_nom, tool, hazards, d_min, d_floor: the monitor's
    thresholds now) in one compiled call: the
    active rows, normalized, with their barrier bounds in the QP's variables, the joint box, the cost
    vector, and for each row whether any velocity in the box could violate it (numpy on this machine
    costs ~2 us an operation; this graph replaces ~80 of them). `whole_stop`: positions in `active`
    of the rows whose stop barrier is also kept part-way along the stop (`MID_STOP_FRACTIONS`)."""
    arm = kin.symbolic
    hazards = ca.SX.sym("hazards", n_hazards, 7)
    d_min = ca.SX.sym("d_min", n_active)
    d_floor = ca.SX.sym("d_floor", n_active)  # the monitor's thresholds now (lower for a tight start)
    v_prev = ca.SX.sym("v_prev", N_JOINTS)
    v_nom = ca.SX.sym("v_nom", N_JOINTS)
    dq, ddq = ca.SX.sym("dq", N_JOINTS), ca.SX.sym("ddq", N_JOINTS)
    rows, grads = rows_sx(arm, hazards)
    d = ca.vertcat(*[rows[i] for i in active])
    jac = ca.horzcat(*[grads[i] for i in active]).T  # (n_active, 6)
    slack = d - d_min
    a, jmax, dt, buf = DDQ_MAX_RAD_S2, DDDQ_MAX_RAD_S3, cfg.cycle_s, cfg.position_buffer_rad
    da = ca.DM(a * dt)
    # Two constraints per row, each g v >= b:
    # - rate barrier: J v >= -gamma s, the approach slows in proportion to the distance left;
    # - stop barrier: where a jerk-limited stop from v would end keeps the row. Each joint's stopping
    #   displacement is S_i(v) = v|v|/(2 a_i) + v a_i/(2 j_i); the row is evaluated exactly at the
    #   stop's end from the last command, q + S(v_prev), and linearized there in v:
    #   d(q_stop) + J(q_stop) S'(v_prev) (v - v_prev) >= d_min. This is the monitor's check (the stop of
    #   what is sent) inside the QP: a bound on J v alone let joints whose braking turns a retreat into
    #   an approach (the wrist spinning at full speed beside the forearm) and long stops over curved
    #   paths carry the arm into the monitor's refusal.
    #   The stop starts from the setpoint being sent (velocity dq, acceleration ddq, which lag the
    #   command): an acceleration still pushing the joint on first ramps to zero (|ddq|/j long),
    #   carrying the joint further (at 1.7 rad/s and full acceleration, 0.17 rad more than from rest).
    a_dm, j_dm = ca.DM(a), ca.DM(jmax)
    v_eff = dq + ddq * ca.fabs(ddq) / (2 * j_dm)
    stop_disp = _stop_displacement(dq, ddq, a_dm, j_dm)
    stop_gain = ca.fabs(v_eff) / a_dm + a_dm / (2 * j_dm)
    at = ca.Function("rows_at", [arm.q, arm.tool, hazards], [d, jac])
    d_stop, jac_stop = at(arm.q + stop_disp, arm.tool, hazards)
    # The same stop seen one cycle on with the setpoint's acceleration held. The stop rows are linear
    # in the command, but the setpoint follows the command with the smoother's lag: a row the QP
    # satisfies by a lower command can still see the setpoint's own stop creep inward (the monitor
    # refused 16 of 30 paper episodes so, at the end of the stop). A row that is kept now but would be
    # lost a cycle on asks for the setpoint itself to brake (see SafetyFilter.filter).
    q1 = arm.q + dq * dt + 0.5 * ddq * dt * dt  # the setpoint one cycle on, acceleration held
    q_ahead = q1 + _stop_displacement(dq + ddq * dt, ddq, a_dm, j_dm)
    d_ahead, _ = at(q_ahead, arm.tool, hazards)
    # Already below the monitor's threshold (d_ahead < d_floor) any creep at all fires, and so does a
    # slowly receding stop end: the monitor would refuse it anyway.
    creep = (d_stop - d_ahead) * cfg.stop_creep_horizon_cycles > d_ahead - d_floor
    crossing = (d_ahead < d_min) * (d_stop >= d_min) + (d_ahead < d_floor + cfg.stop_lookahead_buffer_m) * creep
    losing = ca.sum1(crossing) if n_active else ca.DM(0)
    g_stop = jac_stop @ ca.diag(stop_gain)
    # Where the stop comes closest, for the rows in `whole_stop` (the tool against its own conductor): a
    # stop over a curved path can pass through a row and out again, so its end keeps the row while the
    # middle does not. For the tool at its line that middle is contact: the line holds the tool, the
    # arm lags its setpoints and the layer brakes on the tracking error (the tool swung at 0.65 m/s
    # into its line where the stop from each cycle dipped 10-28 mm into it and ended outside). The
    # stop's point at a fraction f of its joint-space displacement, q + f S(v), stands for the path;
    # of `MID_STOP_FRACTIONS` the closest is kept, one row (rows at every fraction, nearly parallel,
    # slowed the QP to its iteration limit).
    g_mid, b_mid, s_mid = [], [], []
    if len(whole_stop):
        sel = [int(active[m]) for m in whole_stop]
        at_sel = ca.Function(
            "rows_sel",
            [arm.q, arm.tool, hazards],
            [ca.vertcat(*[rows[i] for i in sel]), ca.horzcat(*[grads[i] for i in sel]).T],
        )
        d_min_sel = ca.vertcat(*[d_min[int(m)] for m in whole_stop])
        d_low, g_low = None, None
        for f in MID_STOP_FRACTIONS:
            d_f, jac_f = at_sel(arm.q + f * stop_disp, arm.tool, hazards)
            g_f = jac_f @ ca.diag(f * stop_gain)
            if d_low is None:
                d_low, g_low = d_f, g_f
            else:
                closer = d_f < d_low
                d_low = ca.if_else(closer, d_f, d_low)
                g_low = ca.if_else(ca.repmat(closer, 1, N_JOINTS), g_f, g_low)
        # Only while the tool is still clear of its line: touching it, the tool may slide along it,
        # and the stop of a sliding tool dips into the line by its curvature alone.
        clear = ca.vertcat(*[d[int(m)] for m in whole_stop]) - d_min_sel > WHOLE_STOP_CLEAR_M
        g_mid.append(g_low)
        b_mid.append(ca.if_else(clear, d_min_sel - d_low + g_low @ v_prev, -1e3))
        s_mid.append(ca.if_else(clear, d_low - d_min_sel, 1.0))
    g = ca.vertcat(jac, g_stop, *g_mid)
    b = ca.vertcat(-cfg.barrier_rate_per_s * slack, d_min - d_stop + g_stop @ v_prev, *b_mid)
    inside = ca.vertcat(slack, d_stop - d_min, *s_mid) < 0
    # Never demand more of a row than one cycle of braking gives it: where a barrier asks for a
    # faster retreat (inside the margin, or approaching faster than it allows after a gradient
    # turned), the row must do at least as well as braking would. Braking toward rest then
    # satisfies every row at once, so the QP is always feasible, and the monitor still checks the
    # jerk-limited stop of whatever is sent. (Without this, 1 in 3 episodes with the trained policy
    # ended in a "primal infeasible" stop: the barrier's demand lay outside the acceleration box.)
    # Inside the margin the row must also gain: braking plus half a cycle of acceleration spent on
    # it, so that from rest only motions that increase clearance are allowed (DESIGN: inside the
    # margin, move away or stop). There, rows in conflict can still make the QP infeasible: a stop.
    v_brake = v_prev - ca.fmin(ca.fmax(v_prev, -da), da)
    rows_u = g @ ca.diag(da)
    norm = ca.sqrt(ca.sum2(rows_u * rows_u))
    braking = g @ v_brake
    bound = ca.fmin(b, braking + ca.if_else(inside, 0.5 * norm, 0.0))
    room_hi = ca.fmax(0.0, ca.DM(Q_MAX_RAD) - buf - arm.q)
    room_lo = ca.fmax(0.0, arm.q - ca.DM(Q_MIN_RAD) - buf)
    k = cfg.acceleration_hard_factor  # the QP's hard cap on one cycle's change (see SafetyFilter)
    top = ca.DM(DQ_MAX_RAD_S * cfg.speed_headroom)  # the drives correct their following error above it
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
        return q1 + _stop_displacement(dq + ddq * dt + sign * 0.5 * jmax * dt * dt, acc1, a_dm, j_dm)

    up = stop_end_pushed(1.0) > ca.DM(Q_MAX_RAD) - buf
    down = stop_end_pushed(-1.0) < ca.DM(Q_MIN_RAD) + buf
    hi = ca.if_else(up, ca.fmin(hi, dq - da), hi)
    lo = ca.if_else(up, ca.fmin(lo, hi), lo)
    lo = ca.if_else(down, ca.fmax(lo, dq + da), lo)
    hi = ca.if_else(down, ca.fmax(hi, lo), hi)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    worst = g @ centre - ca.fabs(g) @ half
    # The QP's variables: u = (v - v_prev) / (a dt). Each row scaled to unit norm in u: the rows'
    # sensitivities span four orders of magnitude (a wrist capsule against a far conductor, the forearm
    # at its obstacle) and ADMM converges on equally scaled rows in a fraction of the iterations.
    flat = norm < 1e-9  # a row no joint can move: this cycle's command cannot change it
    rhs = bound - g @ v_prev
    inv = 1.0 / ca.fmax(norm, 1e-9)
    excess = ca.if_else(flat, -1.0, bound - worst)
    uncorrectable = ca.sum1(ca.if_else(flat, rhs > 0, 0)) if n_active else ca.DM(0)
    w = ca.DM(cfg.joint_weights)
    pscale = 1.0 / float(np.max(a * dt)) ** 2
    # The cost aims at the nominal command as far as one cycle of acceleration reaches toward it.
    v_aim = ca.fmin(ca.fmax(v_nom, v_prev - da), v_prev + da)
    v_aim = ca.fmin(ca.fmax(v_aim, -top), top)
    qvec = da * w * (v_prev - v_aim) * pscale
    # fmin/fmax drop NaN in C, so the finiteness check sums the raw inputs as well as the outputs.
    inputs = ca.vertcat(arm.q, v_prev, v_nom, dq, ddq)
    check = ca.sum1(inputs) + ca.sum1(slack) + ca.sum1(ca.vec(rows_u))
    flags = ca.vertcat(uncorrectable, ca.sum1(lo > hi + 1e-12), check, losing)
    layout = hashlib.sha1(active.tobytes() + whole_stop.tobytes()).hexdigest()[:8]
    return ca.Function(
        f"hs_safety_cycle_{n_hazards}h_{n_active}r_{layout}",
        [arm.q, v_prev, v_nom, dq, ddq, arm.tool, ca.reshape(hazards.T, -1, 1), d_min, d_floor],
        [
            ca.densify(slack),
            ca.densify(excess),
            ca.reshape(ca.densify(rows_u * ca.repmat(inv, 1, N_JOINTS)).T, -1, 1),
            ca.densify(rhs * inv),
            ca.densify((ca.fmin(b, braking) - g @ v_prev) * inv),  # the retry's: braking alone
            ca.densify((lo - v_prev) / da),
            ca.densify((hi - v_prev) / da),
            ca.densify(qvec),
            ca.densify(lo),
            ca.densify(hi),
            ca.densify(flags),
            ca.densify(v_aim),
        ],
    )


def filter_rows(
    kinematics: Kinematics,
    scene: SceneGeometry,
    position_uncertainty_m: float,
    target_conductor: int = -1,
    config: SafetyConfig | None = None,
) -> ClearanceRows:
    """The clearance rows the filter keeps, each with its requirement: the conductive arm against
    energized conductors at MAD + position uncertainty + `clearance_margin_m`, everything against
    obstacles, the ground and other conductors at `contact_margin_m`, the arm's links apart at
    `self_margin_m` (also what the start-pose planner keeps, `safety.transfer`)."""
    cfg = config or SafetyConfig()
    return ClearanceRows(
        kinematics,
        scene,
        clearance_m=scene.clearance_m + position_uncertainty_m + cfg.clearance_margin_m,
        contact_margin_m=cfg.contact_margin_m,
        target_conductor=target_conductor,
        position_uncertainty_m=position_uncertainty_m,
        self_margin_m=cfg.self_margin_m,
    )


class SafetyFilter:
    """Allocate once (`__init__`), then `filter` every cycle."""

    def __init__(
        self,
        kinematics: Kinematics,
        scene: SceneGeometry,
        *,
        position_uncertainty_m: float,
        target_conductor: int = -1,
        config: SafetyConfig | None = None,
    ) -> None:
        self.cfg = cfg = config or SafetyConfig()
        if not cfg.tracking_error_m < min(cfg.clearance_margin_m, cfg.contact_margin_m, cfg.self_margin_m):
            raise ValueError("the filter's margins must exceed the tracking budget the monitor keeps")
        self.clearance_required_m = scene.clearance_m + position_uncertainty_m + cfg.clearance_margin_m
        self.rows = filter_rows(kinematics, scene, position_uncertainty_m, target_conductor, cfg)
        self._act = np.flatnonzero(self.rows.active)
        h = scene.n_conductors + len(scene.obstacle_names)
        target_row = self.rows.target_row
        whole_stop = np.flatnonzero(self._act == target_row).astype(np.int64)
        self._cycle = CompiledFunction(_cycle_function(kinematics, h, len(self._act), self._act, cfg, whole_stop))
        table = np.concatenate([scene.hazard_segments_m.reshape(-1, 6), scene.hazard_radii_m[:, None]], axis=1)
        self._cycle.bind(5, kinematics.tool_params)
        self._cycle.bind(6, table.ravel())
        self._cycle.bind(7, self.rows.d_min[self._act])
        watched = monitor_rows(
            kinematics,
            scene,
            position_uncertainty_m=position_uncertainty_m,
            target_conductor=target_conductor,
            tracking_error_m=cfg.tracking_error_m,
        )
        self._cycle.bind(8, watched.d_min[self._act])
        self._cond = self.rows.is_conductor_row[self._act]
        self._names = [self.rows.names[int(i)] for i in self._act]
        self._row_names = [
            *self._names,
            *(f"{n} (stop)" for n in self._names),
            *(f"{self._names[int(m)]} (stop, closest)" for m in whole_stop),
        ]
        n = cfg.max_rows
        self.n_constraints = n
        w = np.asarray(cfg.joint_weights, float)
        self._w = w
        # The QP is solved in u = (v - v_prev) / (a dt), so one cycle of acceleration is |u| <= 1 on every
        # joint (OSQP converges far faster on O(1) boxes than on +-0.008 rad/s). The cost aims at the
        # nominal command limited to |u| <= 1; the box is hard at |u| <= 3, so the clearance rows can
        # take up to three cycles' acceleration where one would not save a clearance, and the
        # projection uses no more than they need. Ruckig and the monitor enforce the true acceleration
        # and jerk limits on what is sent. (A soft |u| <= 1 with penalized slack variables doubled the
        # QP and made it stiff: ADMM needed 400-2,400 iterations where a row needed the slack.)
        self._d = DDQ_MAX_RAD_S2 * cfg.cycle_s
        self._pscale = 1.0 / float(self._d.max()) ** 2
        P = sp.csc_matrix(np.diag(self._d * w * self._d * self._pscale))
        marker = 2.0 + np.arange(n * N_JOINTS, dtype=float).reshape(n, N_JOINTS)  # to find the block's slots
        A = sp.csc_matrix(np.vstack([marker, np.eye(N_JOINTS)]))  # barrier rows; the box on u
        m = A.shape[0]
        self._l = np.full(m, -_INF)
        self._u = np.full(m, _INF)
        prob = osqp.OSQP()
        prob.setup(
            P,
            np.zeros(N_JOINTS),
            A,
            self._l,
            self._u,
            verbose=False,
            warm_starting=True,
            polishing=False,
            max_iter=cfg.max_iterations,
            **({"time_limit": cfg.time_limit_s} if cfg.time_limit_s else {}),
            eps_abs=cfg.tolerance,
            eps_rel=cfg.tolerance,
            check_termination=5,
            # No Ruiz scaling: the rows arrive unit-normalized, and scaling computed at setup would be
            # computed from the placeholder block, then applied to every later cycle's rows (with it,
            # ADMM needed 10-30x the iterations and often did not converge in 800).
            scaling=0,
            rho=_RHO,
            adaptive_rho_interval=25,  # fixed, not timed: the same inputs give the same iterations
        )
        self._solver = _Solver(prob)
        self._Ax = A.data.copy()
        pos = {v: k for k, v in enumerate(A.data) if v >= 2.0}
        self._dense_idx = np.array([pos[2.0 + r * N_JOINTS + c] for c in range(N_JOINTS) for r in range(n)])
        self._Ax[self._dense_idx] = 0.0
        self._qvec = np.zeros(N_JOINTS)
        self._zero = np.zeros(N_JOINTS)
        self._block = np.zeros((n, N_JOINTS))
        self._slot_of: dict[int, int] = {}
        self._live = np.zeros(0, np.int64)
        self._slots = np.zeros(0, np.int64)
        self.last_iterations = 0
        self.folds = 0
        """QPs solved again with nearly opposite rows folded (`_fold_opposite_rows`), since setup."""

    def _assign_slots(self, live: np.ndarray) -> np.ndarray:
        """QP row of each live constraint. A constraint keeps its row while it stays live, so OSQP's
        warm-started duals still belong to the same constraint next cycle."""
        keep = {r: k for r, k in self._slot_of.items() if r in set(live.tolist())}
        free = [k for k in range(self.n_constraints) if k not in keep.values()]
        for r in live.tolist():
            if r not in keep:
                keep[r] = free.pop(0)
        self._slot_of = keep
        return np.array([keep[r] for r in live.tolist()], dtype=np.int64)

    def follow_monitor(self, thresholds_m: np.ndarray) -> None:
        """The monitor's thresholds now, one per row (`Monitor.thresholds_m`): the stop look-ahead
        guards those, including a row a tight start has lowered until the arm moves away."""
        self._cycle.bind(8, np.asarray(thresholds_m, float)[self._act])

    def clearance_slack(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Each constrained row's d - d_min, its gradient (rows, 6) and its name, at q (for analysis tools)."""
        d, jac = self.rows.evaluate(q)
        return d[self._act] - self.rows.d_min[self._act], jac[self._act], self._names

    def cycle_terms(
        self, q: np.ndarray, v_prev: np.ndarray, v_nominal: np.ndarray, dq: np.ndarray, ddq: np.ndarray
    ) -> list[np.ndarray]:
        """One evaluation of the cycle's compiled graph without the solve, as `filter` makes it:
        slacks, excess, rows, right-hand sides (and the retry's), the box in u, the cost, the joint
        velocity box (lo, hi, rad/s), the flags and the aim (for benches and analysis tools)."""
        return self._cycle.call_free((0, 1, 2, 3, 4), q, v_prev, v_nominal, dq, ddq)

    def joint_bounds(
        self, q: np.ndarray, v_prev: np.ndarray, v_nominal: np.ndarray, dq: np.ndarray, ddq: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The joint velocity box (lo, hi) the command must lie in this cycle, rad/s."""
        terms = self.cycle_terms(q, v_prev, v_nominal, dq, ddq)
        return terms[8], terms[9]

    def _fold_opposite_rows(
        self, live: np.ndarray, slots: np.ndarray, u_brake: np.ndarray, box_l: np.ndarray, box_u: np.ndarray
    ) -> bool:
        """After a failed retry: a live row g_i u >= l_i nearly opposite to others g_k u >= l_k
        (g_i . g_k < -1 + OPPOSITE_ROWS_TOL) is pinned, g_i u = g_i u_b with u_b braking, and each of
        those others becomes (g_i + g_k) u >= (g_i + g_k) u_b. Braking meets every row (the retry asks
        no more of any), so with g_i u fixed at g_i u_b each new row implies its old one: the set is a
        subset of the rows' set, holds u_b, and is well conditioned (g_i + g_k is nearly orthogonal to
        g_i). Between nearly opposite rows ADMM crawls along the sliver they leave (a tool's stop
        passing its own line: the rows for the stop's end and for its closest point pull opposite
        ways), and 20,000 iterations did not reach "solved". Changes the QP's rows in place; True if
        any row was pinned (the caller restores the upper bounds)."""
        if live.size < 2 or np.any(u_brake < box_l) or np.any(u_brake > box_u):
            return False
        g = self._block[slots]
        low = self._l[slots].copy()
        meets = g @ u_brake >= low - 1e-9  # braking keeps the row (by construction; checked)
        opposite = (g @ g.T < -1.0 + OPPOSITE_ROWS_TOL) & meets[:, None] & meets[None, :]
        done = np.zeros(len(g), bool)
        for i in range(len(g)):
            others = np.flatnonzero(opposite[i] & ~done)
            if done[i] or others.size == 0:
                continue
            done[i] = True
            self._l[slots[i]] = self._u[slots[i]] = float(g[i] @ u_brake)
            for k in others:
                e = g[i] + g[k]
                e /= max(float(np.linalg.norm(e)), 1e-12)
                self._block[slots[k]] = e
                self._l[slots[k]] = float(e @ u_brake)
                done[k] = True
        if not done.any():
            return False
        self._Ax[self._dense_idx] = self._block.T.ravel()
        self.folds += 1
        return True

    def reset(self) -> None:
        """Forget the warm start and the row slots (a new episode, or a re-arm): each run starts from
        the same solver state, so its result does not depend on what ran before."""
        self._solver.restart(_RHO)
        self._slot_of = {}
        self._live = np.zeros(0, np.int64)
        self._slots = np.zeros(0, np.int64)

    def _fallback(self, reason: str, t0: float, slack: float = math.nan, cslack: float = math.nan) -> FilterResult:
        return FilterResult(
            FilterStatus.FALLBACK, self._zero.copy(), math.nan, slack, cslack, "", reason, time.perf_counter() - t0
        )

    def filter(
        self,
        q: np.ndarray,
        v_nominal: np.ndarray,
        v_prev: np.ndarray,
        dq: np.ndarray | None = None,
        ddq: np.ndarray | None = None,
    ) -> FilterResult:
        """The safe velocity for the setpoint (q, dq, ddq) being sent, given the policy's `v_nominal`
        and the last command `v_prev` (dq defaults to v_prev and ddq to zero: a settled setpoint)."""
        t0 = time.perf_counter()
        dq = v_prev if dq is None else dq
        ddq = self._zero if ddq is None else ddq
        slack_all, excess, rows, rhs, rhs_braking, box_l, box_u, qvec, lo, hi, flags, aim = self.cycle_terms(
            q, v_prev, v_nominal, dq, ddq
        )
        if not math.isfinite(float(flags[2])):
            if not math.isfinite(float(np.sum(q) + np.sum(v_prev) + np.sum(dq) + np.sum(ddq))):
                return self._fallback("non-finite state", t0)
            if not math.isfinite(float(np.sum(v_nominal))):
                return self._fallback("non-finite nominal command", t0)
            return self._fallback("non-finite clearance", t0)
        k = int(np.argmin(slack_all)) if slack_all.size else -1
        slack = float(slack_all[k]) if slack_all.size else math.inf
        cslack = float(slack_all[self._cond].min()) if self._cond.any() else math.inf
        if flags[0] > 0:
            return self._fallback("a clearance row no joint can correct", t0, slack, cslack)
        if flags[1] > 0:
            return self._fallback("joint bounds cannot all hold (at a limit, too fast)", t0, slack, cslack)
        if flags[3] > 0:
            # A stop row about to be lost through the smoother's lag: the setpoint follows its own stop
            # for one cycle, whatever the command was. (Braking the command by one cycle of
            # acceleration instead let a joint already braking hard ease off, and the stop end slid on.)
            return FilterResult(
                FilterStatus.MODIFIED,
                self._zero.copy(),
                math.sqrt(float(aim @ aim)),
                slack,
                cslack,
                "stop look-ahead",
                "",
                time.perf_counter() - t0,
                stop_cycle=True,
            )
        n = self.n_constraints
        # Rows that some v in the box could violate (excess > 0); the rest cannot bind this cycle.
        live = np.flatnonzero(excess > 0.0)
        if live.size > n:
            return self._fallback(f"{live.size} clearance rows could bind, the QP holds {n}", t0, slack, cslack)
        if not np.array_equal(live, self._live):
            self._live, self._slots = live, self._assign_slots(live)
        slots = self._slots
        block = self._block
        block[:] = 0.0
        block[slots] = rows.reshape(-1, N_JOINTS)[live]
        self._Ax[self._dense_idx] = block.T.ravel()
        self._l[:n] = -_INF
        self._l[slots] = rhs[live]
        self._l[n : n + N_JOINTS] = box_l
        self._u[n : n + N_JOINTS] = box_u
        self._qvec[:] = qvec
        self._solver.update(self._qvec, self._l, self._u, self._Ax)
        status_val, status, x, self.last_iterations = self._solver.solve()
        if status_val != _SOLVED:
            # A stale warm start (the active set changed) can stall ADMM or fake an infeasibility
            # certificate: one retry from a cold start before giving up. Inside the margin, rows that
            # each demand a gain can conflict; the retry asks of them only what braking gives (still
            # no worse than a stop for any row, and feasible by construction).
            self._l[slots] = rhs_braking[live]
            self._solver.update(self._qvec, self._l, self._u, self._Ax)
            self._solver.cold_start()
            status_val, status, x, it = self._solver.solve()
            self.last_iterations += it
        if status_val != _SOLVED and self._fold_opposite_rows(
            live, slots, np.clip(-v_prev / self._d, -1.0, 1.0), box_l, box_u
        ):
            # The retry's rows with each nearly opposite pair folded (see `_fold_opposite_rows`).
            self._solver.update(self._qvec, self._l, self._u, self._Ax)
            self._solver.cold_start()
            status_val, status, x, it = self._solver.solve()
            self.last_iterations += it
            self._u[:n] = _INF
        if status_val != _SOLVED:
            return self._fallback(f"QP {status}", t0, slack, cslack)
        v = v_prev + self._d * np.asarray(x[:N_JOINTS], float)
        if not math.isfinite(float(v.sum())):
            return self._fallback("QP returned non-finite", t0, slack, cslack)
        # Solutions are accurate to eps; clip to the box so a bound is never exceeded by rounding.
        v = np.clip(v, lo, hi)
        # The intervention is measured against the nominal command limited to one cycle of acceleration
        # (what the smoothing would make of it anyway), so that acceleration limiting alone does not
        # count as the filter changing the command.
        dv = v - aim
        change = math.sqrt(float(dv @ dv))
        status = FilterStatus.MODIFIED if change > 1e-3 else FilterStatus.PASS
        active = self._names[k] if k >= 0 and slack < 0.5 else ""
        return FilterResult(status, v, change, slack, cslack, active, "", time.perf_counter() - t0)


__all__ = [
    "MID_STOP_FRACTIONS",
    "NO_LIMIT",
    "WHOLE_STOP_CLEAR_M",
    "FilterResult",
    "FilterStatus",
    "SafetyConfig",
    "SafetyFilter",
    "stop_speed",
]
