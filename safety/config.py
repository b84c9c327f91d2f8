"""The safety layer's parameters: the filter's margins and QP, the smoothing, the monitor's budget."""

from __future__ import annotations

from dataclasses import dataclass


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
    the lag is back at this fraction less the cycle's own advance. (It also yields below this fraction
    where the lag a cycle on would come within `safety.layer.PREDICTED_YIELD_MARGIN_M` of the brake's,
    then only that far.) A held arm then presses with a bounded force instead of the
    setpoints running away from it: the tool on its target conductor, which lies up to the scene's
    position uncertainty nearer than surveyed, held the arm back 18-20 mm and braked half the
    trained liveline episodes before."""
    stop_lookahead_buffer_m: float = 0.005
    """The stop look-ahead (see `safety.cycle_terms`) brakes the setpoint where its stop end is about to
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
    broad_phase: bool = True
    """Each cycle, rows that provably cannot bind are not evaluated further by the filter
    (`safety.cycle_terms`), nor rows that cannot matter at the monitor's stop samples
    (`safety.stop_check`): the same QP, command, flags and checks as with every row evaluated
    (False), with less work."""
