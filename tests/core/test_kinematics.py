import mujoco
import numpy as np
import pytest

from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import HOME_Q_RAD, Q_MAX_RAD, Q_MIN_RAD, RobotDescription, ToolSpec
from hotstick.sim.episodes import default_scenario
from hotstick.sim.mjcf import build_mjcf


@pytest.mark.parametrize("name", ["liveline", "paper"])
def test_casadi_kinematics_matches_mujoco_on_1000_configurations(name):
    scenario = default_scenario(name)
    model = mujoco.MjModel.from_xml_string(build_mjcf(scenario))
    data = mujoco.MjData(model)
    kin = Kinematics(RobotDescription(tool=scenario.tool))
    tip_site = model.site("tip").id
    rng = np.random.default_rng(0)
    worst_pos = worst_rot = 0.0
    for _ in range(1000):
        q = rng.uniform(Q_MIN_RAD, Q_MAX_RAD)
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        frames = kin.frames(q)
        for i in range(1, 7):
            body = model.body(f"link{i}").id
            worst_pos = max(worst_pos, np.abs(data.xpos[body] - frames[i][:3, 3]).max())
            worst_rot = max(worst_rot, np.abs(data.xmat[body].reshape(3, 3) - frames[i][:3, :3]).max())
        worst_pos = max(worst_pos, np.abs(data.site_xpos[tip_site] - kin.tip(q)).max())
        # Every capsule end point equals MuJoCo's geom placement of that capsule.
        segs = kin.segments(q)
        for k, cap in enumerate(kin.capsules):
            if cap.radius_m == 0:
                continue
            g = model.geom(cap.name).id
            centre = data.geom_xpos[g]
            worst_pos = max(worst_pos, np.abs(segs[k].mean(axis=0) - centre).max())
    assert worst_pos < 1e-6
    assert worst_rot < 1e-9


def test_jacobians_match_finite_differences():
    kin = Kinematics(RobotDescription(tool=ToolSpec(0.9, 0.02)))
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 6)
        _, jac = kin.points_and_jacobians(q)
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = 1e-6
            fd = (kin.points(q + dq) - kin.points(q - dq)) / 2e-6
            np.testing.assert_allclose(jac[:, :, j], fd, atol=1e-6)


def test_tool_is_a_parameter_of_one_shared_graph():
    short = Kinematics(RobotDescription(tool=ToolSpec(0.5, 0.02)))
    long = Kinematics(RobotDescription(tool=ToolSpec(1.0, 0.02)))
    bare = Kinematics(RobotDescription())
    assert short._points_fn is long._points_fn is bare._points_fn
    flange = bare.tip(HOME_Q_RAD)
    z = bare.frames(HOME_Q_RAD)[6][:3, 2]
    np.testing.assert_allclose(short.tip(HOME_Q_RAD), flange + 0.5 * z, atol=1e-12)
    np.testing.assert_allclose(long.tip(HOME_Q_RAD), flange + 1.0 * z, atol=1e-12)


def test_home_pose_faces_forward_with_the_tool_up():
    kin = Kinematics(RobotDescription(tool=ToolSpec(0.8, 0.02)))
    f = kin.frames(HOME_Q_RAD)[6]
    assert f[0, 3] > 0.4  # flange in front of the base (+x)
    assert f[2, 2] > 0.99  # flange z (the tool) points up
