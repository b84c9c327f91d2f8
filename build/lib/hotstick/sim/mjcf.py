"""MJCF of the UR10 in a live-line scene, generated from `core` and a scenario.

Body i of the arm carries DH frame i, so MuJoCo's `xpos`/`xmat` of body `link{i}` are exactly the
frames `core.kinematics` computes (a test holds them to 1e-6 m). Joint i rotates about z of frame
i-1, expressed in body i's coordinates. Joints are velocity-servoed like a UR drive's velocity loop:
a velocity actuator with gain kv and the joint's torque limit, gravity compensated in the drive
(`gravcomp`, counted against the torque limit), armature, damping and friction from `core.robot`.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from hotstick.core import robot as ur
from hotstick.core.kinematics import link_transform_numeric
from hotstick.core.robot import RobotDescription
from hotstick.core.scenario import Scenario

PHYSICS_TIMESTEP_S = 0.002
"""500 Hz: the rate a UR controller runs its joint loops at, and the HIL cycle rate."""

ARM_RGBA = "0.62 0.66 0.72 1"
TOOL_RGBA = "0.95 0.75 0.1 1"
CONDUCTOR_RGBA = "0.25 0.25 0.25 1"
ZONE_RGBA = "1 0.25 0.15 0.12"
OBSTACLE_RGBA = "0.55 0.4 0.3 1"
INSULATOR_RGBA = "0.75 0.85 0.9 1"


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def _mat_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion (w, x, y, z)."""
    w = np.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    y = np.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2
    z = np.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _lookat_xyaxes(eye: np.ndarray, target: np.ndarray) -> str:
    """MJCF camera `xyaxes` for a camera at `eye` looking at `target`, z up."""
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return _fmt([*right, *up])


def _add_arm(world: ET.Element, robot: RobotDescription) -> None:
    ET.SubElement(
        world,
        "geom",
        name="base_column",
        type="cylinder",
        fromto="0 0 0 0 0 0.09",
        size="0.075",
        rgba=ARM_RGBA,
        contype="0",
        conaffinity="0",
    )
    caps_by_frame: dict[int, list] = {}
    for cap in robot.all_capsules:
        caps_by_frame.setdefault(cap.frame, []).append(cap)
    parent = world
    for i in range(ur.N_JOINTS):
        a = link_transform_numeric(i)  # frame i-1 -> frame i at q_i = 0
        rot, trans = a[:3, :3], a[:3, 3]
        body = ET.SubElement(
            parent, "body", name=f"link{i + 1}", pos=_fmt(trans), quat=_fmt(_mat_to_quat(rot)), gravcomp="1"
        )
        ET.SubElement(
            body,
            "joint",
            name=ur.JOINT_NAMES[i],
            type="hinge",
            pos=_fmt(-rot.T @ trans),
            axis=_fmt(rot.T @ np.array([0.0, 0.0, 1.0])),
            range=_fmt([ur.Q_MIN_RAD[i], ur.Q_MAX_RAD[i]]),
            limited="true",
            armature=_fmt(ur.ARMATURE_KG_M2[i]),
            damping=_fmt(ur.DAMPING_NM_S[i]),
            frictionloss=_fmt(ur.FRICTION_NM[i]),
            actuatorgravcomp="true",
        )
        ET.SubElement(
            body,
            "inertial",
            pos=_fmt(ur.LINK_COM_M[i]),
            mass=_fmt(ur.LINK_MASS_KG[i]),
            diaginertia=_fmt(ur.LINK_INERTIA_KG_M2[i]),
        )
        for cap in caps_by_frame.get(i + 1, []):
            if cap.radius_m <= 0.0:
                continue  # the point "tool" of a robot without one
            ET.SubElement(
                body,
                "geom",
                name=cap.name,
                type="capsule",
                size=_fmt(cap.radius_m),
                fromto=_fmt([*cap.point_a_m, *cap.point_b_m]),
                rgba=TOOL_RGBA if cap.name == "tool" else ARM_RGBA,
                mass="0",
            )
        parent = body
    ET.SubElement(parent, "site", name="tip", pos=_fmt([0.0, 0.0, robot.tip_offset_m]), size="0.012", rgba="0 1 0 1")


def _segment_geom(parent: ET.Element, name: str, kind: str, radius: float, p0, p1, rgba: str, **extra: str) -> None:
    """A capsule or cylinder between two points."""
    ET.SubElement(parent, "geom", name=name, type=kind, size=_fmt(radius), fromto=_fmt([*p0, *p1]), rgba=rgba, **extra)


def _add_scene(world: ET.Element, scenario: Scenario) -> None:
    for c in scenario.conductors:
        _segment_geom(world, f"conductor/{c.name}", "capsule", c.radius_m, c.p0, c.p1, CONDUCTOR_RGBA)
        if scenario.clearance_m > 0:
            # Drawn only: the zone's radius is the conductor's plus the MAD. No contacts (contype 0).
            _segment_geom(
                world,
                f"zone/{c.name}",
                "capsule",
                c.radius_m + scenario.clearance_m,
                c.p0,
                c.p1,
                ZONE_RGBA,
                contype="0",
                conaffinity="0",
                group="3",
            )
    for o in scenario.obstacles:
        if o.shape == "box":
            ET.SubElement(
                world,
                "geom",
                name=f"obstacle/{o.name}",
                type="box",
                pos=_fmt(o.center),
                size=_fmt(o.half_extents_m),
                euler=_fmt([0.0, 0.0, o.yaw_rad]),
                rgba=OBSTACLE_RGBA,
            )
        else:
            rgba = INSULATOR_RGBA if "insulator" in o.name else OBSTACLE_RGBA
            _segment_geom(world, f"obstacle/{o.name}", "cylinder", o.radius_m, o.p0, o.p1, rgba)


def build_mjcf(scenario: Scenario) -> str:
    """The MJCF XML of the arm (with the scenario's tool) in the scenario's scene."""
    robot = RobotDescription(tool=scenario.tool)
    root = ET.Element("mujoco", model=f"hotstick-{scenario.name}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=_fmt(PHYSICS_TIMESTEP_S), integrator="implicitfast")
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth="1280", offheight="960")
    ET.SubElement(visual, "quality", shadowsize="2048")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(
        asset,
        "texture",
        name="sky",
        type="skybox",
        builtin="gradient",
        rgb1="0.55 0.7 0.9",
        rgb2="0.95 0.97 1",
        width="256",
        height="256",
    )
    ET.SubElement(
        asset,
        "texture",
        name="grid",
        type="2d",
        builtin="checker",
        rgb1="0.32 0.36 0.3",
        rgb2="0.38 0.42 0.35",
        width="512",
        height="512",
    )
    ET.SubElement(asset, "material", name="ground", texture="grid", texrepeat="8 8", reflectance="0")

    world = ET.SubElement(root, "worldbody")
    # No shadows: the translucent clearance zones would darken the whole work area.
    ET.SubElement(world, "light", name="sun", pos="1 -1 5", dir="-0.2 0.2 -1", directional="true", castshadow="false")
    ET.SubElement(
        world,
        "light",
        name="fill",
        pos="-2 -2 3",
        dir="0.5 0.5 -0.5",
        diffuse="0.3 0.3 0.3",
        castshadow="false",
    )
    ET.SubElement(world, "geom", name="ground", type="plane", size="6 6 0.1", material="ground")
    look = np.array([0.7, 0.0, 1.0])
    for name, eye in (
        ("overview", [-2.2, -3.4, 2.6]),
        ("side", [0.7, -4.2, 1.3]),
        ("front", [3.8, -0.8, 1.6]),
    ):
        ET.SubElement(world, "camera", name=name, pos=_fmt(eye), xyaxes=_lookat_xyaxes(np.array(eye), look), fovy="50")
    ET.SubElement(world, "site", name="target", pos="0.7 0 1", size="0.03", rgba="0.1 0.9 0.2 0.8", group="2")
    _add_arm(world, robot)
    _add_scene(world, scenario)

    act = ET.SubElement(root, "actuator")
    for i, name in enumerate(ur.JOINT_NAMES):
        ET.SubElement(
            act,
            "velocity",
            name=f"{name}_servo",
            joint=name,
            kv=_fmt(ur.SERVO_KV_NM_S[i]),
            ctrlrange=_fmt([-ur.DQ_MAX_RAD_S[i], ur.DQ_MAX_RAD_S[i]]),
            forcerange=_fmt([-ur.TAU_MAX_NM[i], ur.TAU_MAX_NM[i]]),
        )
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")
