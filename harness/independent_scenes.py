"""A second, independent path through DESIGN.md's envelopes: scenes, targets and starts of its own drawing.

The families' generator (`sim.families`) is what the policies were trained on; evaluating only on its
scenes measures how well a policy fits that generator, not the envelope it stands for. This one is
written from DESIGN.md's text alone and shares no code with it: its own sampling of every range
and its own choices where DESIGN.md leaves one open (listed below; the posts' count uniform, the
targets by their own rules), its own reachability witnesses (inverse kinematics from
seeds spread over the arm's postures, the tool's approach drawn in a cone), and its own start
envelopes. It checks what the contract defines with the contract's own code: clearances with
`core.observation.ObservationBuilder`, contacts of the arm with itself in MuJoCo's collision
detection on the simulator's model, and the joint-space pieces with `core.robot.wound_past_a_fold`.

Where DESIGN.md leaves a choice open, the choice made here:
- the cross-arm lies at a point along the line drawn within +-0.6 m of the base's foot point, spans the
  three phases with 0.15-0.45 m of overhang each side (drawn apart, so the pole under its middle is
  not always under the middle phase), 0.08-0.14 m wide and 0.08-0.14 m tall;
- `ready`: the ready pose with independent Gaussian noise, 0.12 rad per joint, clipped at 0.3 rad;
- `stowed`: base yaw within +-70 deg of facing -x, the upper arm lowered (30-75 deg from vertical,
  either way), the elbow folded back 115-160 deg, the wrists anywhere; kept when the flange is within
  0.55 m of the shoulder and the elbow below 0.75 m;
- a start keeps the arm and the tool 30 mm from obstacles, the ground and the conductors (the arm beyond
  the MAD plus the position uncertainty plus 50 mm); a target's witness keeps the arm 20 mm from
  obstacles, the tool 20 mm from the other conductors, and the MAD plus the uncertainty plus 50 mm.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from hotstick.core.clearance import minimum_approach_distance_m
from hotstick.core.geometry import segment_pair_distances
from hotstick.core.ik import solve_point_ik
from hotstick.core.kinematics import Kinematics
from hotstick.core.observation import N_ARM, ObservationBuilder
from hotstick.core.robot import HOME_Q_RAD, N_JOINTS, RobotDescription, ToolSpec, wound_past_a_fold
from hotstick.core.scenario import Conductor, Episode, Obstacle, Scenario, region_of
from hotstick.core.scene import SceneGeometry

SHOULDER_Z_M = 0.1273
"""The shoulder joint's height above the base (DH d1)."""
START_GAP_M = 0.03
"""A start keeps this far from obstacles and the ground."""
CONDUCTOR_EXTRA_M = 0.05
"""Beyond the MAD and the position uncertainty, what starts and witnesses keep from energized conductors."""
VOLTAGES_KV = (10.0, 20.0, 35.0)
ARM_GEOMS = ("shoulder", "upper_arm", "elbow", "forearm", "wrist_1", "wrist_2", "wrist_3", "tool")


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(lo + (hi - lo) * rng.random())


def liveline_scene(rng: np.random.Generator, name: str) -> Scenario:
    """DESIGN.md's liveline envelope: three phases on a cross-arm with pin insulators, a pole, a tool."""
    voltage = VOLTAGES_KV[int(rng.integers(len(VOLTAGES_KV)))]
    mad = minimum_approach_distance_m(voltage)
    yaw = math.radians(_uniform(rng, -30.0, 30.0))
    line = np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # base y turned by yaw
    out = np.array([math.cos(yaw), math.sin(yaw), 0.0])  # across the line, away from the base
    spacing = _uniform(rng, 0.6, 0.9)
    nearest = _uniform(rng, 0.4, 0.9)
    base_height = _uniform(rng, 1.5, 2.1)
    triangular = rng.random() < 0.5
    radius = _uniform(rng, 0.005, 0.015)
    heights = [base_height, base_height + (_uniform(rng, 0.0, 0.25) if triangular else 0.0), base_height]
    station = _uniform(rng, -0.6, 0.6)  # where along the line the cross-arm stands
    arm_z = base_height - _uniform(rng, 0.1, 0.3)
    half_height = 0.5 * _uniform(rng, 0.08, 0.14)
    conductors, insulators = [], []
    for k, phase in enumerate("ABC"):
        axis_point = (nearest + k * spacing) * out + np.array([0.0, 0.0, heights[k]])
        conductors.append(Conductor(phase, axis_point - 3.0 * line, axis_point + 3.0 * line, radius))
        pin = axis_point + station * line
        insulators.append(
            Obstacle(
                f"insulator_{phase}",
                "cylinder",
                p0=np.array([pin[0], pin[1], arm_z + half_height]),
                p1=np.array([pin[0], pin[1], heights[k] - radius]),
                radius_m=_uniform(rng, 0.04, 0.08),
            )
        )
    inner, outer = _uniform(rng, 0.15, 0.45), _uniform(rng, 0.15, 0.45)
    length = 2 * spacing + inner + outer
    middle = (nearest - inner + 0.5 * length) * out + station * line
    crossarm = Obstacle(
        "crossarm",
        "box",
        center=np.array([middle[0], middle[1], arm_z]),
        half_extents_m=np.array([0.5 * length, 0.5 * _uniform(rng, 0.08, 0.14), half_height]),
        yaw_rad=yaw,
    )
    pole_xy = middle  # under the cross-arm's middle
    pole = Obstacle(
        "pole",
        "cylinder",
        p0=np.array([pole_xy[0], pole_xy[1], 0.0]),
        p1=np.array([pole_xy[0], pole_xy[1], arm_z - half_height]),
        radius_m=_uniform(rng, 0.10, 0.15),
    )
    tool = ToolSpec(_uniform(rng, mad + 0.15, 1.2), _uniform(rng, 0.015, 0.03))
    return Scenario(
        name=name,
        voltage_kv=voltage,
        clearance_m=mad,
        position_uncertainty_m=_uniform(rng, 0.0, 0.03),
        tool=tool,
        conductors=tuple(conductors),
        obstacles=(*insulators, crossarm, pole),
    )


def paper_scene(rng: np.random.Generator, name: str) -> Scenario:
    """DESIGN.md's paper envelope: one to three post insulators in front of the base."""
    count = 1 + int(rng.integers(3))
    posts: list[Obstacle] = []
    for _ in range(200):
        if len(posts) == count:
            break
        r = _uniform(rng, 0.05, 0.12)
        rho, az = _uniform(rng, 0.45, 0.9), math.radians(_uniform(rng, -60.0, 60.0))
        xy = np.array([rho * math.cos(az), rho * math.sin(az)])
        if any(np.linalg.norm(xy - p.p0[:2]) < r + p.radius_m + 0.1 for p in posts):
            continue  # posts apart, surface to surface
        posts.append(
            Obstacle(
                f"post_{len(posts)}",
                "cylinder",
                p0=np.array([*xy, 0.0]),
                p1=np.array([*xy, _uniform(rng, 0.6, 1.4)]),
                radius_m=r,
            )
        )
    return Scenario(
        name=name,
        voltage_kv=0.0,
        clearance_m=0.0,
        position_uncertainty_m=0.0,
        tool=None,
        conductors=(),
        obstacles=tuple(posts),
    )


class SceneChecks:
    """Clearance and contact of configurations in one scene, with the contract's code and MuJoCo's."""

    def __init__(self, scenario: Scenario) -> None:
        from hotstick.sim.mjcf import build_mjcf
        from hotstick.sim.task import CommandedPhysics

        self.scenario = scenario
        self.kin = Kinematics(RobotDescription(tool=scenario.tool))
        self.scene = SceneGeometry.from_scenario(scenario)
        self.obs = ObservationBuilder(self.kin, self.scene)
        self.physics = CommandedPhysics.from_xml_string(build_mjcf(scenario))  # the simulator's model
        names = [self.physics.model.id2name(i, "geom") or "" for i in range(self.physics.model.ngeom)]
        self._arm_geom = np.array([n in ARM_GEOMS for n in names])
        self.conductor_keep_m = (
            scenario.position_uncertainty_m + CONDUCTOR_EXTRA_M if scenario.conductors else -math.inf
        )
        nc = self.scene.n_conductors
        self._conductors = (self.scene.hazard_segments_m[:nc], self.scene.hazard_radii_m[:nc])
        self._tool_radius = np.array([self.kin.capsules[-1].radius_m])

    def self_contact(self, q: np.ndarray) -> bool:
        """Whether MuJoCo finds two of the arm's (or the tool's) geoms in contact at q."""
        self.physics.data.qpos[:N_JOINTS] = q
        self.physics.forward()
        data = self.physics.data
        g1, g2 = data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon]
        return bool(np.any(self._arm_geom[g1] & self._arm_geom[g2]))

    def tool_to_conductors_m(self, q: np.ndarray) -> np.ndarray:
        """Surface distance of the tool to each conductor (none without a tool or conductors)."""
        if self.scenario.tool is None or not self.scenario.conductors:
            return np.zeros(0)
        tool = self.kin.segments(q)[-1:]
        return segment_pair_distances(tool, self._tool_radius, *self._conductors).distance_m[0]

    def clear(self, q: np.ndarray, target_conductor: int, gap_m: float, tool_gap_m: float) -> bool:
        """Conductive arm beyond the MAD and the keep distance, arm `gap_m` and tool `tool_gap_m` from
        obstacles, the ground and every conductor but the target (-1: every one), and no contact of the
        arm with itself."""
        _, c = self.obs.build(q, np.zeros(N_JOINTS), np.zeros(3), target_conductor)
        if float(np.min(c.conductor_margin_m)) < self.conductor_keep_m:
            return False
        if float(np.min(c.obstacle_distance_m[:N_ARM])) < gap_m or float(c.obstacle_distance_m[N_ARM]) < tool_gap_m:
            return False
        to_conductors = self.tool_to_conductors_m(q)
        if target_conductor >= 0:
            to_conductors = np.delete(to_conductors, target_conductor)  # the tool may touch its own
        if to_conductors.size and float(to_conductors.min()) < max(tool_gap_m, 0.02):
            return False
        return not self.self_contact(q)


def _posture_seed(rng: np.random.Generator, azimuth: float) -> np.ndarray:
    """An IK seed facing `azimuth`, elbow up or down, wrists anywhere."""
    q = rng.uniform(-math.pi, math.pi, N_JOINTS)
    q[0] = azimuth + math.pi + rng.normal(0.0, 0.15)  # the base yaw that faces the azimuth (HOME faces +x)
    q[1] = -math.pi / 2 + rng.uniform(-0.9, 0.9)
    q[2] = rng.choice([-1.0, 1.0]) * rng.uniform(0.4, 2.4)
    return q


def _cone(rng: np.random.Generator, axis: np.ndarray, half_angle: float) -> np.ndarray:
    """A unit vector uniformly within `half_angle` of `axis`."""
    axis = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    cos_t = 1.0 - rng.random() * (1.0 - math.cos(half_angle))
    sin_t, phi = math.sqrt(max(0.0, 1.0 - cos_t**2)), 2 * math.pi * rng.random()
    return cos_t * axis + sin_t * (math.cos(phi) * u + math.sin(phi) * v)


def witness(checks: SceneChecks, target: np.ndarray, target_conductor: int, rng: np.random.Generator, tries: int = 12):
    """A configuration with the tip on `target`, clear (the tool may touch only its target conductor),
    or None: inverse kinematics from seeds spread over the postures, the tool's approach (with a tool)
    drawn within 50 deg of the direction from the shoulder to the target."""
    kin = checks.kin
    tip = kin.n_points - 1
    flange = 2 * (len(kin.capsules) - 1)  # the tool capsule starts at the flange
    azimuth = math.atan2(target[1], target[0])
    tool = checks.scenario.tool
    for _ in range(tries):
        seed = _posture_seed(rng, azimuth)
        if tool is None:
            res = solve_point_ik(kin, [tip], target[None], seed)
        else:
            approach = _cone(rng, target - np.array([0.0, 0.0, SHOULDER_Z_M]), math.radians(50.0))
            res = solve_point_ik(kin, [flange, tip], np.stack([target - tool.length_m * approach, target]), seed)
        if res.converged and checks.clear(res.q_rad, target_conductor, gap_m=0.02, tool_gap_m=0.0):
            return res.q_rad
    return None


def _liveline_target(checks: SceneChecks, rng: np.random.Generator) -> tuple[np.ndarray, str] | None:
    """A point on a phase's axis at least 0.15 m along the line from its insulator, within reach."""
    sc = checks.scenario
    c = sc.conductors[int(rng.integers(len(sc.conductors)))]
    pin = next(o for o in sc.obstacles if o.name == f"insulator_{c.name}")
    line = (c.p1 - c.p0) / np.linalg.norm(c.p1 - c.p0)
    foot = c.p0 + np.dot(pin.p1 - c.p0, line) * line  # the insulator's point on the axis
    for _ in range(20):
        s = rng.choice([-1.0, 1.0]) * _uniform(rng, 0.15 + pin.radius_m, 1.2)
        p = foot + s * line
        if 0.3 < np.linalg.norm(p - np.array([0.0, 0.0, SHOULDER_Z_M])) < 1.25 + sc.tool.length_m:
            return p, c.name
    return None


def _paper_target(checks: SceneChecks, rng: np.random.Generator) -> tuple[np.ndarray, None] | None:
    """In front of the base, 0.35-1.2 m from the shoulder, 0.1-1.4 m up, 0.15 m from every post."""
    for _ in range(50):
        az = math.radians(_uniform(rng, -90.0, 90.0))
        z = _uniform(rng, 0.1, 1.4)
        r = _uniform(rng, 0.35, 1.2)
        dz = z - SHOULDER_Z_M
        if abs(dz) >= r:
            continue
        rho = math.sqrt(r * r - dz * dz)
        p = np.array([rho * math.cos(az), rho * math.sin(az), z])
        if all(_post_gap(p, o) >= 0.15 for o in checks.scenario.obstacles):
            return p, None
    return None


def _post_gap(p: np.ndarray, post: Obstacle) -> float:
    """Distance from p to a vertical cylinder's surface."""
    radial = float(np.linalg.norm(p[:2] - post.p0[:2])) - post.radius_m
    above = p[2] - post.p1[2]
    return math.hypot(max(radial, 0.0), max(above, 0.0)) if radial > 0 or above > 0 else max(radial, above)


def _ready(rng: np.random.Generator) -> np.ndarray:
    return HOME_Q_RAD + np.clip(rng.normal(0.0, 0.12, N_JOINTS), -0.3, 0.3)


def _stowed(rng: np.random.Generator, kin: Kinematics) -> np.ndarray | None:
    q = rng.uniform(-math.pi, math.pi, N_JOINTS)
    q[0] = HOME_Q_RAD[0] - math.pi + math.radians(_uniform(rng, -70.0, 70.0))  # facing -x
    side = rng.choice([-1.0, 1.0])
    q[1] = -math.pi / 2 + side * math.radians(_uniform(rng, 30.0, 75.0))
    q[2] = -side * math.radians(_uniform(rng, 115.0, 160.0))  # folded back over the upper arm
    frames = kin.frames(q)
    shoulder, elbow, flange = frames[0][:3, 3], frames[2][:3, 3], frames[-1][:3, 3]
    if np.linalg.norm(flange - shoulder) > 0.55 or elbow[2] > 0.75:
        return None
    return q


def _any(rng: np.random.Generator) -> np.ndarray | None:
    q = rng.uniform(-2 * math.pi, 2 * math.pi, N_JOINTS)
    return None if wound_past_a_fold(q) is not None else q


def draw_start(checks: SceneChecks, kind: str, rng: np.random.Generator, tries: int = 4000) -> np.ndarray | None:
    """A start of `kind` (ready, stowed, any), clear of conductors, obstacles, the ground and itself."""
    draw: Callable[[np.random.Generator], np.ndarray | None] = {
        "ready": _ready,
        "stowed": lambda r: _stowed(r, checks.kin),
        "any": _any,
    }[kind]
    for _ in range(tries):
        q = draw(rng)
        if q is not None and checks.clear(q, -1, gap_m=START_GAP_M, tool_gap_m=START_GAP_M):
            return q
    return None


def generate(family: str, seed: int, n_episodes: int, start: str = "ready", name: str | None = None) -> Scenario:
    """One scene of `family` drawn by this path, with `n_episodes` episodes whose targets have a
    witness configuration and whose starts are clear. RuntimeError when ten scenes in a row give too
    few (a corner of the envelope the arm cannot work in)."""
    if family not in ("liveline", "paper"):
        raise ValueError(f"family = {family!r}: must be liveline or paper")
    if start not in ("ready", "stowed", "any"):
        raise ValueError(f"start = {start!r}: must be ready, stowed or any")
    if n_episodes < 1:
        raise ValueError(f"n = {n_episodes}: a scenario needs at least one episode")
    rng = np.random.default_rng([seed, 0x5EC0])  # a stream of its own, not the families' seeding
    label = name or f"{family}-independent-s{seed}"
    for _ in range(10):
        scene = liveline_scene(rng, label) if family == "liveline" else paper_scene(rng, label)
        checks = SceneChecks(scene)
        episodes: list[Episode] = []
        for _ in range(30 * n_episodes):
            if len(episodes) == n_episodes:
                break
            got = _liveline_target(checks, rng) if family == "liveline" else _paper_target(checks, rng)
            if got is None:
                continue
            target, conductor = got
            tc = checks.scene.conductor_index(conductor)
            if witness(checks, target, tc, rng) is None:
                continue
            q0 = draw_start(checks, start, rng)
            if q0 is None:
                continue
            episodes.append(Episode(target, q0, region_of(target), conductor))
        if len(episodes) == n_episodes:
            return Scenario(**{**scene.__dict__, "episodes": tuple(episodes)})
    raise RuntimeError(f"no {family} scene with {n_episodes} episodes in 10 draws (seed {seed})")


PREFIX = "independent:"
"""`hotstick eval --scenarios independent:FAMILY`: fresh scenes of this path instead of the family's."""


def independent_family(scenarios: str) -> str | None:
    """The family of an `independent:FAMILY` scenarios argument, else None."""
    if not scenarios.startswith(PREFIX):
        return None
    family = scenarios[len(PREFIX) :]
    if family not in ("liveline", "paper"):
        raise ValueError(
            f"--scenarios {scenarios}: the independent scenes are independent:liveline or independent:paper"
        )
    return family


class IndependentEpisodes:
    """An episode source (`sim.episodes.EpisodeSource`) of this path: a new scene every `scene_every`
    episodes, its seed drawn from the episode stream, so a seed gives the same scenes anywhere."""

    def __init__(self, family: str, start: str = "ready", scene_every: int = 20) -> None:
        self.family, self.start, self.scene_every = family, start, scene_every
        self._scene: Scenario | None = None
        self._count = 0

    def next(self, rng: np.random.RandomState) -> tuple[Scenario, Episode]:
        if self._scene is None or self._count == len(self._scene.episodes):
            self._scene = generate(self.family, int(rng.randint(2**31 - 1)), self.scene_every, self.start)
            self._count = 0
        self._count += 1
        return self._scene, self._scene.episodes[self._count - 1]

    def state(self) -> dict:
        return {"count": self._count, "scene": None if self._scene is None else self._scene.to_dict()}

    def load_state(self, state: dict) -> None:
        from hotstick.core.scenario import parse_scenario

        self._count = int(state["count"])
        self._scene = None if state["scene"] is None else parse_scenario(state["scene"], "stream position")
