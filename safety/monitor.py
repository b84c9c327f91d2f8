"""The independent monitor: checks what will actually be sent, after the filter and the smoothing.

The filter's guarantee is about the QP's answer; smoothing changes the command after it. So the
monitor checks the next setpoint itself, and the jerk-limited stop from it: finite numbers, joint
positions, speeds, accelerations and jerk within limits, and every clearance held at the setpoint
and along the stop, from exact capsule distances (not the filter's linearization). It
uses looser thresholds than the filter: the MAD plus position uncertainty plus the tracking budget
(the arm lags its setpoints by up to that), and the tracking budget for contact; so it trips only
when something upstream has gone wrong, yet what it passes keeps the real arm clear.
If a check fails, the caller sends the brake instead.

Along the stop, the clearances are evaluated at samples and bounded between them: a row's distance
changes no faster than its capsules' points move, and a point moves at most sum_j R_j |dq_j| (R_j a
bound on its distance from joint j's axis, from the DH lengths), so over an interval of path length
L between samples with slacks s0 and s1 the slack stays >= (s0 + s1 - L) / 2. Samples alone let a
fast stop pass through a thin conductor between two of them: in the 10,000-episode verification the
tool, swung by the wrist at 2.8 rad/s, had a stop that crossed its target conductor between samples
125 mm apart, and struck it.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import ruckig

from hotstick.core.compiled import CompiledFunction
from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import (
    DDDQ_MAX_RAD_S3,
    DDQ_MAX_RAD_S2,
    DQ_MAX_RAD_S,
    N_JOINTS,
    Q_MAX_RAD,
    Q_MIN_RAD,
)
from hotstick.core.scene import SceneGeometry
from hotstick.core.smoothing import Setpoint
from hotstick.safety.constraints import ClearanceRows, rows_sx
from hotstick.safety.stop_check import capsule_reach_m, stop_check_function

_TOL = 1e-6
START_TOLERANCE_M = 1e-4
"""How much closer than at the start a row already inside its threshold may come (numerical slack)."""
REFINE_DEPTH = 2
"""Levels of finer sampling for a stop interval whose bound fails (each divides it by stop_samples)."""
CLEARANCE_REFUSAL = "clearance at the setpoint or along its stop"
"""The reason of a refusal on clearance (`Monitor.explain_refusal` says where)."""


@dataclass(frozen=True)
class MonitorResult:
    ok: bool
    reason: str
    """What failed ('' when ok)."""
    min_slack_m: float
    """Smallest clearance beyond the monitor's threshold, at the setpoint and along its stop."""
    stop_time_s: float


def monitor_rows(
    kinematics: Kinematics,
    scene: SceneGeometry,
    *,
    position_uncertainty_m: float,
    target_conductor: int,
    tracking_error_m: float,
) -> ClearanceRows:
    """The rows the monitor checks, with its thresholds: the MAD + uncertainty + the tracking budget
    from energized conductors, the tracking budget for contact, and the setpoint may lead a tool
    touching its target by the budget."""
    return ClearanceRows(
        kinematics,
        scene,
        clearance_m=scene.clearance_m + position_uncertainty_m + tracking_error_m,
        contact_margin_m=tracking_error_m,
        target_conductor=target_conductor,
        target_touch_m=-tracking_error_m,
        position_uncertainty_m=position_uncertainty_m,
    )


class Monitor:
    """Allocated once; `check` each cycle."""

    def __init__(
        self,
        kinematics: Kinematics,
        scene: SceneGeometry,
        *,
        position_uncertainty_m: float,
        target_conductor: int,
        cycle_s: float,
        tracking_error_m: float,
        stop_samples: int = 6,
        broad_phase: bool = True,
    ) -> None:
        """`broad_phase`: rows that cannot matter to a check are not evaluated at its samples
        (`safety.stop_check`; the same results as with every row evaluated)."""
        self.cycle_s = cycle_s
        self._kin = kinematics
        self.rows = monitor_rows(
            kinematics,
            scene,
            position_uncertainty_m=position_uncertainty_m,
            target_conductor=target_conductor,
            tracking_error_m=tracking_error_m,
        )
        active = np.flatnonzero(self.rows.active)
        self._names = [self.rows.names[int(i)] for i in active]
        h = scene.n_conductors + len(scene.obstacle_names)
        arm = kinematics.symbolic
        hazards = ca.SX.sym("hazards", h, 7)
        rows, _ = rows_sx(arm, hazards)
        one = ca.Function(
            "m1", [arm.q, arm.tool, ca.reshape(hazards.T, -1, 1)], [ca.vertcat(*[rows[i] for i in active])]
        )
        n = stop_samples + 1  # the setpoint and the samples of its stop
        # Only rows to conductors and obstacles are bounded between samples, the thin hazards a stop
        # can pass through. The ground and the arm's own links (>= 4.6 cm radius) are left to the
        # samples: the capsule-wide bound is loose there (a tool swung at speed beside the forearm was
        # refused for its tip's travel, though only its base passes the forearm); nothing passes
        # through the ground, and a swung point dips below the chord between samples only by the
        # sagitta L^2/8R (~1.4 mm for the tool's tip 125 mm apart on a 1.4 m radius).
        fn = stop_check_function(kinematics, h, self.rows, active, n, broad_phase=broad_phase)
        self._fn = CompiledFunction(fn)
        self._rows_at = one  # uncompiled: for a re-arm's distances
        self._active = active
        self._d_min = self.rows.d_min[active]
        self._floor = self._d_min.copy()
        self._tight = False
        self._rows_evaluated = 0
        self._refused_stop: float | None = None
        """The duration of the last check's stop when it was refused on clearance (see explain_refusal)."""
        self._fn.bind(6, self._floor)
        table = np.concatenate([scene.hazard_segments_m.reshape(-1, 6), scene.hazard_radii_m[:, None]], axis=1)
        self._fn.bind(4, kinematics.tool_params)
        self._fn.bind(5, table.ravel())
        self._fn.bind(7, self._d_min)
        self._fn.bind(8, self.rows.row_capsules[active] @ capsule_reach_m(kinematics.capsules))
        self._tool, self._table = np.asarray(kinematics.tool_params, float), table.ravel()
        self._samples = stop_samples
        self._fractions = (np.arange(stop_samples) + 1.0) / stop_samples
        self._qs = np.zeros((n, N_JOINTS))
        self._vs = np.zeros((n, N_JOINTS))
        self._sub_qs = np.zeros((n, N_JOINTS))  # an interval's own samples, when it is refined
        self._sub_vs = np.zeros((n, N_JOINTS))
        # |q| <= 2 pi is the UR10 range (symmetric), so one table serves every check.
        self._limits = np.concatenate(
            [
                DQ_MAX_RAD_S * (1 + _TOL),
                DDQ_MAX_RAD_S2 * (1 + _TOL),
                DDDQ_MAX_RAD_S3 * (1 + 1e-3),
                np.maximum(-Q_MIN_RAD, Q_MAX_RAD),
            ]
        )
        self._otg = ruckig.Ruckig(N_JOINTS)
        self._inp, self._traj = ruckig.InputParameter(N_JOINTS), ruckig.Trajectory(N_JOINTS)
        inp = self._inp
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.synchronization = ruckig.Synchronization.No
        inp.target_velocity, inp.target_acceleration = [0.0] * N_JOINTS, [0.0] * N_JOINTS
        inp.max_velocity = list(DQ_MAX_RAD_S * 1.01)
        inp.max_acceleration = list(DDQ_MAX_RAD_S2)
        inp.max_jerk = list(DDDQ_MAX_RAD_S3)

    def tracking_error(self, q_measured: np.ndarray, q_setpoint: np.ndarray) -> float:
        """The largest distance between a capsule point of the measured arm and the same point at the
        setpoint (nan if the measurement is not finite)."""
        d = self._kin.points(q_measured) - self._kin.points(q_setpoint)
        return float(np.sqrt(np.max(np.einsum("ij,ij->i", d, d))))

    def _refined(self, t0: float, span: float, depth: int) -> float:
        """The lowest slack on the stop between t0 and t0 + span, from `stop_samples` finer samples and
        the bound between them (refined again where it fails, `depth` more levels); < 0 refuses."""
        at, n = self._traj.at_time, self._samples
        step = span / n
        for i in range(n + 1):
            self._sub_qs[i], self._sub_vs[i], acc = at(t0 + i * step)
            if i == 0:
                a0 = np.asarray(acc)  # the rest of a stop is the stop from this state
        at_samples, between, room, _, _ = self._fn.call_free(
            (0, 1, 2, 3), self._sub_qs.ravel(), self._sub_vs.ravel(), a0, step
        )
        if not room[0] >= 0.0:
            return -np.inf  # a joint past its limit between the coarse samples: refused all the same
        return self._scan(float(at_samples[0]), between, t0, step, depth)

    def _scan(self, lowest: float, between: np.ndarray, t0: float, span: float, depth: int) -> float:
        """`lowest` (the slack at the samples) lowered by each interval's bound, an interval whose bound
        fails refined `depth` levels deep; returns as soon as it is below zero."""
        if not lowest >= 0.0:
            return lowest
        for k in range(len(between)):
            low = float(between[k])
            if not low >= 0.0 and depth > 0:
                low = self._refined(t0 + k * span, span, depth - 1)
            lowest = min(lowest, low)
            if not lowest >= 0.0:
                return lowest
        return lowest

    def check(self, sp: Setpoint, previous: Setpoint) -> MonitorResult:
        self._refused_stop = None
        q, dq, ddq = sp.q_rad, sp.dq_rad_s, sp.ddq_rad_s2
        if not np.isfinite(q.sum() + dq.sum() + ddq.sum()):
            return MonitorResult(False, "non-finite setpoint", float("nan"), 0.0)
        # All limit checks as one comparison against a stacked table (each numpy call costs ~2 us here).
        jerk = (ddq - previous.ddq_rad_s2) / self.cycle_s
        over = np.abs(np.concatenate([dq, ddq, jerk, q])) > self._limits
        if over.any():
            kind = ("joint speed limit", "joint acceleration limit", "joint jerk limit", "joint position limit")
            return MonitorResult(False, kind[int(np.flatnonzero(over)[0]) // N_JOINTS], float("nan"), 0.0)
        inp = self._inp
        inp.current_position, inp.current_velocity, inp.current_acceleration = q.tolist(), dq.tolist(), ddq.tolist()
        try:
            res = self._otg.calculate(inp, self._traj)
        except (RuntimeError, ValueError):
            return MonitorResult(False, "no stop trajectory", float("nan"), 0.0)
        if res not in (ruckig.Result.Working, ruckig.Result.Finished):
            return MonitorResult(False, "no stop trajectory", float("nan"), 0.0)
        duration = self._traj.duration
        self._qs[0], self._vs[0] = q, dq
        at = self._traj.at_time
        for k, f in enumerate(self._fractions, start=1):
            self._qs[k], self._vs[k], _ = at(duration * f)
        at_samples, between, room, closest, evaluated = self._fn.call_free(
            (0, 1, 2, 3), self._qs.ravel(), self._vs.ravel(), ddq, duration / self._samples
        )
        self._rows_evaluated = int(evaluated[0])
        if room[0] < 0.0:
            return MonitorResult(False, "joint position limit while stopping", float("nan"), duration)
        # An interval whose bound fails is sampled again, finer (the bound is loose where a long tool
        # swings about its base: the tip's worst-case reach counts for the whole capsule).
        lowest = self._scan(float(at_samples[0]), between, 0.0, duration / self._samples, REFINE_DEPTH)
        if not lowest >= 0.0:
            self._refused_stop = duration
            return MonitorResult(False, CLEARANCE_REFUSAL, lowest, duration)
        if self._tight:
            self._raise_floor(closest)
        return MonitorResult(True, "", lowest, duration)

    def explain_refusal(self, result: MonitorResult) -> str:
        """`result`'s reason, for a clearance refusal with where the refused stop comes closest: the
        row, its slack and the time into the stop. Only for the last `check` (its stop is the one
        kept); 40 exact evaluations (about 1 ms), so asked for when a refusal ends in a brake, not
        every cycle."""
        if result.ok or result.reason != CLEARANCE_REFUSAL or self._refused_stop is None:
            return result.reason
        return f"{CLEARANCE_REFUSAL} ({self._closest_on_stop(self._refused_stop)})"

    def rearm(self, q_rad: np.ndarray) -> None:
        """The arm starts (or restarts) at rest at `q_rad`. A row it already holds tighter than the
        monitor's threshold (a ready start 20-30 mm from a post, inside the 30 mm contact threshold)
        would refuse every setpoint, moving away included: that row's threshold becomes its distance
        now, so setpoints and stops may not bring it closer, and it rises with every accepted
        setpoint back to the full threshold (DESIGN: inside a margin, move away or stop)."""
        d = np.asarray(self._rows_at(np.asarray(q_rad, float), self._tool, self._table)).ravel()
        self._floor = np.minimum(self._d_min, d - START_TOLERANCE_M)
        self._tight = bool(np.any(self._floor < self._d_min))
        self._fn.bind(6, self._floor)

    @property
    def rows_evaluated(self) -> int:
        """Rows the last check evaluated at its stop's samples (the rest were bounded away from
        mattering; refined intervals not counted)."""
        return self._rows_evaluated

    @property
    def tight(self) -> bool:
        """Some row's threshold is still lowered by the start (see `rearm`)."""
        return self._tight

    @property
    def thresholds_m(self) -> np.ndarray:
        """Each row's threshold now, over all `rows` (d_min; lower for a row a tight start holds)."""
        full = self.rows.d_min.astype(float).copy()
        full[self._active] = self._floor
        return full

    def _raise_floor(self, closest: np.ndarray) -> None:
        """An accepted setpoint raises each tight row's threshold toward d_min, never lower: to its
        verified stop's closest sample less START_TOLERANCE_M, so no later stop comes closer than that,
        and none below the start's distance less it. (The setpoint's own distance asked more: an
        unsynchronized stop curves, and stops of an arm moving away dipped micrometres below it,
        refused.)"""
        floor = np.maximum(self._floor, np.minimum(self._d_min, closest - START_TOLERANCE_M))
        self._tight = bool(np.any(floor < self._d_min))
        self._floor = floor
        self._fn.bind(6, floor)

    def _closest_on_stop(self, duration: float, samples: int = 40) -> str:
        """Where the refused stop (the last one computed) comes closest: the row, its slack and the time
        into the stop, from `samples` exact evaluations; a slack >= 0 there means the stop was refused
        on the bound between the monitor's samples, not at a sample."""
        worst = (np.inf, 0, 0.0)
        for t in np.linspace(0.0, duration, samples + 1):
            q, _, _ = self._traj.at_time(float(t)) if t > 0 else (self._qs[0], None, None)
            slack = self.rows.evaluate(np.asarray(q, float))[0][self._active] - self._floor
            k = int(np.argmin(slack))
            if slack[k] < worst[0]:
                worst = (float(slack[k]), k, float(t))
        slack, k, t = worst
        return f"{self._names[k]} {1000 * slack:+.0f} mm at {t:.2f} s of a {duration:.2f} s stop"
