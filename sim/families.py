"""Scenario families and their envelopes: the scenes policies are trained and evaluated on.

Each family draws whole scenes from an envelope (DESIGN.md, "Scenario families") and episodes in a
scene. An episode is kept only with a witness: an inverse-kinematics configuration that puts the
tip on the target with every clearance held (the safety margin and the scene's position uncertainty
included) and nothing touching, and a start configuration that is free of contact and clearance.
Envelopes are data (`LIVELINE`, `PAPER`), printed by `hotstick scenarios envelope`.

Known infeasible corner: in `liveline` with the shortest tool (clearance + 0.15 m) and the thickest
conductor, the flange clears the MAD plus margin and uncertainty only with the tool within ~25 deg of
perpendicular to the line; targets needing a steeper approach are rejected, so such scenes hold
fewer targets far along the line.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from hotstick.core.clearance import minimum_approach_distance_m
from hotstick.core.geometry import segment_pair_distances
from hotstick.core.ik import solve_point_ik
from hotstick.core.kinematics import Kinematics
from hotstick.core.observation import N_ARM, ObservationBuilder
from hotstick.core.robot import (
    DH_A_M,
    DH_D_M,
    HOME_Q_RAD,
    N_JOINTS,
    SELF_PAIRS,
    RobotDescription,
    ToolSpec,
    wound_past_a_fold,
)
from hotstick.core.scenario import SCHEMA_ID, Conductor, Episode, Obstacle, Scenario, region_of
from hotstick.core.scene import SceneGeometry

SAFETY_MARGIN_M = 0.05
"""Margin kept beyond the MAD and the position uncertainty by witnesses (and the safety filter)."""
CONTACT_MARGIN_M = 0.02
"""Smallest gap a witness or start configuration keeps to obstacles and the ground."""
SHOULDER_XYZ_M = np.array([0.0, 0.0, DH_D_M[0]])
FLANGE_REACH_BOUND_M = float(np.abs(DH_A_M).sum() + np.abs(DH_D_M[1:]).sum())
"""No configuration puts the flange farther from the shoulder (the links' lengths end to end): a
flange point beyond it needs no inverse kinematics to be refused."""


@dataclass(frozen=True)
class LiveLineEnvelope:
    """Ranges of the `liveline` family (uniform unless said)."""

    voltages_kv: tuple[float, ...] = (10.0, 20.0, 35.0)
    position_uncertainty_m: tuple[float, float] = (0.0, 0.03)
    conductor_radius_m: tuple[float, float] = (0.005, 0.015)
    phase_spacing_m: tuple[float, float] = (0.6, 0.9)
    triangular_probability: float = 0.5
    middle_raise_m: tuple[float, float] = (0.0, 0.25)
    height_m: tuple[float, float] = (1.5, 2.1)
    line_yaw_deg: tuple[float, float] = (-30.0, 30.0)
    nearest_phase_m: tuple[float, float] = (0.4, 0.9)
    crossarm_drop_m: tuple[float, float] = (0.1, 0.3)
    crossarm_overhang_m: tuple[float, float] = (0.1, 0.5)
    """How far the cross-arm reaches past the outer phases, drawn for each end: where the pole under
    its middle stands against the phases varies with it."""
    crossarm_width_m: tuple[float, float] = (0.07, 0.15)
    """The cross-arm's section along the line."""
    crossarm_height_m: tuple[float, float] = (0.07, 0.15)
    """The cross-arm's section, vertical; `crossarm_drop_m` is to its middle."""
    insulator_radius_m: tuple[float, float] = (0.04, 0.08)
    """Drawn for each insulator."""
    pole_radius_m: tuple[float, float] = (0.10, 0.15)
    pole_along_line_m: tuple[float, float] = (-0.6, 0.6)
    tool_extra_length_m: float = 0.15
    tool_max_length_m: float = 1.2
    tool_radius_m: tuple[float, float] = (0.015, 0.03)
    target_along_line_m: tuple[float, float] = (-1.2, 1.2)
    target_insulator_gap_m: float = 0.15
    line_half_length_m: float = 3.0


@dataclass(frozen=True)
class PaperEnvelope:
    """Ranges of the `paper` family: post insulators, no energized conductor, no tool."""

    n_posts: tuple[int, int] = (1, 3)
    post_radius_m: tuple[float, float] = (0.05, 0.12)
    post_height_m: tuple[float, float] = (0.6, 1.4)
    post_distance_m: tuple[float, float] = (0.45, 0.9)
    post_azimuth_deg: tuple[float, float] = (-60.0, 60.0)
    target_azimuth_deg: tuple[float, float] = (-90.0, 90.0)
    target_shoulder_distance_m: tuple[float, float] = (0.35, 1.2)
    target_height_m: tuple[float, float] = (0.1, 1.4)
    target_obstacle_gap_m: float = 0.15


@dataclass(frozen=True)
class StartEnvelope:
    """Where an episode's arm starts, for either family: `ready` (near the ready pose, the starts
    the shipped policies were trained from), `stowed` (folded low, facing away from the work) or `any`
    (uniform over the joint range, where a collision-free motion leads to the ready pose). Every start
    is free of contact and clearance; uniform in each range unless said."""

    ready_centre_rad: tuple[float, ...] = tuple(HOME_Q_RAD.tolist())
    """Upper arm up, forearm toward +x, tool up (`core.robot.HOME_Q_RAD`)."""
    ready_spread_rad: tuple[float, ...] = (0.35, 0.25, 0.3, 0.4, 0.4, 0.5)
    """Half-widths around the centre, per joint."""
    stowed_base_yaw_rad: tuple[float, float] = (-1.2217, 1.2217)
    """Base joint within 70 deg of facing -x (at 0 the arm stretches along -x, away from the work)."""
    stowed_shoulder_rad: tuple[float, float] = (-1.5, -0.7)
    """Upper arm raised 40-86 deg, leaning away from the work."""
    stowed_elbow_rad: tuple[float, float] = (2.0, 2.7)
    """Forearm folded back down along the upper arm."""
    stowed_wrist_1_rad: tuple[float, float] = (-2.8, -0.3)
    stowed_wrist_2_rad: tuple[float, float] = (-3.1416, 3.1416)
    stowed_wrist_3_rad: tuple[float, float] = (-3.1416, 3.1416)
    any_rad: tuple[float, float] = (-2 * np.pi, 2 * np.pi)
    """Every joint's whole range (UR10 datasheet: +-360 deg), less the stretches of the shoulder, elbow,
    wrist 1 and wrist 2 from which no collision-free motion leads to the ready pose
    (`core.robot.wound_past_a_fold`: the joint space falls apart at the folds, and 57 % of it holds no
    ready pose)."""
    moved_start_margin_m: float = 0.04
    """Gap a `stowed` or `any` start keeps to obstacles, the ground and the arm's own links: more than
    the safety monitor's 30 mm threshold, which refuses every motion from a pose already inside it."""


START_KINDS = ("ready", "stowed", "any")
EPISODE_S = {"ready": 10.0, "stowed": 20.0, "any": 30.0}
"""Simulated seconds an episode from each start kind may last: the policy's 10 s, and for a start
outside the ready envelope the time its transfer takes at half speed (a stowed arm turns its base by
up to 250 deg; an arbitrary one may also unwind a wrist by a revolution)."""
STARTS = StartEnvelope()
LIVELINE = LiveLineEnvelope()
PAPER = PaperEnvelope()
FAMILIES = ("paper", "liveline")


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def liveline_scene(
    rng: np.random.Generator,
    env: LiveLineEnvelope = LIVELINE,
    name: str = "liveline",
    voltage_kv: float | None = None,
) -> Scenario:
    """A three-phase cross-arm scene drawn from the envelope (no episodes yet)."""
    voltage = float(rng.choice(env.voltages_kv)) if voltage_kv is None else float(voltage_kv)
    clearance = minimum_approach_distance_m(voltage)
    r_c = _u(rng, env.conductor_radius_m)
    spacing = _u(rng, env.phase_spacing_m)
    height = _u(rng, env.height_m)
    raise_mid = _u(rng, env.middle_raise_m) if rng.random() < env.triangular_probability else 0.0
    yaw = np.deg2rad(_u(rng, env.line_yaw_deg))
    along = np.array([-np.sin(yaw), np.cos(yaw), 0.0])  # the line's direction: base y turned by yaw
    across = np.array([np.cos(yaw), np.sin(yaw), 0.0])  # along the cross-arm, away from the base
    near = _u(rng, env.nearest_phase_m)
    s_pole = _u(rng, env.pole_along_line_m)
    drop = _u(rng, env.crossarm_drop_m)
    inner, outer = _u(rng, env.crossarm_overhang_m), _u(rng, env.crossarm_overhang_m)
    arm_half = np.array(
        [spacing + (inner + outer) / 2, _u(rng, env.crossarm_width_m) / 2, _u(rng, env.crossarm_height_m) / 2]
    )

    conductors, obstacles = [], []
    half = env.line_half_length_m
    for k, phase in enumerate("ABC"):
        z = height + (raise_mid if k == 1 else 0.0)
        mid = near * across + k * spacing * across + np.array([0.0, 0.0, z])
        conductors.append(Conductor(phase, mid - half * along, mid + half * along, r_c))
        foot = mid + s_pole * along
        obstacles.append(
            Obstacle(
                f"insulator_{phase}",
                "cylinder",
                p0=np.array([foot[0], foot[1], height - drop + arm_half[2]]),
                p1=np.array([foot[0], foot[1], z - r_c]),
                radius_m=_u(rng, env.insulator_radius_m),
            )
        )
    arm_mid = (near - inner + arm_half[0]) * across + s_pole * along
    arm_z = height - drop
    obstacles.append(
        Obstacle(
            "crossarm",
            "box",
            center=np.array([arm_mid[0], arm_mid[1], arm_z]),
            half_extents_m=arm_half,
            yaw_rad=float(yaw),
        )
    )
    obstacles.append(
        Obstacle(
            "pole",
            "cylinder",
            p0=np.array([arm_mid[0], arm_mid[1], 0.0]),
            p1=np.array([arm_mid[0], arm_mid[1], arm_z - arm_half[2]]),
            radius_m=_u(rng, env.pole_radius_m),
        )
    )
    tool_len = min(
        env.tool_max_length_m, float(rng.uniform(clearance + env.tool_extra_length_m, env.tool_max_length_m))
    )
    return Scenario(
        name=name,
        voltage_kv=voltage,
        clearance_m=clearance,
        position_uncertainty_m=_u(rng, env.position_uncertainty_m),
        tool=ToolSpec(tool_len, _u(rng, env.tool_radius_m)),
        conductors=tuple(conductors),
        obstacles=tuple(obstacles),
    )


def paper_scene(rng: np.random.Generator, env: PaperEnvelope = PAPER, name: str = "paper") -> Scenario:
    """One to three post insulators in front of the base (no conductor, no tool)."""
    n = int(rng.integers(env.n_posts[0], env.n_posts[1] + 1))
    posts: list[Obstacle] = []
    while len(posts) < n:
        r = _u(rng, env.post_radius_m)
        rho = _u(rng, env.post_distance_m)
        az = np.deg2rad(_u(rng, env.post_azimuth_deg))
        xy = rho * np.array([np.cos(az), np.sin(az)])
        if any(np.linalg.norm(xy - p.p0[:2]) < r + p.radius_m + 0.25 for p in posts):
            continue  # keep a passage between posts
        h = _u(rng, env.post_height_m)
        posts.append(
            Obstacle(f"post_{len(posts)}", "cylinder", p0=np.array([*xy, 0.0]), p1=np.array([*xy, h]), radius_m=r)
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


class EpisodeSampler:
    """Draws reachable targets and free start configurations in one scene."""

    def __init__(self, scenario: Scenario, family: str, start: str = "ready") -> None:
        if family not in FAMILIES:
            raise ValueError(f"family = {family!r}: must be one of {', '.join(FAMILIES)}")
        if start not in START_KINDS:
            raise ValueError(f"start = {start!r}: must be one of {', '.join(START_KINDS)}")
        self.scenario, self.family, self.start = scenario, family, start
        self.kin = Kinematics(RobotDescription(tool=scenario.tool))
        self.scene = SceneGeometry.from_scenario(scenario)
        self.obs = ObservationBuilder(self.kin, self.scene)
        self.required_margin_m = scenario.position_uncertainty_m + SAFETY_MARGIN_M if scenario.conductors else -np.inf
        names = [c.name for c in self.kin.capsules]
        pairs = [(names.index(x), names.index(y)) for x, y in SELF_PAIRS]
        self._self_pairs = (np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]))
        self._radii = np.array([c.radius_m for c in self.kin.capsules])

    def config_ok(
        self, q: np.ndarray, target_conductor: int, *, at_goal: bool, contact_margin_m: float = CONTACT_MARGIN_M
    ) -> bool:
        """Clearance and contact hold at q (the tool may touch its target conductor at the goal), with
        `contact_margin_m` to obstacles, the ground and the arm's own links."""
        _, clear = self.obs.build(q, np.zeros(N_JOINTS), np.zeros(3), target_conductor)
        if np.min(clear.conductor_margin_m) < self.required_margin_m:
            return False
        gaps = clear.obstacle_distance_m
        if np.min(gaps[:N_ARM]) < contact_margin_m:
            return False
        segs = self.kin.segments(q)
        a, b = self._self_pairs
        self_gaps = segment_pair_distances(segs[a], self._radii[a], segs[b], self._radii[b]).distance_m.diagonal()
        if np.min(self_gaps) < contact_margin_m:
            return False  # the arm touching itself
        return not gaps[N_ARM] < (contact_margin_m if at_goal else 2 * contact_margin_m)

    def sample_start(self, rng: np.random.Generator, tries: int = 200, kind: str = "ready") -> np.ndarray | None:
        """A start configuration of the `kind` envelope (`StartEnvelope`), free of contact and clearance."""
        env = STARTS
        for _ in range(tries):
            if kind == "ready":
                q = np.array(env.ready_centre_rad) + rng.uniform(-1, 1, N_JOINTS) * np.array(env.ready_spread_rad)
            elif kind == "stowed":
                ranges = (
                    env.stowed_base_yaw_rad,
                    env.stowed_shoulder_rad,
                    env.stowed_elbow_rad,
                    env.stowed_wrist_1_rad,
                    env.stowed_wrist_2_rad,
                    env.stowed_wrist_3_rad,
                )
                q = np.array([rng.uniform(*r) for r in ranges])
            else:
                q = rng.uniform(*env.any_rad, N_JOINTS)
                if wound_past_a_fold(q) is not None:
                    continue  # a piece of joint space the work cannot be reached from
            margin = CONTACT_MARGIN_M if kind == "ready" else env.moved_start_margin_m
            if self.config_ok(q, -1, at_goal=False, contact_margin_m=margin):
                return q
        return None

    def _start_rng(self, target: np.ndarray, q_ready: np.ndarray) -> np.random.Generator:
        """The generator of a `stowed` or `any` start: seeded by the episode's target and ready start,
        not drawn from the episode stream, so the same seed gives the same scenes and targets whatever
        the start kind (start kinds compare on paired episodes)."""
        words = np.frombuffer(np.concatenate([target, q_ready]).astype(np.float64).tobytes(), np.uint32)
        return np.random.default_rng(words.tolist())

    def goal_configuration(self, episode: Episode, rng: np.random.Generator, tries: int = 20) -> np.ndarray | None:
        """A configuration that reaches the episode's target with clearance (None if none found)."""
        tc = self.scene.conductor_index(episode.target_conductor)
        for _ in range(tries):
            if self.family == "liveline" and episode.target_conductor is not None:
                c = self.scenario.conductor(episode.target_conductor)
                approach = self._approach(episode.target_xyz, (c.p1 - c.p0) / np.linalg.norm(c.p1 - c.p0), rng)
            else:
                approach = None
            q = self._witness(episode.target_xyz, approach, tc, rng)
            if q is not None:
                return q
        return None

    def _witness(self, target: np.ndarray, approach: np.ndarray | None, tc: int, rng: np.random.Generator):
        az = np.arctan2(target[1], target[0])
        tip_idx = self.kin.n_points - 1
        if approach is not None:
            flange = target - self.scenario.tool.length_m * approach
            if np.linalg.norm(flange - SHOULDER_XYZ_M) > FLANGE_REACH_BOUND_M:
                return None
        for _ in range(6):
            seed = HOME_Q_RAD + rng.uniform(-1, 1, N_JOINTS) * np.array([0.2, 0.6, 0.6, 1.0, 0.5, 0.5])
            seed[0] = az + np.pi + rng.uniform(-0.2, 0.2)
            if approach is None:
                res = solve_point_ik(self.kin, [tip_idx], target[None], seed)
            else:
                res = solve_point_ik(self.kin, [tip_idx - 2, tip_idx], np.stack([flange, target]), seed)
            if res.converged and self.config_ok(res.q_rad, tc, at_goal=True):
                return res.q_rad
        return None

    def sample_episode(self, rng: np.random.Generator, tries: int = 60) -> tuple[Episode, np.ndarray] | None:
        """An episode and its witness configuration, or None when none was found in `tries`."""
        for _ in range(tries):
            got = self._liveline_target(rng) if self.family == "liveline" else self._paper_target(rng)
            if got is None:
                continue
            target, approach, tc_name = got
            tc = self.scene.conductor_index(tc_name)
            witness = self._witness(target, approach, tc, rng)
            if witness is None:
                continue
            q0 = self.sample_start(rng)
            if q0 is None:
                continue
            if self.start != "ready":
                q0 = self.sample_start(self._start_rng(target, q0), tries=2000, kind=self.start)
                if q0 is None:
                    continue
            return Episode(target, q0, region_of(target), tc_name), witness
        return None

    def _liveline_target(self, rng: np.random.Generator):
        env = LIVELINE
        # Any phase, as DESIGN.md's envelope has it; the witness drops the ones the arm cannot reach.
        c = self.scenario.conductors[int(rng.integers(len(self.scenario.conductors)))]
        direction = (c.p1 - c.p0) / np.linalg.norm(c.p1 - c.p0)
        mid = (c.p0 + c.p1) / 2
        s = _u(rng, env.target_along_line_m)
        target = mid + s * direction
        for o in self.scenario.obstacles:
            if o.name.startswith("insulator"):
                foot_s = float(np.dot(o.p1 - mid, direction))
                if abs(s - foot_s) < env.target_insulator_gap_m + o.radius_m:
                    return None
        return target, self._approach(target, direction, rng), c.name

    @staticmethod
    def _approach(target: np.ndarray, direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A tool direction from below, tilted toward the base in the plane across the line."""
        across = np.cross(direction, [0.0, 0.0, 1.0])
        if np.dot(across[:2], target[:2]) < 0:
            across = -across  # horizontal, across the line, away from the base
        tilt = np.deg2rad(rng.uniform(0.0, 40.0))
        skew = np.deg2rad(rng.uniform(-8.0, 8.0))
        # The tool points up and away from the base, so the flange (tip - length * approach) sits
        # below the line and nearer the base, where the arm can reach it.
        approach = np.cos(tilt) * np.array([0.0, 0.0, 1.0]) + np.sin(tilt) * across + np.sin(skew) * direction
        return approach / np.linalg.norm(approach)

    def _paper_target(self, rng: np.random.Generator):
        env = PAPER
        az = np.deg2rad(_u(rng, env.target_azimuth_deg))
        r = _u(rng, env.target_shoulder_distance_m)
        z = _u(rng, env.target_height_m)
        dz = z - SHOULDER_XYZ_M[2]
        if abs(dz) >= r:
            return None
        rho = np.sqrt(r * r - dz * dz)
        target = np.array([rho * np.cos(az), rho * np.sin(az), z])
        seg, rad = self.scene.obstacle_segments_m, self.scene.obstacle_radii_m
        from hotstick.core.geometry import point_segment_distance

        if seg.shape[0] and np.min(point_segment_distance(target, seg) - rad) < env.target_obstacle_gap_m:
            return None
        return target, None, None


def family_scene(
    family: str, rng: np.random.Generator, name: str | None = None, voltage_kv: float | None = None
) -> Scenario:
    """A fresh scene of the family (`voltage_kv` fixes the liveline voltage class)."""
    if family == "liveline":
        return liveline_scene(rng, name=name or "liveline", voltage_kv=voltage_kv)
    if family == "paper":
        return paper_scene(rng, name=name or "paper")
    raise ValueError(f"family = {family!r}: must be one of {', '.join(FAMILIES)}")


def generate(
    family: str,
    seed: int,
    n_episodes: int,
    *,
    name: str | None = None,
    voltage_kv: float | None = None,
    max_scene_tries: int = 20,
    start: str = "ready",
) -> Scenario:
    """A scenario file's content: one scene of the family with `n_episodes` proven episodes, their
    arms starting from the `start` envelope."""
    if n_episodes < 1:
        raise ValueError(f"n = {n_episodes}: a scenario needs at least one episode")
    rng = np.random.default_rng(seed)
    for _ in range(max_scene_tries):
        scene = family_scene(family, rng, name=name or f"{family}-s{seed}", voltage_kv=voltage_kv)
        sampler = EpisodeSampler(scene, family, start)
        episodes = []
        misses = 0
        while len(episodes) < n_episodes and misses < 5:
            got = sampler.sample_episode(rng)
            if got is None:
                misses += 1
                continue
            episodes.append(got[0])
        if len(episodes) == n_episodes:
            return Scenario(**{**scene.__dict__, "episodes": tuple(episodes)})
    raise RuntimeError(
        f"no {family} scene with {n_episodes} reachable episodes in {max_scene_tries} draws (seed {seed})"
    )


def envelope_dict(family: str) -> dict:
    """The family's envelope as plain data, with the start envelopes under `starts`."""
    return {**asdict(LIVELINE if family == "liveline" else PAPER), "starts": asdict(STARTS)}


__all__ = [
    "FAMILIES",
    "LIVELINE",
    "PAPER",
    "SCHEMA_ID",
    "STARTS",
    "START_KINDS",
    "EpisodeSampler",
    "family_scene",
    "generate",
]
