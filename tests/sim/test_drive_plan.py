import mujoco
import numpy as np
import pytest

from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS
from hotstick.sim.drive_plan import DrivePlan
from hotstick.sim.episodes import ListedEpisodes, default_scenario
from hotstick.sim.mjcf import build_mjcf
from hotstick.sim.task import CommandedPhysics, TaskConfig, make_env

SC = default_scenario("liveline")
SUBSTEPS = 25


def _physics() -> CommandedPhysics:
    physics = CommandedPhysics.from_xml_string(build_mjcf(SC))
    physics.data.qpos[:N_JOINTS] = SC.episodes[0].q0_rad
    physics.forward()
    return physics


def _python_steps(physics: CommandedPhysics, plan: DrivePlan, n: int) -> None:
    """The Python reference: the hook, then dm_control's unrolled step, one physics step at a time."""
    for _ in range(n):
        plan(physics)
        mujoco.mj_step2(physics.model.ptr, physics.data.ptr)
        mujoco.mj_step1(physics.model.ptr, physics.data.ptr)


@pytest.fixture
def kernel_plan():
    physics = _physics()
    tip = physics.model.name2id("tip", "site")
    plan = DrivePlan(tip, 0.02)
    if not plan.uses_kernel:
        pytest.fail("no C compiler: the compiled drive loop cannot be tested here")
    return physics, plan, DrivePlan(tip, 0.02, use_kernel=False)


def test_the_compiled_loop_gives_the_python_loops_bits(kernel_plan):
    fast_physics, fast, slow = kernel_plan
    slow_physics = _physics()
    rng = np.random.default_rng(0)
    q = np.array(SC.episodes[0].q0_rad, float)
    for step in range(40):
        # Setpoints that the position loop cannot follow within its clip now and then (large jumps),
        # plans shorter than the control step (the last setpoint is held), and ordinary ramps.
        n_plan = SUBSTEPS if step % 5 else 7
        dq = rng.uniform(-1, 1, (n_plan, N_JOINTS)) * DQ_MAX_RAD_S * (3.0 if step % 7 == 0 else 0.5)
        qs = q + np.cumsum(dq * 0.002, axis=0)
        target = fast_physics.data.site_xpos[fast.tip_site] + rng.normal(0, 0.01, 3)
        for plan in (fast, slow):
            plan.start(qs, dq, target)
        fast_physics.before_substep = fast
        fast_physics.step(SUBSTEPS)
        fast_physics.before_substep = None
        _python_steps(slow_physics, slow, SUBSTEPS)
        assert np.array_equal(fast_physics.data.qpos, slow_physics.data.qpos), f"control step {step}"
        assert np.array_equal(fast_physics.data.qvel, slow_physics.data.qvel)
        assert np.array_equal(fast_physics.data.ctrl, slow_physics.data.ctrl)
        assert fast.reached == slow.reached and fast.next_step == slow.next_step == SUBSTEPS
        q = qs[-1]
    assert np.abs(fast_physics.data.ctrl).max() > 0  # the arm was driven, not left at rest


def test_the_tip_is_seen_within_the_tolerance_between_control_steps(kernel_plan):
    physics, plan, _ = kernel_plan
    q0 = np.array(SC.episodes[0].q0_rad, float)
    dq = np.zeros((SUBSTEPS, N_JOINTS))
    dq[:, 0] = 1.0  # the base turns at 1 rad/s: the tip sweeps ~1 m/s through the watched point
    qs = q0 + np.cumsum(dq * 0.002, axis=0)
    probe = _physics()
    plan.start(qs, dq, np.zeros(3))
    probe.before_substep = DrivePlan(plan.tip_site, 0.02, use_kernel=False)
    probe.before_substep.start(qs, dq, np.zeros(3))
    _python_steps(probe, probe.before_substep, 12)
    midway = probe.data.site_xpos[plan.tip_site].copy()  # where the tip is 12 physics steps in
    plan.start(qs, dq, midway)
    physics.before_substep = plan
    physics.step(SUBSTEPS)
    tip_after = physics.data.site_xpos[plan.tip_site]
    assert np.linalg.norm(tip_after - midway) > 0.02  # it has moved on by the control step's end
    assert plan.reached
    plan.start(qs, dq, midway + np.array([0.0, 0.0, 0.5]))  # a point the tip never comes near
    physics.step(SUBSTEPS)
    assert not plan.reached


def test_the_task_steps_alike_with_the_compiled_and_the_python_loop(monkeypatch, kernel_plan):
    def run() -> tuple[list[np.ndarray], list[int]]:
        env = make_env(ListedEpisodes(SC), TaskConfig(time_limit_s=3.0), seed=3)
        rng = np.random.default_rng(1)
        ts, qs, outcomes = env.reset(), [], []
        for _ in range(260):
            if ts.last():
                outcomes.append(int(env.task.outcome))
                ts = env.reset()
            ts = env.step(rng.uniform(-1, 1, N_JOINTS))
            qs.append(env.physics.data.qpos.copy())
        return qs, outcomes

    fast_q, fast_outcomes = run()
    original_init = DrivePlan.__init__
    monkeypatch.setattr(
        DrivePlan, "__init__", lambda self, *a, **kw: original_init(self, *a, **{**kw, "use_kernel": False})
    )
    slow_q, slow_outcomes = run()
    assert len(fast_outcomes) >= 2  # more than one episode, so resets are covered
    assert fast_outcomes == slow_outcomes
    assert all(np.array_equal(a, b) for a, b in zip(fast_q, slow_q, strict=True))
