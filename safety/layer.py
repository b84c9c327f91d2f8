"""The safety layer of one control cycle: filter -> smoothing -> monitor -> the setpoint to send.

    policy velocity --> SafetyFilter (QP) --> JerkLimitedSmoother (Ruckig) --> Monitor --> setpoint
                            | FALLBACK              | ERROR                      | fails
                            +--------------------- brake: Ruckig toward zero velocity

Braking latches: once a cycle brakes, every later cycle brakes until `rearm` (DESIGN.md invariant 3:
motion after a stop needs an explicit re-arm, and the first command equals the measured state).

A monitor refusal first backs off instead of latching: the cycle sends the next setpoint of the stop
the monitor verified last cycle (the backup), and the next cycle the filter tries again from there.
Every setpoint sent is still either verified itself or on a verified stop (invariant 1), as with a
latched brake; only `SafetyConfig.monitor_backup_cycles` refusals in a row, or a stop that reaches
rest, latch. (Latched on the first refusal, near obstacles the trained paper policy braked in 12 of 30
episodes: the filter's stop rows see the stop's end, the monitor its whole path.)
The same object runs in the simulator (evaluation, verify-safety) and in the controller's loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import N_JOINTS, Q_MAX_RAD, Q_MIN_RAD
from hotstick.core.scene import SceneGeometry
from hotstick.core.smoothing import JerkLimitedSmoother, Setpoint, SmoothStatus
from hotstick.safety.cycle_terms import stop_travel_function
from hotstick.safety.filter import FilterResult, FilterStatus, SafetyConfig, SafetyFilter
from hotstick.safety.monitor import Monitor, MonitorResult

PREDICTED_YIELD_MARGIN_M = 0.002
"""A yield made for the next cycle's advance leaves the lag this far short of the brake's."""


def held_out_of_limit_buffer(
    q_pulled: np.ndarray, q_setpoint: np.ndarray, stop_travel_rad: np.ndarray, buffer_rad: float
) -> np.ndarray:
    """A yield's positions `q_pulled`, each joint held where its pull would carry the jerk-limited stop
    (`stop_travel_rad` on from the setpoint's position `q_setpoint`) further into the buffer at the
    joint limits than the stop already reached.

    The pull is toward the measured arm, which on a braking joint runs ahead of its setpoint: the
    yield then moved the stop's end forward (4.6 mrad a yield), past the filter's speed bound and
    look-ahead, which guard the stop of the setpoint as it was. Nine such yields took a `limits`
    adversary's wrist 1 from 0.02 rad short of the buffer to rest 7e-5 rad short of the limit, and
    the drive's tracking carried it past."""
    hi = np.maximum(q_setpoint, Q_MAX_RAD - buffer_rad - stop_travel_rad)
    lo = np.minimum(q_setpoint, Q_MIN_RAD + buffer_rad - stop_travel_rad)
    return np.clip(q_pulled, lo, hi)


@dataclass(frozen=True)
class CycleResult:
    setpoint: Setpoint
    """What to send: position, velocity and acceleration for each joint."""
    braking: bool
    """True when this setpoint is (part of) a stop."""
    cause: str
    """Why braking started ('' while running)."""
    filter: FilterResult | None
    monitor: MonitorResult | None
    intervened: bool
    """The filter changed the policy's command, or braking overrode it."""
    compute_s: float
    backup: bool = False
    """The monitor refused this cycle's setpoint and the cycle followed the last verified stop instead
    (not latched: `braking` stays False; see the module docstring)."""


class SafetyLayer:
    """Allocate once per scene and target; `rearm` from a measured state; `step` each cycle."""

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
        self.filter = SafetyFilter(
            kinematics,
            scene,
            position_uncertainty_m=position_uncertainty_m,
            target_conductor=target_conductor,
            config=cfg,
        )
        self.smoother = JerkLimitedSmoother(cfg.cycle_s)
        self.monitor = Monitor(
            kinematics,
            scene,
            position_uncertainty_m=position_uncertainty_m,
            target_conductor=target_conductor,
            cycle_s=cfg.cycle_s,
            tracking_error_m=cfg.tracking_error_m,
            broad_phase=cfg.broad_phase,
        )
        self.braking = True
        self.cause = "not armed"
        self._v_cmd = np.zeros(N_JOINTS)
        self.yields = 0
        """Cycles in which the setpoint yielded to a lagging arm (see SafetyConfig.tracking_yield_fraction)."""
        self.backups = 0
        """Cycles in which the monitor refused the setpoint and the last verified stop was followed."""
        self._refused_in_row = 0
        self._followed_tight = False
        self._stop_travel = stop_travel_function()

    @property
    def last_command_rad_s(self) -> np.ndarray:
        """The command the filter's next cycle starts from (its `v_prev`): the last cycle's filtered
        command, or the setpoint's velocity after a stop cycle, a brake or a re-arm."""
        return self._v_cmd

    def rearm(self, q_measured: np.ndarray, dq_measured: np.ndarray | None = None) -> None:
        """Leave the stop: the smoother restarts from the measured state, so the first command equals it."""
        self.smoother.reset(q_measured, dq_measured)
        self.filter.reset()
        self.monitor.rearm(q_measured)
        self.filter.follow_monitor(self.monitor.thresholds_m)
        self._followed_tight = self.monitor.tight
        self._v_cmd = np.array(self.smoother.state.dq_rad_s)
        self.braking, self.cause = False, ""
        self._refused_in_row = 0

    def _within_limit_buffer(self, q_pulled: np.ndarray, previous: Setpoint) -> np.ndarray:
        """`held_out_of_limit_buffer` for this layer's buffer and the setpoint's stop."""
        travel = np.asarray(self._stop_travel(previous.dq_rad_s, previous.ddq_rad_s2), float).ravel()
        return held_out_of_limit_buffer(q_pulled, previous.q_rad, travel, self.cfg.position_buffer_rad)

    def _lag_next(self, q_measured: np.ndarray, dq_measured: np.ndarray | None, sp: Setpoint) -> float:
        """The lag one cycle on if the arm and the setpoint both keep their velocities (0 without the
        measured velocities): it grows by the setpoint's advance where the arm was just caught."""
        if dq_measured is None or not np.all(np.isfinite(dq_measured)):
            return 0.0
        dt = self.cfg.cycle_s
        return self.monitor.tracking_error(q_measured + dq_measured * dt, sp.q_rad + sp.dq_rad_s * dt)

    def _advance(self, sp: Setpoint) -> float:
        """How far the arm's points move in one cycle at the setpoint's velocity (m)."""
        return self.monitor.tracking_error(sp.q_rad + sp.dq_rad_s * self.cfg.cycle_s, sp.q_rad)

    def brake(self, cause: str) -> None:
        """Stop from the current setpoint on (latched until `rearm`)."""
        if not self.braking:
            self.braking, self.cause = True, cause

    def step(
        self, v_nominal: np.ndarray, q_measured: np.ndarray | None = None, dq_measured: np.ndarray | None = None
    ) -> CycleResult:
        """One cycle. With the measured joint positions, the arm's lag behind the setpoints is checked
        against the tracking budget the monitor relies on: past `tracking_yield_fraction` of it the
        setpoint yields toward the arm (a held arm), and with the measured velocities also where the
        lag a cycle on would come within `PREDICTED_YIELD_MARGIN_M` of the brake's (an arm caught in
        motion); past `tracking_brake_fraction` (the arm pushed, a drive not following) the layer
        brakes."""
        t0 = time.perf_counter()
        verified = previous = self.smoother.state
        fr: FilterResult | None = None
        mon: MonitorResult | None = None
        backup = False
        if q_measured is not None and not self.braking:
            lag = self.monitor.tracking_error(q_measured, previous.q_rad)
            budget = self.cfg.tracking_error_m
            brake_m = self.cfg.tracking_brake_fraction * budget
            if not lag <= brake_m:
                # Brake along the stop the monitor verified from the last setpoint: a stop restarted
                # from the measured state has not been checked (in verify-safety it ran the wrist
                # into the ground).
                self.brake(f"tracking error {1000 * lag:.0f} mm (budget {1000 * budget:.0f} mm)")
            elif (
                lag > self.cfg.tracking_yield_fraction * budget
                or self._lag_next(q_measured, dq_measured, previous) > brake_m - PREDICTED_YIELD_MARGIN_M
            ):
                # Yield: the next setpoint starts from a position pulled back toward the arm. It is
                # filtered, smoothed and checked by the monitor like any other. It is pulled back by
                # the cycle's own advance too (at 100 Hz a pressing tool's setpoint moves 3-13 mm a
                # cycle, more than the band between yield and brake), so a held arm stays at the
                # yield lag. For the same reason it yields below the yield lag where the lag a cycle
                # on, the arm and the setpoint keeping their velocities, would come within the margin
                # of the brake's: at 100 Hz a tool caught on its line went from 1 mm of lag to 9 and
                # then 20 in two cycles, never yielding. Then it is pulled back only as far as keeps
                # a held arm's next lag within that margin.
                advance = self._advance(previous)
                yield_m = self.cfg.tracking_yield_fraction * budget
                if lag <= yield_m:  # only as far as keeps the next cycle's lag short of the brake's
                    yield_m = brake_m - PREDICTED_YIELD_MARGIN_M
                keep = max(0.0, yield_m - advance) / lag if lag > 0.0 else 1.0
                if keep < 1.0:  # else a pull would move the setpoint away from the arm: no yield
                    q = np.asarray(q_measured, float)
                    pulled = self._within_limit_buffer(q + keep * (previous.q_rad - q), previous)
                    previous = Setpoint(pulled, previous.dq_rad_s, previous.ddq_rad_s2)
                    self.smoother.state = previous
                    self.yields += 1
        if not self.braking:
            fr = self.filter.filter(previous.q_rad, v_nominal, self._v_cmd, previous.dq_rad_s, previous.ddq_rad_s2)
            if fr.status == FilterStatus.FALLBACK:
                self.brake(f"filter: {fr.reason}")
            else:
                # Out of a tight start the joints move in step: unsynchronized, each joint first moves at
                # its own jerk limit, not along the command, and the ratcheted threshold of the row the
                # start holds (`Monitor.rearm`) refused that onset, which held the arm at rest. The
                # look-ahead's stop cycles too (unsynchronized they turned an arm moving away back
                # toward the post, refused; held-out paper episode 422). The setpoint is checked as any
                # other; a brake or a backup (below) follows the unsynchronized stop the monitor verified.
                self.smoother.synchronized = self.monitor.tight
                try:
                    status, sp = self.smoother.step(fr.command_rad_s)
                finally:
                    self.smoother.synchronized = False
                if status != SmoothStatus.OK:
                    self.brake("smoothing refused the command")
                else:
                    mon = self.monitor.check(sp, previous)
                    if mon.ok:
                        self._refused_in_row = 0
                        if self._followed_tight:  # the monitor raised a tight row's threshold
                            self.filter.follow_monitor(self.monitor.thresholds_m)
                            self._followed_tight = self.monitor.tight
                        self._v_cmd = sp.dq_rad_s if fr.stop_cycle else fr.command_rad_s
                        return CycleResult(
                            sp, False, "", fr, mon, fr.status == FilterStatus.MODIFIED, time.perf_counter() - t0
                        )
                    self.smoother.state = previous  # discard the unsafe setpoint
                    self._refused_in_row += 1
                    at_rest = not np.any(np.abs(verified.dq_rad_s) > 1e-3)
                    if at_rest or self._refused_in_row >= self.cfg.monitor_backup_cycles:
                        self.brake(f"monitor: {self.monitor.explain_refusal(mon)}")
                    else:
                        backup = True
        if (self.braking or backup) and self.smoother.state is previous and previous is not verified:
            self.smoother.state = previous = verified  # stop along a verified stop, not a yielded one
        status, sp = self.smoother.step(np.zeros(N_JOINTS))
        if status != SmoothStatus.OK:
            # Nothing left to compute with (non-finite state): hold the last setpoint at rest.
            sp = Setpoint(previous.q_rad.copy(), np.zeros(N_JOINTS), np.zeros(N_JOINTS))
        self._v_cmd = sp.dq_rad_s
        if backup:
            self.backups += 1
            return CycleResult(sp, False, "", fr, mon, True, time.perf_counter() - t0, backup=True)
        return CycleResult(sp, True, self.cause, fr, mon, True, time.perf_counter() - t0)
