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

import math
import time
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import osqp
import scipy.sparse as sp

from hotstick.core.compiled import CompiledFunction
from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import DDQ_MAX_RAD_S2, N_JOINTS
from hotstick.core.scene import SceneGeometry
from hotstick.safety.config import SafetyConfig
from hotstick.safety.constraints import NO_LIMIT, ClearanceRows
from hotstick.safety.cycle_terms import MID_STOP_FRACTIONS, WHOLE_STOP_CLEAR_M, cycle_function, stop_speed
from hotstick.safety.monitor import monitor_rows
from hotstick.safety.stop_check import capsule_reach_m

_INF = osqp.constant("OSQP_INFTY")  # OSQP reads bounds at or beyond this as absent
_SOLVED = osqp.constant("OSQP_SOLVED")
_INFEASIBLE = osqp.constant("OSQP_PRIMAL_INFEASIBLE")
_RHO = 0.1  # OSQP's initial ADMM step size


OPPOSITE_ROWS_TOL = 1e-3
"""Two QP rows whose unit normals' dot product is below -1 + this count as nearly opposite (see
`SafetyFilter._fold_opposite_rows`)."""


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
        self._cycle = CompiledFunction(
            cycle_function(kinematics, h, len(self._act), self._act, cfg, whole_stop, broad_phase=cfg.broad_phase)
        )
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
        self._cycle.bind(9, self.rows.row_capsules[self._act] @ capsule_reach_m(kinematics.capsules))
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
