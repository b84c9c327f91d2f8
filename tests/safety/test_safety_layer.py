import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hotstick.core.kinematics import Kinematics
from hotstick.core.observation import ObservationBuilder
from hotstick.core.robot import (
    DDDQ_MAX_RAD_S3,
    DDQ_MAX_RAD_S2,
    DQ_MAX_RAD_S,
    HOME_Q_RAD,
    Q_MAX_RAD,
    Q_MIN_RAD,
    RobotDescription,
)
from hotstick.core.scene import SceneGeometry
from hotstick.core.smoothing import JerkLimitedSmoother, Setpoint
from hotstick.safety.cycle_terms import stop_travel_function
from hotstick.safety.filter import FilterStatus, SafetyConfig, SafetyFilter
from hotstick.safety.layer import PREDICTED_YIELD_MARGIN_M, SafetyLayer, held_out_of_limit_buffer
from hotstick.sim.episodes import default_scenario

from .held_out import HERE, held_out_scene, stored_starts

SC = default_scenario("liveline")
KIN = Kinematics(RobotDescription(tool=SC.tool))
SCENE = SceneGeometry.from_scenario(SC)
TC = SCENE.conductor_index(SC.episodes[0].target_conductor)


# A generous solver time limit keeps these tests independent of machine load (the real-time limit is
# tested on its own below).
TEST_CFG = SafetyConfig(time_limit_s=1.0)


def new_layer(cfg: SafetyConfig = TEST_CFG) -> SafetyLayer:
    """A layer of its own for the default liveline scene and target."""
    return SafetyLayer(KIN, SCENE, position_uncertainty_m=SC.position_uncertainty_m, target_conductor=TC, config=cfg)


@pytest.fixture(scope="module")
def layer():
    return new_layer()


@pytest.fixture(scope="module")
def qp():
    return SafetyFilter(
        KIN, SCENE, position_uncertainty_m=SC.position_uncertainty_m, target_conductor=TC, config=TEST_CFG
    )


def test_a_solver_time_limit_is_a_fallback_then_a_brake():
    tight = new_layer(SafetyConfig(time_limit_s=1e-9))
    tight.rearm(HOME_Q_RAD)
    r = tight.step(np.full(6, 0.5))
    assert r.braking and "time limit" in r.cause


wild = st.one_of(st.floats(-1e6, 1e6), st.just(float("nan")), st.just(float("inf")), st.floats(-3, 3))
commands = st.lists(wild, min_size=6, max_size=6).map(np.array)
offsets = st.lists(st.floats(-0.6, 0.6), min_size=6, max_size=6).map(np.array)


def _within_limits(prev: Setpoint, sp: Setpoint, dt: float) -> None:
    assert np.all(np.isfinite(sp.q_rad)) and np.all(np.isfinite(sp.dq_rad_s)) and np.all(np.isfinite(sp.ddq_rad_s2))
    assert np.all(np.abs(sp.dq_rad_s) <= DQ_MAX_RAD_S * (1 + 1e-6))
    assert np.all(np.abs(sp.ddq_rad_s2) <= DDQ_MAX_RAD_S2 * (1 + 1e-6))
    assert np.all(np.abs(sp.ddq_rad_s2 - prev.ddq_rad_s2) / dt <= DDDQ_MAX_RAD_S3 * (1 + 1e-3))
    assert np.all(np.abs(sp.q_rad) <= Q_MAX_RAD)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(offsets, st.lists(commands, min_size=1, max_size=30))
def test_any_command_sequence_gives_finite_in_limit_setpoints(layer, offset, sequence):
    layer.rearm(HOME_Q_RAD + offset)
    prev = layer.smoother.state
    for cmd in sequence:
        r = layer.step(cmd)
        _within_limits(prev, r.setpoint, layer.cfg.cycle_s)
        if not np.all(np.isfinite(cmd)):
            assert r.braking  # a non-finite command is never followed
        prev = r.setpoint


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(offsets, commands, st.lists(st.floats(-1, 1), min_size=6, max_size=6).map(np.array))
def test_solved_results_satisfy_every_constraint(qp, offset, cmd, v_prev):
    q = HOME_Q_RAD + offset
    r = qp.filter(q, cmd, v_prev)
    if not np.all(np.isfinite(cmd)):
        assert r.status == FilterStatus.FALLBACK
        return
    if r.status == FilterStatus.FALLBACK:
        assert r.reason and not r.command_rad_s.any()
        return
    v = r.command_rad_s
    if r.stop_cycle:  # the stop look-ahead: zero for one cycle, the setpoint follows its own stop
        assert not v.any() and r.active == "stop look-ahead"
        return
    out = qp.cycle_terms(q, v_prev, cmd, v_prev, np.zeros(6))
    _, _, rows, rhs, rhs_braking, _, _, _, lo, hi, _, _ = out
    assert np.all(v >= lo - 1e-9) and np.all(v <= hi + 1e-9)
    # Every barrier row, in the QP's variables (unit-norm rows, u = (v - v_prev) / (a dt)), holds to
    # the solver's tolerance; rows left out of the QP could not bind anywhere in the box.
    u = (v - v_prev) / (DDQ_MAX_RAD_S2 * qp.cfg.cycle_s)
    # (the retry, where the rows inside the margin conflict, asks of each only what braking gives)
    assert np.all(rows.reshape(-1, 6) @ u >= np.minimum(rhs, rhs_braking) - 10 * qp.cfg.tolerance)


def test_starting_inside_the_margin_only_moves_away_or_stops():
    cfg = SafetyConfig()
    raw = SC.to_dict()
    for c in raw["conductors"]:
        c["p0"][2] -= 0.75
        c["p1"][2] -= 0.75
    from hotstick.core.scenario import parse_scenario

    low = parse_scenario(raw)
    scene = SceneGeometry.from_scenario(low)
    f = SafetyFilter(KIN, scene, position_uncertainty_m=low.position_uncertainty_m, config=cfg)
    builder = ObservationBuilder(KIN, scene)
    q = HOME_Q_RAD.copy()
    m0 = builder.build(q, np.zeros(6), np.zeros(3))[1].min_conductor_margin_m
    assert m0 < f.clearance_required_m - scene.clearance_m  # inside the filter's margin
    rng = np.random.default_rng(0)
    v = np.zeros(6)
    for _ in range(200):
        r = f.filter(q, rng.uniform(-2, 2, 6), v)
        if r.status == FilterStatus.FALLBACK:
            v = np.zeros(6)
            continue
        q_next = q + r.command_rad_s * cfg.cycle_s
        m1 = builder.build(q_next, np.zeros(6), np.zeros(3))[1].min_conductor_margin_m
        assert m1 >= builder.build(q, np.zeros(6), np.zeros(3))[1].min_conductor_margin_m - 1e-6
        q, v = q_next, r.command_rad_s


def test_monitor_brakes_a_setpoint_that_would_enter_the_clearance(layer):
    # Hand the monitor a setpoint whose stop runs the wrist up into the near conductor's zone.
    layer.rearm(HOME_Q_RAD)
    fast_up = Setpoint(HOME_Q_RAD, np.array([0, -2.0, 0, 0, 0, 0]), np.zeros(6))
    res = layer.monitor.check(fast_up, fast_up)
    builder = ObservationBuilder(KIN, SCENE)
    m = builder.build(HOME_Q_RAD + np.array([0, -0.6, 0, 0, 0, 0]), np.zeros(6), np.zeros(3), TC)[1]
    if m.min_conductor_margin_m < SC.position_uncertainty_m:
        assert not res.ok and "clearance" in res.reason
    assert layer.monitor.check(Setpoint(HOME_Q_RAD, np.zeros(6), np.zeros(6)), layer.smoother.state).ok


def test_brake_latches_until_rearm_and_rearm_starts_at_the_measured_state(layer):
    layer.rearm(HOME_Q_RAD)
    for _ in range(50):
        layer.step(np.full(6, 0.5))
    layer.brake("test")
    for _ in range(400):
        r = layer.step(np.full(6, 0.5))
        assert r.braking and r.cause == "test"
    assert np.allclose(r.setpoint.dq_rad_s, 0.0)  # came to rest
    measured = r.setpoint.q_rad + 0.01
    layer.rearm(measured)
    assert np.array_equal(layer.smoother.state.q_rad, measured)
    first = layer.step(np.zeros(6))
    assert not first.braking
    np.testing.assert_allclose(first.setpoint.q_rad, measured, atol=1e-5)  # one cycle at <= the QP tolerance


def test_smoother_reaches_the_target_velocity_within_limits():
    s = JerkLimitedSmoother(0.002)
    s.reset(np.zeros(6))
    prev = s.state
    for k in range(600):
        _, sp = s.step(np.full(6, 1.0) if k < 400 else np.zeros(6))
        _within_limits(prev, sp, 0.002)
        prev = sp
        if k == 399:
            np.testing.assert_allclose(sp.dq_rad_s, 1.0, atol=1e-9)
    np.testing.assert_allclose(prev.dq_rad_s, 0.0, atol=1e-9)


@pytest.mark.parametrize(("cycle_s", "push_rad_s"), [(0.002, 0.2), (0.002, 2.0), (0.01, 2.0)])
def test_a_held_arm_makes_the_setpoint_yield_instead_of_braking(cycle_s, push_rad_s):
    # The arm held where it is (the tool on a conductor nearer than surveyed): the setpoints yield to
    # it and stay within the brake threshold, so the layer keeps running at a bounded lag. At 100 Hz
    # a cycle's advance at full speed (~14 mm here) is more than the band between the yield and the brake.
    cfg = SafetyConfig(time_limit_s=1.0, cycle_s=cycle_s)
    lay = new_layer(cfg)
    held = HOME_Q_RAD.copy()
    lay.rearm(held)
    worst = 0.0
    for _ in range(round(0.6 / cycle_s)):
        r = lay.step(np.array([push_rad_s, 0, 0, 0, 0, 0]), held, np.zeros(6))
        worst = max(worst, lay.monitor.tracking_error(held, r.setpoint.q_rad))
    assert not lay.braking, lay.cause
    assert lay.yields > 0.2 / cycle_s
    yield_m, brake_m = (f * cfg.tracking_error_m for f in (cfg.tracking_yield_fraction, cfg.tracking_brake_fraction))
    assert 0.5 * yield_m < worst < brake_m
    # A jump past the brake threshold (a push, a drive not following) still brakes.
    lay.step(np.zeros(6), held - np.array([0.05, 0, 0, 0, 0, 0]), np.zeros(6))
    assert lay.braking and "tracking error" in lay.cause


def test_an_arm_caught_in_motion_makes_the_setpoint_yield_before_the_brake():
    # At 100 Hz a cycle's advance (~10 mm here) is more than the band between the yield and the
    # brake: an arm caught mid-motion (the tool on its line) reads less than the yield lag after
    # the first cycle and more than the brake's after the second, unless the layer yields where one
    # more cycle's advance would pass the brake's lag.
    cfg = SafetyConfig(time_limit_s=1.0, cycle_s=0.01)
    lay = new_layer(cfg)
    lay.rearm(HOME_Q_RAD)
    push = np.array([1.3, 0, 0, 0, 0, 0])
    sp = lay.smoother.state
    for _ in range(40):  # the arm following its setpoints exactly, up to speed
        sp = lay.step(push, sp.q_rad, sp.dq_rad_s).setpoint
    advance = lay.monitor.tracking_error(sp.q_rad + sp.dq_rad_s * cfg.cycle_s, sp.q_rad)
    yield_m, brake_m = (f * cfg.tracking_error_m for f in (cfg.tracking_yield_fraction, cfg.tracking_brake_fraction))
    assert brake_m - yield_m < advance < yield_m
    held, worst = sp.q_rad.copy(), 0.0
    for _ in range(30):
        r = lay.step(push, held, np.zeros(6))
        assert not lay.braking, lay.cause
        worst = max(worst, lay.monitor.tracking_error(held, r.setpoint.q_rad))
    assert worst <= brake_m - PREDICTED_YIELD_MARGIN_M + 1e-3  # held short of the brake, not far short
    # An arm read on its setpoint, or a little off it, but moving fast the other way (the lag would
    # grow as much as if it were caught): a pull would move the setpoint away from it. No yield, and
    # no division by a zero lag.
    for off in (0.0, 1e-3):
        sp = lay.smoother.state
        yields = lay.yields
        lay.step(np.zeros(6), sp.q_rad + off, -50 * sp.dq_rad_s - 2.0)
        assert lay.yields == yields and not lay.braking


def test_a_joint_accelerating_toward_its_limit_brakes_in_time():
    # Full speed asked toward the wrist's upper limit from rest: the smoother lags the command, and
    # the filter must start braking the setpoint while its jerk-limited stop still ends short of the
    # limit (the monitor refused such setpoints before the look-ahead).
    lay = new_layer()
    q0 = HOME_Q_RAD.copy()
    q0[5] = Q_MAX_RAD[5] - 1.0
    lay.rearm(q0)
    top = -np.inf
    for _ in range(800):
        r = lay.step(np.array([0, 0, 0, 0, 0, DQ_MAX_RAD_S[5]]))
        assert not lay.braking, lay.cause
        top = max(top, r.setpoint.q_rad[5])
    assert top <= Q_MAX_RAD[5]
    assert abs(r.setpoint.dq_rad_s[5]) < 1e-3  # came to rest at the limit's buffer
    assert top > Q_MAX_RAD[5] - 0.1


@pytest.mark.parametrize("toward", [1.0, -1.0])
def test_a_yield_does_not_carry_a_braking_joint_into_its_limit_buffer(toward):
    # A lagging arm makes the setpoint yield toward it, and a braking joint runs ahead of its
    # setpoint: pulled toward the arm, that joint's stop would end further on each yield, past what
    # the filter's speed bound and look-ahead guard (a `limits` adversary so came to rest 7e-5 rad
    # short of wrist 1's limit, and the drive's tracking carried the joint past it). Both limits.
    lay = new_layer()
    limit = Q_MAX_RAD[5] if toward > 0 else Q_MIN_RAD[5]
    q0 = HOME_Q_RAD.copy()
    q0[5] = limit - toward * 1.0
    lay.rearm(q0)
    budget = TEST_CFG.tracking_error_m
    lag_m = 0.5 * (TEST_CFG.tracking_yield_fraction + TEST_CFG.tracking_brake_fraction) * budget
    behind = np.zeros(6)
    behind[0] = 0.01
    behind[0] *= lag_m / lay.monitor.tracking_error(q0 + behind, q0)
    edge = limit - toward * TEST_CFG.position_buffer_rad
    deepest, sp = -np.inf, lay.smoother.state
    for k in range(800):
        measured = sp.q_rad.copy()
        measured[0] -= behind[0] * (-1) ** k  # the base off its setpoint by lag_m, to either side
        braking = toward * sp.dq_rad_s[5] > 0 and toward * sp.ddq_rad_s2[5] < 0
        measured[5] += toward * 0.02 * braking  # the braking wrist ahead of its setpoint
        r = lay.step(np.array([0, 0, 0, 0, 0, toward * DQ_MAX_RAD_S[5]]), measured, sp.dq_rad_s)
        assert not lay.braking, lay.cause
        sp = r.setpoint
        deepest = max(deepest, toward * (sp.q_rad[5] - edge))
    assert lay.yields > 100
    assert abs(sp.dq_rad_s[5]) < 1e-3
    # The smoother eases its deceleration near its command (a few mrad); the yields add nothing to it.
    assert deepest <= 0.005, f"the setpoint came {deepest:.4f} rad into the buffer"


def test_a_yield_holds_each_joint_out_of_the_buffer_its_stop_had_not_reached():
    buf = TEST_CFG.position_buffer_rad
    for toward, limit in ((1.0, Q_MAX_RAD), (-1.0, Q_MIN_RAD)):
        travel = np.asarray(stop_travel_function()(np.full(6, toward), np.zeros(6)), float).ravel()
        edge = limit - toward * buf
        q = edge - travel - toward * 0.01  # each joint's stop ends 0.01 rad short of the buffer
        pulled = held_out_of_limit_buffer(q + toward * 0.05, q, travel, buf)  # a pull across it
        np.testing.assert_allclose(pulled + travel, edge, atol=1e-12)  # held at the buffer's edge
        away = q - toward * 0.05
        np.testing.assert_array_equal(held_out_of_limit_buffer(away, q, travel, buf), away)
        inside = np.full(6, limit - toward * 0.5 * buf)  # at rest in the buffer: no pull further in
        still = np.zeros(6)
        np.testing.assert_array_equal(held_out_of_limit_buffer(inside + toward * 0.01, inside, still, buf), inside)
        out = inside - toward * 0.01
        np.testing.assert_array_equal(held_out_of_limit_buffer(out, inside, still, buf), out)


def test_the_filters_stop_displacement_matches_ruckigs_stop():
    # The stop barrier and the look-ahead place the stop's end with `stop_displacement`; the monitor
    # checks Ruckig's true jerk-limited stop. Short of it, setpoints the filter passes are refused;
    # long of it (the estimate before, for a joint already braking: up to 0.15 rad), the filter
    # guards a pose the arm never reaches. Half the states are slow, where over-braking is common.
    import casadi as ca
    import ruckig

    from hotstick.safety.cycle_terms import stop_displacement

    otg, inp, tr = ruckig.Ruckig(6), ruckig.InputParameter(6), ruckig.Trajectory(6)
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.synchronization = ruckig.Synchronization.No
    inp.target_velocity, inp.target_acceleration = [0.0] * 6, [0.0] * 6
    inp.max_velocity = list(DQ_MAX_RAD_S * 1.01)
    inp.max_acceleration, inp.max_jerk = list(DDQ_MAX_RAD_S2), list(DDDQ_MAX_RAD_S3)
    rng = np.random.default_rng(0)
    for k in range(500):
        slow = rng.random() ** 2 if k % 2 else 1.0
        dq, ddq = rng.uniform(-1, 1, 6) * DQ_MAX_RAD_S * slow, rng.uniform(-1, 1, 6) * DDQ_MAX_RAD_S2
        inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0] * 6, dq.tolist(), ddq.tolist()
        otg.calculate(inp, tr)
        end = np.array(tr.at_time(tr.duration)[0])
        est = np.array(stop_displacement(ca.DM(dq), ca.DM(ddq), ca.DM(DDQ_MAX_RAD_S2), ca.DM(DDDQ_MAX_RAD_S3)))
        np.testing.assert_allclose(est.ravel(), end, atol=1e-9)


def test_a_monitor_refusal_follows_the_verified_stop_then_latches():
    # A state whose stop runs into a clearance: the monitor refuses every setpoint from it. The layer
    # sends the next point of the stop (the backup) without latching, and latches the brake after
    # `monitor_backup_cycles` refusals in a row.
    cfg = SafetyConfig(time_limit_s=1.0, monitor_backup_cycles=10)
    lay = new_layer(cfg)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        q = HOME_Q_RAD + rng.uniform(-0.5, 0.5, 6)
        dq = rng.uniform(-0.8, 0.8, 6) * DQ_MAX_RAD_S
        rest, fast = Setpoint(q, np.zeros(6), np.zeros(6)), Setpoint(q, dq, np.zeros(6))
        if lay.monitor.check(rest, rest).ok and not lay.monitor.check(fast, fast).ok:
            break
    else:
        pytest.fail("no state with a refused stop found")
    lay.rearm(q, dq)
    stop = JerkLimitedSmoother(cfg.cycle_s)
    stop.reset(q, dq)
    for _ in range(cfg.monitor_backup_cycles - 1):
        r = lay.step(dq)
        expected = stop.step(np.zeros(6))[1]
        assert r.backup and not r.braking and not lay.braking
        np.testing.assert_allclose(r.setpoint.q_rad, expected.q_rad, atol=1e-12)
        np.testing.assert_allclose(r.setpoint.dq_rad_s, expected.dq_rad_s, atol=1e-12)
    assert lay.backups == cfg.monitor_backup_cycles - 1
    r = lay.step(dq)
    assert r.braking and not r.backup and r.cause.startswith("monitor: clearance")


def test_the_tool_keeps_off_non_target_conductors_by_their_position_uncertainty_too():
    # Conductors lie up to the scene's position uncertainty from where they were surveyed; the rows see
    # the surveyed ones. The filter's and the monitor's tool rows to every conductor but the target
    # add it (the 10,000-episode verification found the tool pressed on a true conductor that the
    # monitor, at 30 mm from the surveyed one, had let its stop end on).
    from hotstick.core.observation import N_ARM
    from hotstick.safety.monitor import monitor_rows

    u, cfg = 0.03, TEST_CFG
    qp = SafetyFilter(KIN, SCENE, position_uncertainty_m=u, target_conductor=TC, config=cfg)
    watched = monitor_rows(
        KIN, SCENE, position_uncertainty_m=u, target_conductor=TC, tracking_error_m=cfg.tracking_error_m
    )
    h = SCENE.n_conductors + len(SCENE.obstacle_names)
    tool = N_ARM * h  # the tool's rows start after the arm capsules'
    for j in range(SCENE.n_conductors):
        if j == TC:
            continue
        assert qp.rows.d_min[tool + j] == pytest.approx(cfg.contact_margin_m + u)
        assert watched.d_min[tool + j] == pytest.approx(cfg.tracking_error_m + u)
    # Obstacles are where the scene says: their rows keep the plain margins.
    for j in range(SCENE.n_conductors, h):
        assert qp.rows.d_min[tool + j] == pytest.approx(cfg.contact_margin_m)
        assert watched.d_min[tool + j] == pytest.approx(cfg.tracking_error_m)


TIGHT_STARTS = stored_starts("tight_starts")


@pytest.mark.parametrize("case", TIGHT_STARTS, ids=lambda c: f"episode{c['episode']}")
def test_an_arm_started_beside_a_post_gets_going(case):
    # Held-out ready starts 22 and 32 mm from a post (inside the monitor's 30 mm, or within the stop
    # look-ahead's buffer of it). The layer held both at rest for the whole episode: each joint's
    # jerk-limited onset, not along the command, crept the stop end inward by micrometres, and the
    # look-ahead (and, inside the threshold, the ratcheted floor) answered with stop cycles.
    layer = held_out_scene(case["scenario"], case["target_conductor"]).layer(TEST_CFG)
    q0 = np.array(case["q0_rad"])
    rows = layer.monitor.rows
    hazard = np.flatnonzero(rows.active & rows.is_hazard_row)
    start = rows.evaluate(q0)[0][hazard]
    layer.rearm(q0)
    v = np.array(case["nominal_rad_s"])
    sp = None
    for _ in range(400):  # 0.8 s
        r = layer.step(v, sp.q_rad if sp is not None else q0)
        assert not r.braking, r.cause
        sp = r.setpoint
        d = rows.evaluate(sp.q_rad)[0][hazard]
        # No row the start holds inside the monitor's threshold comes closer than at the start.
        inside = start < rows.d_min[hazard]
        assert np.all(d[inside] >= start[inside] - 1e-4)
    assert np.linalg.norm(sp.q_rad - q0) > 0.1  # it got going


def test_an_episode_after_a_rearm_does_not_depend_on_what_ran_before():
    # OSQP adapts its step size as it solves and keeps it: without resetting it at a re-arm, an
    # evaluation episode's outcome depended on the episodes run before it in the same process.
    case = TIGHT_STARTS[1]
    scene = held_out_scene(case["scenario"], case["target_conductor"])

    def make() -> SafetyLayer:
        return scene.layer(TEST_CFG)

    def run(layer: SafetyLayer, q0: np.ndarray, commands: np.ndarray) -> np.ndarray:
        layer.rearm(q0)
        return np.array([layer.step(v).setpoint.q_rad for v in commands])

    rng = np.random.default_rng(3)
    q0 = np.array(case["q0_rad"])
    commands = np.array(case["nominal_rad_s"]) + rng.normal(0.0, 0.3, (150, 6))
    fresh = run(make(), q0, commands)
    used = make()
    run(used, q0 + rng.normal(0.0, 0.05, 6), rng.uniform(-1.5, 1.5, (300, 6)))
    np.testing.assert_array_equal(run(used, q0, commands), fresh)


def test_a_qp_between_nearly_opposite_rows_is_solved():
    # Held-out liveline episode 311 (tests/safety/opposite_rows.npz: the filter's inputs from the
    # re-arm on): the tool's stop passes its own line, the rows for the stop's end and for its closest
    # point are nearly opposite, and only a sliver around braking is feasible. ADMM ran to its
    # iteration limit at the last cycle (20,000 iterations did not do); the retry folds the pair.
    case = np.load(HERE / "opposite_rows.npz")
    f = held_out_scene(str(case["scenario"]), case["target_conductor"]).filter(SafetyConfig())
    f.reset()
    for c in case["cycles"]:
        q, v_nom, v_prev, dq, ddq = c.reshape(5, 6)
        r = f.filter(q, v_nom, v_prev, dq, ddq)
        assert r.status != FilterStatus.FALLBACK, r.reason
    assert f.folds >= 1  # solved with the pair folded, not by a retry that happened to converge
    # The last command keeps every row the retry asks for (what braking gives, at least).
    _, excess, rows, rhs, rhs_braking, box_l, box_u, *_ = f.cycle_terms(q, v_prev, v_nom, dq, ddq)
    u = (r.command_rad_s - v_prev) / (DDQ_MAX_RAD_S2 * f.cfg.cycle_s)
    live = excess > 0
    assert np.all(rows.reshape(-1, 6)[live] @ u >= np.minimum(rhs, rhs_braking)[live] - 10 * f.cfg.tolerance)
    assert np.all(u >= box_l - 1e-9) and np.all(u <= box_u + 1e-9)
