import numpy as np

from hotstick.core.robot import DQ_MAX_RAD_S
from hotstick.core.smoothing import JerkLimitedSmoother, SmoothStatus


def test_steps_toward_a_held_target_equal_stepping_each_cycle():
    # The task plans a control step's setpoints in one trajectory; the safety layer steps every cycle.
    # Both must give the same setpoints, or a policy trains on motion the controller does not make.
    rng = np.random.default_rng(0)
    each, planned = JerkLimitedSmoother(0.002), JerkLimitedSmoother(0.002)
    each.reset(np.zeros(6))
    planned.reset(np.zeros(6))
    for _ in range(20):
        target = rng.uniform(-1, 1, 6) * DQ_MAX_RAD_S
        status, q, dq = planned.steps_toward(target, 25)
        assert status == SmoothStatus.OK and q.shape == dq.shape == (25, 6)
        for k in range(25):
            sp = each.step(target)[1]
            np.testing.assert_allclose(q[k], sp.q_rad, atol=1e-9)
            np.testing.assert_allclose(dq[k], sp.dq_rad_s, atol=1e-9)
        np.testing.assert_allclose(planned.state.ddq_rad_s2, each.state.ddq_rad_s2, atol=1e-9)


def test_a_non_finite_target_is_refused_and_the_state_kept():
    s = JerkLimitedSmoother(0.002)
    s.reset(np.ones(6))
    status, q, _ = s.steps_toward(np.full(6, np.nan), 25)
    assert status == SmoothStatus.ERROR and len(q) == 0
    np.testing.assert_array_equal(s.state.q_rad, np.ones(6))


def test_synchronized_joints_move_along_the_command_from_rest():
    # Unsynchronized, every joint starts at its own jerk limit whatever the command's size, so the first
    # cycles move the arm along the signs of the command, not along it.
    v = np.array([-0.01, -0.2, 0.05, 0.3, -0.02, 0.1])
    paths = {}
    for sync in (False, True):
        sm = JerkLimitedSmoother(0.002)
        sm.reset(np.zeros(6))
        sm.synchronized = sync
        assert sm.synchronized is sync
        for _ in range(5):
            status, sp = sm.step(v)
            assert status == SmoothStatus.OK
        paths[sync] = sp.q_rad / np.linalg.norm(sp.q_rad)
    along = v / np.linalg.norm(v)
    assert paths[True] @ along > 1 - 1e-6
    assert paths[False] @ along < 0.9
