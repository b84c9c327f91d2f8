"""The UR10 (CB-series) description: DH parameters, limits, masses and collision capsules.

Sources (every number below names one):
  [UR-DH]   Universal Robots, "Parameters for calculations of kinematics and dynamics"
            (support article, UR10 table): DH a, d, alpha; link masses; centres of mass.
  [UR-DS]   Universal Robots UR10 technical specifications (datasheet, CB3): joint ranges +-360 deg,
            speeds 120 deg/s base and shoulder, 180 deg/s elbow and wrists, reach 1300 mm.
  [URDF]    ros-industrial universal_robot, ur10 joint_limits / ur10.urdf.xacro: effort limits
            330/330/150/54/54/54 Nm; shoulder offset 0.220941 m, elbow offset -0.1719 m (used to
            place the link tubes laterally; the DH model folds them into d4).
  [DRAW]    UR10 technical drawing: outer diameters of the link tubes and joint housings, read off
            and rounded up so each capsule encloses its link.
  [CHOICE]  A project choice, not a published figure; the comment says why.

Frames: the base frame is DH frame 0 (z up along joint 1). At q = 0 the arm stretches along -x, so a
target in front of the base (+x) is reached with q1 near pi. Joint i rotates about z of DH frame i-1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ROBOT_ID = "ur10-cb3/dh-2024.1"
"""Identifier of this description; ONNX metadata carries it and a controller compares it."""

N_JOINTS = 6
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")

# [UR-DH] standard DH parameters of the UR10, metres and radians.
DH_A_M = np.array([0.0, -0.612, -0.5723, 0.0, 0.0, 0.0])
DH_D_M = np.array([0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922])
DH_ALPHA_RAD = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

# [UR-DS] joint range +-360 deg on every joint.
Q_MIN_RAD = np.full(N_JOINTS, -2 * np.pi)
Q_MAX_RAD = np.full(N_JOINTS, 2 * np.pi)
# [UR-DS] 120 deg/s base and shoulder, 180 deg/s elbow and wrists.
DQ_MAX_RAD_S = np.deg2rad([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
# [CHOICE] UR publishes no per-joint acceleration or jerk limit. These are what the safety layer
# and Ruckig enforce: about a quarter-second to full speed on the big joints, which the 330 Nm
# drives reach with the arm stretched (inertia about shoulder ~ 30 kg m^2 with armature).
DDQ_MAX_RAD_S2 = np.array([4.0, 4.0, 6.0, 8.0, 8.0, 8.0])
DDDQ_MAX_RAD_S3 = np.array([40.0, 40.0, 60.0, 80.0, 80.0, 80.0])
# [URDF] effort limits.
TAU_MAX_NM = np.array([330.0, 330.0, 150.0, 54.0, 54.0, 54.0])

# [UR-DH] link masses, kg, and centres of mass in DH frame i (after joint i), metres.
LINK_MASS_KG = np.array([7.1, 12.7, 4.27, 2.0, 2.0, 0.365])
LINK_COM_M = np.array(
    [
        [0.021, 0.000, 0.027],
        [0.380, 0.000, 0.158],
        [0.240, 0.000, 0.068],
        [0.000, 0.007, 0.018],
        [0.000, 0.007, 0.018],
        [0.000, 0.000, -0.026],
    ]
)
# [CHOICE] UR does not publish link inertia tensors. Diagonal inertias of a solid cylinder of the
# link's mass and capsule size (the same approximation ur_description uses), kg m^2.
LINK_INERTIA_KG_M2 = np.array(
    [
        [0.0314, 0.0314, 0.0219],
        [0.4218, 0.4218, 0.0366],
        [0.1111, 0.1111, 0.0108],
        [0.0056, 0.0056, 0.0041],
        [0.0056, 0.0056, 0.0041],
        [0.0006, 0.0006, 0.0006],
    ]
)
# [CHOICE] Drive-side parameters for the simulator: reflected rotor inertia (armature) for harmonic
# drives of ratio ~100, viscous damping, and the velocity servo gain. Chosen so a velocity step
# settles in ~30 ms on every joint, which is what a UR joint's velocity loop shows in published
# step responses; the randomizer varies damping and friction around them.
ARMATURE_KG_M2 = np.array([3.0, 3.0, 1.0, 0.3, 0.3, 0.3])
DAMPING_NM_S = np.array([2.0, 2.0, 1.0, 0.3, 0.3, 0.3])
FRICTION_NM = np.array([3.0, 3.0, 2.0, 0.6, 0.6, 0.6])
SERVO_KV_NM_S = np.array([600.0, 600.0, 300.0, 40.0, 40.0, 40.0])
DRIVE_POSITION_GAIN_PER_S = 60.0
"""The drives' position loop: velocity input = setpoint velocity + this x (setpoint - measured position).
The simulated CiA 402 drives, verify-safety and the task's jerk-limited command path all use it."""

SHOULDER_OFFSET_M = 0.220941  # [URDF] lateral offset of the upper-arm tube along joint 2's axis
ELBOW_OFFSET_M = -0.1719  # [URDF] lateral offset back from upper arm to forearm
FOREARM_OFFSET_M = SHOULDER_OFFSET_M + ELBOW_OFFSET_M  # 0.049 m


@dataclass(frozen=True)
class Capsule:
    """A link's collision capsule: a segment fixed in one DH frame, plus a radius.

    `frame` indexes DH frames 0..6 (frame i moves with joints 1..i); the two points are in that
    frame's coordinates.
    """

    name: str
    frame: int
    point_a_m: tuple[float, float, float]
    point_b_m: tuple[float, float, float]
    radius_m: float
    conductive: bool = True


# [DRAW] capsules enclosing each link; radii are half the outer diameters, rounded up. The lateral
# tube offsets come from [URDF]. In frame i the previous joint axis z_(i-1) passes through
# (-a_i, 0, 0), which is where a link tube starts.
ARM_CAPSULES: tuple[Capsule, ...] = (
    Capsule("shoulder", 1, (0.0, 0.0, -0.06), (0.0, 0.0, SHOULDER_OFFSET_M), 0.078),
    Capsule("upper_arm", 2, (0.612, 0.0, SHOULDER_OFFSET_M), (0.0, 0.0, SHOULDER_OFFSET_M), 0.064),
    Capsule("elbow", 2, (0.0, 0.0, SHOULDER_OFFSET_M), (0.0, 0.0, 0.02), 0.062),
    Capsule("forearm", 3, (0.5723, 0.0, FOREARM_OFFSET_M), (0.0, 0.0, FOREARM_OFFSET_M), 0.048),
    Capsule("wrist_1", 3, (0.0, 0.0, 0.02), (0.0, 0.0, 0.163941 + 0.035), 0.046),
    Capsule("wrist_2", 4, (0.0, 0.0, -0.035), (0.0, 0.0, 0.1157), 0.046),
    Capsule("wrist_3", 5, (0.0, 0.0, -0.035), (0.0, 0.0, 0.0922), 0.046),
)
"""The conductive arm, shoulder to flange. The base column below the shoulder does not move relative
to the scene and is left out of the clearance set."""


SELF_PAIRS: tuple[tuple[str, str], ...] = (
    ("shoulder", "forearm"),
    ("shoulder", "wrist_1"),
    ("shoulder", "wrist_2"),
    ("shoulder", "wrist_3"),
    ("shoulder", "tool"),
    ("upper_arm", "wrist_1"),
    ("upper_arm", "wrist_2"),
    ("upper_arm", "wrist_3"),
    ("upper_arm", "tool"),
    ("elbow", "tool"),
    ("forearm", "wrist_3"),
    ("forearm", "tool"),
)
"""Capsule pairs of the arm that can touch each other. Pairs on adjacent joints (always overlapping at
the joint) and pairs whose distance no configuration changes are left out (found by sampling 3,000
configurations: every other pair keeps its distance fixed or never comes within 0.3 m)."""


@dataclass(frozen=True)
class ToolSpec:
    """An insulated tool (hot stick) along the flange z axis; its far end is the tool tip."""

    length_m: float
    radius_m: float

    def capsule(self) -> Capsule:
        return Capsule("tool", 6, (0.0, 0.0, 0.0), (0.0, 0.0, self.length_m), self.radius_m, conductive=False)


@dataclass(frozen=True)
class RobotDescription:
    """Everything the other stages need to know about the arm, with an optional tool."""

    tool: ToolSpec | None = None
    capsules: tuple[Capsule, ...] = field(default=ARM_CAPSULES)

    @property
    def all_capsules(self) -> tuple[Capsule, ...]:
        """Arm capsules then the tool's. Without a tool the last is a point of radius 0 at the
        flange, so every layout built on capsules has the same size with or without a tool."""
        tool = (
            self.tool.capsule()
            if self.tool is not None
            else Capsule("tool", 6, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, conductive=False)
        )
        return (*self.capsules, tool)

    @property
    def tip_offset_m(self) -> float:
        """Distance of the tool tip from the flange along flange z (0 without a tool)."""
        return self.tool.length_m if self.tool is not None else 0.0


HOME_Q_RAD = np.array([np.pi, -np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, 0.0])
"""[CHOICE] A folded start pose facing +x (upper arm up, forearm forward, tool up)."""
READY_SPREAD_RAD = np.array([0.35, 0.25, 0.3, 0.4, 0.4, 0.5])
"""Half-widths of the `ready` start envelope about `HOME_Q_RAD`, per joint: the starts every shipped
policy was trained from."""
FOLD_RAD = {1: np.pi / 2, 2: np.pi, 3: np.pi / 2, 4: np.pi}
"""Per folding joint, the angle (and its copies 2 pi apart) it cannot turn through with the arm clear
of the ground and of itself by the safety filter's distances (40 mm between the arm's own links,
`safety.filter.SafetyConfig.self_margin_m`), whatever the other joints do: the shoulder at pi/2 (the
upper arm points down into the ground plane the base stands on), the elbow at pi (the forearm folds
onto the upper arm), wrist 1 at pi/2 (wrist 3 folds back onto the forearm whatever wrist 2 does, 21 mm
apart at best) and wrist 2 at pi (wrist 3 onto the forearm)."""
FOLDING_JOINTS = tuple(FOLD_RAD)
"""The shoulder, the elbow, wrist 1 and wrist 2."""


def fold_sector(q_rad, joint: int):
    """Which stretch between two of `joint`'s folds (`FOLD_RAD`) an angle lies in."""
    return np.floor((np.asarray(q_rad) - FOLD_RAD[joint]) / (2 * np.pi))


def wound_past_a_fold(q_rad: np.ndarray) -> str | None:
    """Why no pose of the ready envelope can be reached from `q_rad` by any collision-free motion, or
    None: the shoulder, elbow, wrist 1 or wrist 2 lies between two of its folds (`FOLD_RAD`) that hold
    no copy of the ready pose inside the joint range (the nearest copy lies beyond a fold, the farther
    beyond a limit). The collision-free joint space falls apart into pieces at the folds; this names
    the pieces that hold no ready pose."""
    q = np.asarray(q_rad, float)
    for j in FOLDING_JOINTS:
        copies = HOME_Q_RAD[j] + 2 * np.pi * np.arange(-2, 3)
        lo, hi = Q_MIN_RAD[j] + READY_SPREAD_RAD[j], Q_MAX_RAD[j] - READY_SPREAD_RAD[j]
        copies = copies[(copies >= lo) & (copies <= hi)]
        if not np.any(fold_sector(copies, j) == fold_sector(q[j], j)):
            return f"{JOINT_NAMES[j]} at {q[j]:.2f} rad: the ready pose lies past a fold or the joint limit"
    return None
