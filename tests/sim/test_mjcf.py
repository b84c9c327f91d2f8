import mujoco
import numpy as np
import pytest

from hotstick.core.robot import DQ_MAX_RAD_S, TAU_MAX_NM
from hotstick.core.scenario import load_scenario
from hotstick.sim.episodes import shipped_scenarios
from hotstick.sim.mjcf import build_mjcf


@pytest.mark.parametrize("path", shipped_scenarios(), ids=lambda p: p.stem)
def test_every_shipped_scenario_runs_10_s_of_random_control_without_warnings(path):
    sc = load_scenario(path)
    model = mujoco.MjModel.from_xml_string(build_mjcf(sc))
    data = mujoco.MjData(model)
    data.qpos[:6] = sc.episodes[0].q0_rad
    rng = np.random.default_rng(0)
    steps = int(10.0 / model.opt.timestep)
    for k in range(steps):
        if k % 25 == 0:
            data.ctrl[:] = rng.uniform(-1, 1, 6) * DQ_MAX_RAD_S
        mujoco.mj_step(model, data)
    assert all(w.number == 0 for w in data.warning), [(i, w.number) for i, w in enumerate(data.warning) if w.number]
    assert np.all(np.isfinite(data.qpos))
    # Drives never exceed their torque limit (gravity compensation included).
    assert np.all(np.abs(data.actuator_force) <= TAU_MAX_NM + 1e-6)


def test_velocity_servo_tracks_a_step_like_a_drive():
    sc = load_scenario(shipped_scenarios()[0])
    model = mujoco.MjModel.from_xml_string(build_mjcf(sc))
    data = mujoco.MjData(model)
    data.qpos[:6] = sc.episodes[0].q0_rad
    cmd = 0.3 * DQ_MAX_RAD_S
    data.ctrl[:] = cmd
    for _ in range(int(0.15 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    # Within 150 ms every joint runs at the commanded speed to 10 %, gravity notwithstanding.
    np.testing.assert_allclose(data.qvel[:6], cmd, rtol=0.1)
