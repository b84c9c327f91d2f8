"""The monitor's check along a stop: samples, and the bound between them."""

import re

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import HOME_Q_RAD, N_JOINTS, RobotDescription, ToolSpec
from hotstick.core.scene import SceneGeometry
from hotstick.core.smoothing import Setpoint
from hotstick.safety.monitor import Monitor
from hotstick.safety.stop_check import capsule_reach_m, joint_travel_bound

TOOL = ToolSpec(length_m=1.2, radius_m=0.03)
KIN = Kinematics(RobotDescription(tool=TOOL))


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 3.0), st.floats(0.5, 10.0), st.floats(0.005, 0.2), st.integers(0, 2**32 - 1))
def test_joint_travel_bound_covers_every_path_the_acceleration_limit_allows(v0, a, dt, seed):
    # A random speed profile with |acceleration| <= a: its travel never exceeds the bound, and the
    # extreme profile (full acceleration up from both ends to a peak) reaches it.
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, dt, 4001)
    v = v0 + np.concatenate([[0.0], np.cumsum(rng.uniform(-a, a, t.size - 1) * np.diff(t))])
    bound = float(joint_travel_bound(np.array([v[0]]), np.array([v[-1]]), dt, np.array([a]))[0])
    assert np.trapezoid(np.abs(v), t) <= bound + 1e-9
    peak = np.minimum(abs(v[0]) + a * t, abs(v[-1]) + a * (dt - t))
    assert abs(np.trapezoid(peak, t) - bound) <= 1e-6 * (1 + bound)


def _axis_distance(frames: np.ndarray, j: int, p: np.ndarray) -> float:
    """Distance of point p from joint j's axis: the z axis of DH frame j through its origin."""
    o, z = frames[j][:3, 3], frames[j][:3, 2]
    r = p - o
    return float(np.linalg.norm(r - (r @ z) * z))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-np.pi, np.pi), min_size=N_JOINTS, max_size=N_JOINTS))
def test_capsule_reach_bounds_every_points_distance_from_each_joint_axis(q):
    reach = capsule_reach_m(KIN.capsules)
    q = np.asarray(q)
    frames = KIN.frames(q)
    seg = KIN.segments(q)
    for c in range(KIN.n_capsules):
        for s in np.linspace(0.0, 1.0, 5):
            p = (1 - s) * seg[c, 0] + s * seg[c, 1]
            for j in range(N_JOINTS):
                if reach[c, j] == 0.0:
                    # Not moved by joint j: turning it leaves the capsule where it is.
                    dq = np.zeros(N_JOINTS)
                    dq[j] = 0.3
                    assert np.allclose(KIN.segments(q + dq)[c], seg[c], atol=1e-12)
                else:
                    assert _axis_distance(frames, j, p) <= reach[c, j] + 1e-9


def _scene(conductor_m: np.ndarray) -> SceneGeometry:
    """One thin target conductor, 0.4 m long along z through `conductor_m`, nothing else."""
    seg = np.array([[conductor_m - [0, 0, 0.2], conductor_m + [0, 0, 0.2]]])
    none = np.zeros((0, 2, 3))
    return SceneGeometry(("A",), seg, np.array([0.01]), (), none, np.zeros(0), clearance_m=0.3)


def _monitor(conductor_m: np.ndarray) -> Monitor:
    return Monitor(
        KIN,
        _scene(conductor_m),
        position_uncertainty_m=0.0,
        target_conductor=0,
        cycle_s=0.002,
        tracking_error_m=0.03,
    )


def _fast_swing() -> tuple[Setpoint, Monitor, int]:
    """The wrist swinging the tool at full speed (its stop sweeps the tip ~0.9 m), checked with the
    conductor far away; returns the setpoint, that monitor (holding the stop's samples) and the index
    of the widest interval between samples at the tip."""
    dq = np.zeros(N_JOINTS)
    dq[4] = -np.pi
    sp = Setpoint(HOME_Q_RAD.copy(), dq, np.zeros(N_JOINTS))
    far = _monitor(np.array([3.0, 3.0, 3.0]))
    assert far.check(sp, sp).ok
    tips = np.array([KIN.tip(q) for q in far._qs])
    return sp, far, int(np.argmax(np.linalg.norm(np.diff(tips, axis=0), axis=1)))


def test_a_stop_that_sweeps_through_a_conductor_between_its_samples_is_refused():
    # The wrist swings the tool at full speed; its stop sweeps the tip ~0.9 m. A conductor placed on
    # the tip's path halfway between two stop samples is clear of every sample (the tool may touch
    # its target, and these are 7 cm away), yet the stop passes through it: the tool would strike
    # its conductor at speed (the 10,000-episode verification found this). The check between
    # samples refuses it; with the conductor off the path the same stop passes.
    sp, far, k = _fast_swing()
    samples = far._qs.copy()
    gap = np.linalg.norm(KIN.tip(samples[k + 1]) - KIN.tip(samples[k]))
    assert gap > 0.12  # far apart: the regime in which sampling alone misses a thin conductor
    on_path = _monitor(KIN.tip(0.5 * (samples[k] + samples[k + 1])))
    active = np.flatnonzero(on_path.rows.active)
    sample_slack = min(float(np.min(on_path.rows.evaluate(q)[0][active] - on_path.rows.d_min[active])) for q in samples)
    assert sample_slack > 0.0  # every sample passes on its own
    res = on_path.check(sp, sp)
    assert not res.ok and "along its stop" in res.reason
    assert res.min_slack_m < 0.0
    # The refusal says where: the tool against the conductor, partway into the stop (not at its
    # start, which is 7 cm clear).
    why = on_path.explain_refusal(res)
    where = re.search(r"\(tool / (.+?) ([-+]\d+) mm at ([\d.]+) s of a ([\d.]+) s stop\)", why)
    assert where is not None, why
    assert 0.0 < float(where.group(3)) < float(where.group(4))
    # A slow swing of the tool onto the same conductor is no strike: the wrist at 0.3 rad/s stops
    # within a few centimetres, and the check lets it through where it does not reach the conductor.
    slow = Setpoint(HOME_Q_RAD.copy(), sp.dq_rad_s * 0.05, np.zeros(N_JOINTS))
    assert on_path.check(slow, slow).ok


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=N_JOINTS, max_size=N_JOINTS),
    st.lists(st.floats(-1.0, 1.0), min_size=N_JOINTS, max_size=N_JOINTS),
)
def test_no_joint_in_a_stop_is_faster_than_the_bound_the_check_assumes(v, a):
    # The between-samples bound takes |v0| + a0^2 / (2 j) as each joint's top speed in the stop
    # (Ruckig's jerk-limited stop, as the monitor computes it); a joint at rest stays at rest.
    import ruckig

    from hotstick.core.robot import DDDQ_MAX_RAD_S3, DDQ_MAX_RAD_S2, DQ_MAX_RAD_S

    v0, a0 = np.asarray(v) * DQ_MAX_RAD_S, np.asarray(a) * DDQ_MAX_RAD_S2
    otg, inp, traj = ruckig.Ruckig(N_JOINTS), ruckig.InputParameter(N_JOINTS), ruckig.Trajectory(N_JOINTS)
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.synchronization = ruckig.Synchronization.No
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0] * 6, v0.tolist(), a0.tolist()
    inp.target_velocity, inp.target_acceleration = [0.0] * N_JOINTS, [0.0] * N_JOINTS
    inp.max_velocity, inp.max_acceleration = list(DQ_MAX_RAD_S * 1.01), list(DDQ_MAX_RAD_S2)
    inp.max_jerk = list(DDDQ_MAX_RAD_S3)
    assert otg.calculate(inp, traj) in (ruckig.Result.Working, ruckig.Result.Finished)
    top = np.abs(v0) + a0 * a0 / (2 * DDDQ_MAX_RAD_S3 * (1 - 1e-3))
    for t in np.linspace(0.0, traj.duration, 400):
        assert np.all(np.abs(traj.at_time(t)[1]) <= top + 1e-9)


def test_an_interval_whose_bound_fails_is_sampled_finer_and_passes_when_the_path_is_clear():
    # The same fast swing, the conductor 8 cm to the side of the tip's path: the bound over a whole
    # interval (the tool's full reach times the wrist's travel) cannot show it clear, the finer
    # samples do, and the stop passes. (Without the refinement the shipped liveline policy's final
    # approaches to its conductor were refused 505 times in three episodes, each falsely.)
    from hotstick.core.robot import DDQ_MAX_RAD_S2

    sp, far, k = _fast_swing()
    samples, speeds, duration = far._qs.copy(), far._vs.copy(), far._traj.duration
    mid = KIN.tip(0.5 * (samples[k] + samples[k + 1]))
    side = np.cross(KIN.tip(samples[k + 1]) - KIN.tip(samples[k]), [0.0, 0.0, 1.0])
    beside = _monitor(mid + 0.08 * side / np.linalg.norm(side))
    rows, active = beside.rows, np.flatnonzero(beside.rows.active)
    slack = np.array([rows.evaluate(q)[0][active] - rows.d_min[active] for q in samples])
    travel = joint_travel_bound(speeds[:-1], speeds[1:], duration / 6, DDQ_MAX_RAD_S2)
    reach = rows.row_capsules[active] @ capsule_reach_m(KIN.capsules)
    coarse = 0.5 * (slack[:-1] + slack[1:] - travel @ reach.T)[:, rows.is_hazard_row[active]]
    assert coarse.min() < 0.0  # the interval-wide bound alone would refuse
    res = beside.check(sp, sp)
    path = [
        float(np.min(rows.evaluate(beside._traj.at_time(t)[0])[0][active] - rows.d_min[active]))
        for t in np.linspace(0.0, beside._traj.duration, 400)
    ]
    assert min(path) > 0.0  # the path is in fact clear
    assert res.ok and 0.0 <= res.min_slack_m <= min(path) + 1e-9


def _post_beside_the_wrist(gap_m: float) -> tuple[Monitor, np.ndarray]:
    """A vertical post `gap_m` from the arm at the ready pose (the monitor's contact threshold is
    30 mm), and the unit joint direction that moves the arm away from it fastest."""
    seg = KIN.segments(HOME_Q_RAD)
    wrist = 0.5 * (seg[-2, 0] + seg[-2, 1])
    none = np.zeros((0, 2, 3))

    def monitor(offset: float) -> Monitor:
        post = wrist + np.array([offset, 0.0, 0.0])
        axis = np.array([[post - [0, 0, 0.5], post + [0, 0, 0.5]]])
        scene = SceneGeometry((), none, np.zeros(0), ("post",), axis, np.array([0.05]), 0.3)
        return Monitor(
            KIN, scene, position_uncertainty_m=0.0, target_conductor=-1, cycle_s=0.002, tracking_error_m=0.03
        )

    def gap(mon: Monitor, q: np.ndarray) -> float:
        active = np.flatnonzero(mon.rows.active & mon.rows.is_hazard_row)
        return float(np.min(mon.rows.evaluate(q)[0][active]))

    lo, hi = 0.0, 1.0  # bisect the post's offset for the wanted gap
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gap(monitor(mid), HOME_Q_RAD) < gap_m else (lo, mid)
    mon = monitor(hi)
    grad = np.array([gap(mon, HOME_Q_RAD + 1e-4 * e) - gap(mon, HOME_Q_RAD) for e in np.eye(N_JOINTS)])
    return mon, grad / np.linalg.norm(grad)


def _at_rest(q: np.ndarray) -> Setpoint:
    return Setpoint(np.asarray(q, float), np.zeros(N_JOINTS), np.zeros(N_JOINTS))


def test_a_start_inside_the_threshold_may_move_away_and_never_closer():
    # A ready start 20 mm from a post, inside the monitor's 30 mm: without rearming every setpoint is
    # refused, moving away included (the paper policy's stops at its first cycle). From the start the
    # row may not come closer than it is; moving away raises it back to the full threshold.
    mon, away = _post_beside_the_wrist(0.020)
    start = _at_rest(HOME_Q_RAD)
    assert not mon.check(start, start).ok
    mon.rearm(HOME_Q_RAD)
    assert mon.check(start, start).ok
    closer = _at_rest(HOME_Q_RAD - 0.01 * away)
    assert not mon.check(closer, start).ok
    step = _at_rest(HOME_Q_RAD + 0.01 * away)
    assert mon.check(step, start).ok
    far = _at_rest(HOME_Q_RAD + 0.2 * away)
    assert mon.check(far, step).ok  # clear of the threshold again: the row's own threshold is back
    back = _at_rest(HOME_Q_RAD + 0.012 * away)
    rows = np.flatnonzero(mon.rows.active & mon.rows.is_hazard_row)
    assert 0.020 < np.min(mon.rows.evaluate(back.q_rad)[0][rows]) < 0.030  # farther than the start, inside 30 mm
    assert not mon.check(back, far).ok
