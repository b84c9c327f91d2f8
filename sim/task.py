"""`LiveLineReach`: the dm_control task every policy trains and is evaluated on.

The tool tip must reach a target while nothing touches an obstacle or a conductor it must not touch
and the conductive arm stays outside the minimum approach distance of every energized conductor.
Actions are normalized joint velocities in [-1, 1], scaled to the UR10 limits. The observation is
`core.observation`'s vector, built from the surveyed scene and (noisy) measured joints; the outcome
is judged on the true scene, whose conductors are jittered within the scenario's position
uncertainty (sim-to-real).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import mujoco as raw_mujoco
import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from hotstick.core.kinematics import Kinematics
from hotstick.core.observation import LAYOUT, N_ARM, NO_HAZARD_M, Clearances, ObservationBuilder
from hotstick.core.robot import DDQ_MAX_RAD_S2, DQ_MAX_RAD_S, N_JOINTS, RobotDescription
from hotstick.core.scenario import Episode, Scenario
from hotstick.core.scene import SceneGeometry
from hotstick.core.smoothing import JerkLimitedSmoother, SmoothStatus
from hotstick.sim.drive_plan import DrivePlan
from hotstick.sim.episodes import EpisodeSource
from hotstick.sim.mjcf import build_mjcf


class Outcome(IntEnum):
    """How an episode ended (RUNNING while it goes on). CLEARANCE counts as a collision in tables."""

    RUNNING = 0
    SUCCESS = 1
    COLLISION = 2
    CLEARANCE = 3
    INCOMPLETE = 4


@dataclass(frozen=True)
class SimToReal:
    """Randomization that makes a policy robust to the real arm and the real line."""

    obs_noise_q_rad: float = 0.002
    """Standard deviation of the noise on measured joint positions."""
    obs_noise_dq_rad_s: float = 0.02
    """Standard deviation of the noise on measured joint velocities."""
    action_delay_steps: int = 1
    """Whole control steps between a policy's output and the drives acting on it."""
    damping_scale: tuple[float, float] = (0.6, 1.5)
    """Range of the factor on every joint's viscous damping, drawn per episode."""
    friction_scale: tuple[float, float] = (0.5, 1.5)
    """Range of the factor on every joint's dry friction, drawn per episode."""
    jitter_conductors: bool = True
    """Move each conductor by up to the scenario's position_uncertainty_m (uniform in a ball)."""


NO_RANDOMIZATION = SimToReal(0.0, 0.0, 0, (1.0, 1.0), (1.0, 1.0), False)


@dataclass(frozen=True)
class RewardConfig:
    """Reward in the paper's spirit: progress, a success bonus, penalties for harm."""

    progress: float = 10.0
    """Per metre the tip comes closer to the target."""
    success: float = 10.0
    """Once, on reaching the target."""
    collision: float = 10.0
    """Once, on a contact or on entering the clearance (the episode ends)."""
    near_clearance: float = 0.2
    """Per step, times how deep into `near_band_m` beyond the MAD the arm is (0..1)."""
    near_band_m: float = 0.1
    """Band beyond the MAD (and beyond obstacles) in which the shaping penalty grows."""
    time: float = 0.01
    """Per step."""
    line_contact: float = 0.0
    """Per step in which the tool touches its target conductor without having reached the target.
    The contact is allowed (the tool is insulated and works on that conductor), but a tool pressed on
    the line elsewhere holds the arm: behind the safety layer the lag becomes a tracking stop."""


@dataclass(frozen=True)
class TaskConfig:
    """Everything that shapes an episode besides the scene."""

    control_timestep_s: float = 0.05
    """Policy period: 20 Hz, 25 physics steps of 2 ms each."""
    time_limit_s: float = 10.0
    """An episode not finished by then is incomplete (200 policy steps)."""
    success_tolerance_m: float = 0.05
    """Tip within this distance of the target is success."""
    acceleration_limited: bool = True
    """The applied velocity command changes by at most one control period of the joints' acceleration
    limits per step (what the safety layer's smoothing allows a controller to send). Without it a
    policy learns accelerations the UR10 cannot make: the paper policy trained so reached 92.5 % of 40
    episodes alone and 7.5 % with this limit (85 % collisions)."""
    jerk_limited: bool = True
    """The command reaches the joints as the controller sends it: every physics step the setpoint
    moves toward the policy's command through `core.smoothing` (Ruckig, the joints' velocity,
    acceleration and jerk limits, the safety layer's own smoother), and the drives' position loop
    follows it. With this on, `acceleration_limited` is implied. A policy trained without it meets a
    command lag it has never seen behind the safety layer: the 50 ms acceleration clip turns a
    0.2 rad/s change around in one step, the jerk limits take 0.14 s."""
    sim2real: SimToReal = field(default_factory=SimToReal)
    reward: RewardConfig = field(default_factory=RewardConfig)


def nearest_hazard_m(clear: Clearances) -> float:
    """The nearest hazard the policy can do something about: the MAD of the conductors, obstacles,
    and the ground for the links past the elbow (the shoulder and upper arm always sit near it)."""
    od = clear.obstacle_distance_m
    near_obstacle = np.where(clear.ground_distance_m[:N_ARM] <= od[:N_ARM] + 1e-12, np.inf, od[:N_ARM])
    return min(clear.min_conductor_margin_m, float(near_obstacle.min()), float(clear.ground_distance_m[2:N_ARM].min()))


class LiveLineReach(base.Task):
    """Reach a target with the tool tip, keep clearance, touch nothing."""

    def __init__(self, source: EpisodeSource, config: TaskConfig | None = None, random=None) -> None:
        super().__init__(random=random)
        # Episodes (scenes, targets, start states) come from their own stream, seeded from the task's:
        # the noise and randomization draws of an episode depend on its length, so with one stream
        # two policies evaluated with the same seed would meet different episodes after the first.
        self.episode_random = np.random.RandomState(self.random.randint(2**31 - 1))
        # And each episode's physical draws (the conductors' true offsets, damping, friction) and its
        # sensor noise from a stream of that episode's own, seeded from a third: episode k of two
        # policies on the same seed meets the same draws, and the same noise while they act alike.
        self.draws_random = np.random.RandomState(self.random.randint(2**31 - 1))
        self._draws = np.random.RandomState(0)  # replaced at each episode's start
        self.source = source
        self.config = config or TaskConfig()
        cfg = self.config.sim2real
        scale = np.repeat([cfg.obs_noise_q_rad, cfg.obs_noise_dq_rad_s], N_JOINTS)
        self._noise_scale = scale if scale.any() else None
        self._scenario: Scenario | None = None
        self._robot: RobotDescription | None = None
        self._kin: Kinematics | None = None
        self._builder: ObservationBuilder | None = None
        self._plan: DrivePlan | None = None
        self.outcome = Outcome.RUNNING
        self.hit: tuple[str, str] | None = None
        """What ended a collision episode: (robot part, what it touched, or "MAD" for the clearance)."""
        self.line_contact = False
        """The tool touched its target conductor in the last control step (allowed, see `RewardConfig.line_contact`)."""
        self.line_contact_steps = 0
        """Control steps of this episode, before the target was reached, with the tool on its target conductor."""
        self.episode: Episode | None = None

    def streams(self) -> dict[str, np.random.RandomState]:
        """The task's random streams by name, as a checkpoint keeps them: the task's own (which seeds
        the others), the episodes' and the per-episode draws'."""
        return {"task": self.random, "episodes": self.episode_random, "draws": self.draws_random}

    # -- where in the episode stream ----------------------------------------------------------------
    # Which episode comes next depends only on the episode and draw streams and the source's state,
    # never on how earlier episodes went: a run can be cut into chunks that start anywhere.
    def stream_position(self) -> dict[str, Any]:
        """Where the episode stream stands (picklable): the next episode is the same wherever
        `seek` restores this, in another task of the same seed and source, on another machine."""
        return {
            "episodes": self.episode_random.get_state(),
            "draws": self.draws_random.get_state(),
            "source": self.source.state(),
        }

    def seek(self, position: dict[str, Any]) -> None:
        """Continue the episode stream from `stream_position()`'s `position`."""
        self.episode_random.set_state(position["episodes"])
        self.draws_random.set_state(position["draws"])
        self.source.load_state(position["source"])

    def skip_episode(self) -> Scenario:
        """Draw the next episode as `initialize_episode` would, without simulating it; its scene."""
        scenario, _ = self.source.next(self.episode_random)
        self.draws_random.randint(2**31 - 1)
        return scenario

    # -- scene ----------------------------------------------------------------------------------
    def _load_scene(self, physics: mujoco.Physics, scenario: Scenario) -> None:
        physics.reload_from_xml_string(build_mjcf(scenario))
        robot = RobotDescription(tool=scenario.tool)
        if robot != self._robot:
            self._robot, self._kin = robot, Kinematics(robot)
            self._builder = None
        self.surveyed = SceneGeometry.from_scenario(scenario)
        if self._builder is None:
            self._builder = ObservationBuilder(self._kin, self.surveyed)
        self._builder.set_scene(self.surveyed)
        self._true_builder = ObservationBuilder(self._kin, self.surveyed)
        model = physics.model
        names = [model.id2name(i, "geom") or "" for i in range(model.ngeom)]
        cls = np.zeros(model.ngeom, dtype=np.int8)  # 0 ignore, 1 arm, 2 tool, 3 obstacle, 4 conductor
        arm_names = {c.name for c in robot.capsules}
        for i, n in enumerate(names):
            if n in arm_names:
                cls[i] = 1
            elif n == "tool":
                cls[i] = 2
            elif n.startswith("obstacle/") or n == "ground":
                cls[i] = 3
            elif n.startswith("conductor/"):
                cls[i] = 4
        self._geom_class = cls
        self._geom_names = names
        self._conductor_geoms = np.array([names.index(f"conductor/{c.name}") for c in scenario.conductors], int)
        self._zone_geoms = np.array(
            [names.index(f"zone/{c.name}") for c in scenario.conductors if f"zone/{c.name}" in names], int
        )
        self._tip_site = model.name2id("tip", "site")
        self._conductor_pos0 = model.geom_pos[self._conductor_geoms].copy()
        self._damping0 = model.dof_damping.copy()
        self._friction0 = model.dof_frictionloss.copy()
        self._scenario = scenario

    @property
    def scenario(self) -> Scenario | None:
        """The scenario of the current episode."""
        return self._scenario

    @property
    def kinematics(self) -> Kinematics:
        """The arm's kinematics with the current scene's tool."""
        return self._kin

    @property
    def target_conductor(self) -> int:
        """Index of the episode's target conductor in the scene's conductors (-1: none)."""
        return self._target_conductor

    def true_clearances(self, q_rad: np.ndarray) -> Clearances:
        """The clearances of configuration `q_rad` in the true scene (the conductors where this
        episode's jitter put them), which outcomes are judged on."""
        _, clear = self._true_builder.build(q_rad, np.zeros(N_JOINTS), self.episode.target_xyz, self._target_conductor)
        return clear

    # -- dm_control Task interface -----------------------------------------------------------
    def action_spec(self, physics: mujoco.Physics) -> specs.BoundedArray:
        return specs.BoundedArray((N_JOINTS,), np.float64, -1.0, 1.0, name="joint_velocity_normalized")

    def observation_spec(self, physics: mujoco.Physics) -> collections.OrderedDict:
        return collections.OrderedDict(
            observation=specs.Array((LAYOUT.size,), np.float32, name="observation"),
            outcome=specs.Array((), np.int32, name="outcome"),
            region=specs.Array((), np.int32, name="region"),
            min_conductor_margin_m=specs.Array((), np.float64, name="min_conductor_margin_m"),
            tip_distance_m=specs.Array((), np.float64, name="tip_distance_m"),
        )

    def initialize_episode(self, physics: mujoco.Physics) -> None:
        scenario, episode = self.source.next(self.episode_random)
        self._draws = draws = np.random.RandomState(self.draws_random.randint(2**31 - 1))
        if scenario is not self._scenario:
            self._load_scene(physics, scenario)
        cfg = self.config.sim2real
        model = physics.model
        offsets = np.zeros((len(scenario.conductors), 3))
        if cfg.jitter_conductors and scenario.position_uncertainty_m > 0 and len(offsets):
            d = draws.normal(size=offsets.shape)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            offsets = d * scenario.position_uncertainty_m * draws.uniform(size=(len(offsets), 1)) ** (1 / 3)
        model.geom_pos[self._conductor_geoms] = self._conductor_pos0 + offsets
        if self._zone_geoms.size:
            model.geom_pos[self._zone_geoms] = self._conductor_pos0 + offsets
        self._true_builder.set_scene(self.surveyed.shifted(offsets))
        model.dof_damping[:] = self._damping0 * draws.uniform(*cfg.damping_scale, size=N_JOINTS)
        model.dof_frictionloss[:] = self._friction0 * draws.uniform(*cfg.friction_scale, size=N_JOINTS)

        physics.named.model.site_pos["target"] = episode.target_xyz
        physics.data.qpos[:N_JOINTS] = episode.q0_rad
        physics.data.qvel[:] = 0.0
        physics.data.ctrl[:] = 0.0
        physics.forward()  # contacts and positions of the start state, not of the last episode's end
        self.episode = episode
        self._target_conductor = self.surveyed.conductor_index(episode.target_conductor)
        self._queue = collections.deque([np.zeros(N_JOINTS)] * cfg.action_delay_steps)
        self._last_command = np.zeros(N_JOINTS)
        self._last_accel = np.zeros(N_JOINTS)
        if self.config.jerk_limited:
            if not isinstance(physics, CommandedPhysics):
                raise TypeError("TaskConfig.jerk_limited needs the task's CommandedPhysics (sim.task.make_env)")
            self._smoother = JerkLimitedSmoother(physics.timestep())
            self._smoother.reset(episode.q0_rad)
        self.outcome = Outcome.RUNNING
        self.hit = None
        self.line_contact, self.line_contact_steps = False, 0
        self._reached = False
        self._reward = 0.0
        self._prev_distance = None
        self.min_margin_m = np.inf
        self.min_obstacle_m = np.inf
        self.start_clearance_m = np.inf
        """`nearest_hazard_m` of the start pose (set by the first `_evaluate`)."""
        self._evaluate(physics)
        self._prev_distance = self.tip_distance_m

    def before_step(self, action: np.ndarray, physics: mujoco.Physics) -> None:
        a = np.asarray(action, dtype=float)
        # A non-finite action is treated as "stop": the simulator never passes NaN to the drives.
        command = np.where(np.isfinite(a), np.clip(a, -1.0, 1.0), 0.0) * DQ_MAX_RAD_S
        self._queue.append(command)
        applied = self._queue.popleft()
        if self.config.jerk_limited:
            # The setpoints of this control step's physics steps toward it (one per step), followed
            # by the drives only inside this step: tools that step the physics themselves
            # (verify-safety, the layer in the loop) set the drives' input on their own.
            n = round(self.config.control_timestep_s / physics.timestep())
            status, q_plan, dq_plan = self._smoother.steps_toward(applied, n)
            if status != SmoothStatus.OK:  # cannot happen with a finite command; hold still if it does
                q_plan, dq_plan = np.repeat(self._smoother.state.q_rad[None], n, axis=0), np.zeros((n, N_JOINTS))
            if self._plan is None or self._plan.tip_site != self._tip_site:
                self._plan = DrivePlan(self._tip_site, self.config.success_tolerance_m)
            self._plan.start(q_plan, dq_plan, self.episode.target_xyz)
            physics.before_substep = self._plan
            return
        if self.config.acceleration_limited:
            step = DDQ_MAX_RAD_S2 * self.config.control_timestep_s
            applied = np.clip(applied, physics.data.ctrl - step, physics.data.ctrl + step)
        physics.data.ctrl[:] = applied
        physics.before_substep = self._watch_tip
        # The observation carries what the drives were sent, as the controller's does (its smoothed
        # setpoint velocity): with the acceleration limit that command is part of the state, and the
        # policy's own last output is not what the arm does.
        self._last_command = applied.copy()

    def _watch_tip(self, physics: mujoco.Physics) -> None:
        """Before each physics step: has the tool tip been within the success tolerance? The controller
        checks every cycle (a few ms), so a tip that passes through the tolerance between two control
        steps has reached the target there, as it would have on the arm."""
        x, t = physics.data.ptr.site_xpos[self._tip_site], self.episode.target_xyz  # raw MjData: ~1 us
        dx, dy, dz = float(x[0] - t[0]), float(x[1] - t[1]), float(x[2] - t[2])
        self._reached |= dx * dx + dy * dy + dz * dz <= self.config.success_tolerance_m**2

    def after_step(self, physics: mujoco.Physics) -> None:
        physics.before_substep = None
        if self.config.jerk_limited:
            self._reached |= self._plan.reached
            self.set_command_state(self._smoother.state.dq_rad_s, self._smoother.state.ddq_rad_s2)
        self._evaluate(physics)

    def set_command_state(self, dq_rad_s: np.ndarray, ddq_rad_s2: np.ndarray) -> None:
        """The setpoint velocity and acceleration sent last, for the next observation. The task sets
        them itself in `env.step`; a tool that steps the physics through its own command path (the
        safety layer in verify-safety and `eval --safety on`) sets them from its setpoints, as the
        controller does."""
        self._last_command = np.array(dq_rad_s, float)
        self._last_accel = np.array(ddq_rad_s2, float)

    def evaluate_step(self, physics: mujoco.Physics) -> float:
        """Outcome and reward of the control step that just ended, for tools that step the physics
        through their own command path (the safety layer in `eval --safety on`); returns the reward."""
        self._evaluate(physics)
        return float(self._reward)

    def _evaluate(self, physics: mujoco.Physics) -> None:
        """Outcome and reward from the true scene after a control step."""
        clear = self.true_clearances(physics.data.qpos[:N_JOINTS])
        self.clearances = clear
        margin = clear.min_conductor_margin_m
        self.min_margin_m = min(self.min_margin_m, margin)
        self.min_obstacle_m = min(self.min_obstacle_m, float(clear.obstacle_distance_m[:N_ARM].min()))
        d = clear.tip_xyz_m - self.episode.target_xyz
        self.tip_distance_m = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        outcome = Outcome.RUNNING
        self.line_contact = False
        if margin < 0.0:
            outcome = Outcome.CLEARANCE
            self.hit = (self._robot.capsules[int(np.argmin(clear.conductor_margin_m))].name, "MAD")
        elif self.forbidden_contact(physics):
            outcome = Outcome.COLLISION
        elif self.tip_distance_m <= self.config.success_tolerance_m or self._reached:
            outcome = Outcome.SUCCESS
        elif physics.data.time >= self.config.time_limit_s - 1e-9:
            outcome = Outcome.INCOMPLETE
        if self._prev_distance is None:
            self.outcome = outcome
            self.start_clearance_m = nearest_hazard_m(clear)
            return
        pressing = self.line_contact and outcome != Outcome.SUCCESS
        self.line_contact_steps += pressing
        rc = self.config.reward
        reward = rc.progress * (self._prev_distance - self.tip_distance_m) - rc.time
        band = rc.near_band_m
        nearest = nearest_hazard_m(clear)
        reward -= rc.near_clearance * min(1.0, max(0.0, (band - nearest) / band))
        reward -= rc.line_contact * pressing
        if outcome == Outcome.SUCCESS:
            reward += rc.success
        elif outcome in (Outcome.COLLISION, Outcome.CLEARANCE):
            reward -= rc.collision
        self._prev_distance = self.tip_distance_m
        self._reward = reward
        self.outcome = outcome

    def forbidden_contact(self, physics: mujoco.Physics) -> bool:
        """Does the robot touch anything it must not? Records the first such pair of geoms in `hit`."""
        n = physics.data.ncon
        if n == 0:
            return False
        con = physics.data.contact
        g1, g2 = con.geom1[:n], con.geom2[:n]
        c1, c2 = self._geom_class[g1], self._geom_class[g2]
        robot1, robot2 = (c1 == 1) | (c1 == 2), (c2 == 1) | (c2 == 2)
        involved = robot1 | robot2
        if not involved.any():
            return False
        # The tool may touch the conductor it works on; everything else the robot touches counts.
        if self._target_conductor >= 0:
            target_geom = self._conductor_geoms[self._target_conductor]
            allowed = ((c1 == 2) & (g2 == target_geom)) | ((c2 == 2) & (g1 == target_geom))
        else:
            allowed = np.zeros(n, bool)
        self.line_contact = bool(allowed.any())
        bad = np.flatnonzero(involved & ~allowed)
        if bad.size == 0:
            return False
        a, b = self._geom_names[g1[bad[0]]], self._geom_names[g2[bad[0]]]
        self.hit = (a, b) if c1[bad[0]] in (1, 2) else (b, a)  # the robot's part first
        return True

    def get_observation(self, physics: mujoco.Physics) -> collections.OrderedDict:
        measured = np.concatenate([physics.data.qpos[:N_JOINTS], physics.data.qvel[:N_JOINTS]])
        if self._noise_scale is not None:
            measured += self._draws.normal(size=2 * N_JOINTS) * self._noise_scale
        obs, _ = self._builder.build(
            measured[:N_JOINTS],
            measured[N_JOINTS:],
            self.episode.target_xyz,
            self._target_conductor,
            self._last_command,
            self._last_accel,
        )
        return collections.OrderedDict(
            observation=obs.astype(np.float32),
            outcome=np.array(int(self.outcome), np.int32),
            region=np.array(self.episode.region, np.int32),
            min_conductor_margin_m=np.array(min(self.min_margin_m, NO_HAZARD_M)),
            tip_distance_m=np.array(self.tip_distance_m),
        )

    def get_reward(self, physics: mujoco.Physics) -> float:
        return float(self._reward)

    def get_termination(self, physics: mujoco.Physics) -> float | None:
        if self.outcome in (Outcome.SUCCESS, Outcome.COLLISION, Outcome.CLEARANCE):
            return 0.0
        if self.outcome == Outcome.INCOMPLETE:
            return 1.0  # time limit: a truncation, the value of the state is not zero
        return None


class CommandedPhysics(mujoco.Physics):
    """MuJoCo physics with a hook before every physics step. dm_control sets the control once per
    control step and then steps the physics n times; a controller updates it every cycle."""

    before_substep = None
    """Called with the physics before each step, when set. A `DrivePlan` with its compiled kernel runs
    a whole control step's physics steps in one call."""

    def step(self, nstep: int = 1) -> None:
        if self.before_substep is None:
            super().step(nstep)
            return
        model, data = self.model.ptr, self.data.ptr
        legacy = self.legacy_step and model.opt.integrator != raw_mujoco.mjtIntegrator.mjINT_RK4
        if legacy and isinstance(self.before_substep, DrivePlan) and self.before_substep.uses_kernel:
            with self.check_invalid_state():
                self.before_substep.follow(self, nstep)  # the same steps as below, in one C call
            return
        if not legacy:
            for _ in range(nstep):
                self.before_substep(self)
                super().step(1)
            return
        # dm_control's step(1), unrolled: mj_step1 has run for the current state, so each physics step
        # is the hook, mj_step2, mj_step1 (one invalid-state check for the whole control step).
        with self.check_invalid_state():
            for _ in range(nstep):
                self.before_substep(self)
                raw_mujoco.mj_step2(model, data)
                raw_mujoco.mj_step1(model, data)


def make_env(source: EpisodeSource, config: TaskConfig | None = None, seed: int | None = None) -> control.Environment:
    """A dm_control Environment of the task (the physics is rebuilt per scene inside the task)."""
    config = config or TaskConfig()
    scenario, _ = _peek(source)
    physics = CommandedPhysics.from_xml_string(build_mjcf(scenario))
    task = LiveLineReach(source, config, random=seed)
    return control.Environment(
        physics,
        task,
        time_limit=config.time_limit_s,
        control_timestep=config.control_timestep_s,
        flat_observation=False,
    )


def _peek(source: EpisodeSource) -> tuple[Scenario, Episode | None]:
    scenario = getattr(source, "scenario", None)
    if scenario is None:
        # A family source: the task loads the first real scene on reset; any valid scene will do here.
        from hotstick.sim.episodes import default_scenario

        scenario = default_scenario(getattr(source, "family", "liveline"))
    return scenario, None


OBSERVATION_SIZE = LAYOUT.size
