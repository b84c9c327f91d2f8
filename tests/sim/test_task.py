import dataclasses

import numpy as np
import pytest

from hotstick.core.observation import LAYOUT, SLICES
from hotstick.core.robot import HOME_Q_RAD
from hotstick.sim.drive_plan import DrivePlan
from hotstick.sim.episodes import FixedEpisode, ListedEpisodes, RandomTargets, default_scenario, episode_source
from hotstick.sim.scripted import ScriptedReach
from hotstick.sim.task import NO_RANDOMIZATION, Outcome, TaskConfig, make_env


def _run(env, policy, seed_actions=0):
    ts = env.reset()
    obs = [ts.observation["observation"]]
    rewards = []
    while not ts.last():
        ts = env.step(policy(ts.observation["observation"]))
        obs.append(ts.observation["observation"])
        rewards.append(ts.reward)
    return ts, np.array(obs), np.array(rewards)


def test_specs_and_finite_observations():
    env = make_env(episode_source("liveline", "random"), seed=0)
    spec = env.action_spec()
    assert spec.shape == (6,) and np.all(spec.minimum == -1) and np.all(spec.maximum == 1)
    assert env.observation_spec()["observation"].shape == (LAYOUT.size,)
    rng = np.random.default_rng(0)
    _, obs, rewards = _run(env, lambda o: rng.uniform(-1, 1, 6))
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rewards))
    assert obs.dtype == np.float32


def test_same_seed_same_episode_and_reset_randomizes():
    def rollout(seed):
        env = make_env(episode_source("paper", "random"), seed=seed)
        rng = np.random.default_rng(1)
        return _run(env, lambda o: rng.uniform(-0.5, 0.5, 6))[1]

    a, b, c = rollout(3), rollout(3), rollout(4)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.allclose(a, c)

    env = make_env(episode_source("liveline", "random"), seed=0)
    starts = [env.reset().observation["observation"][SLICES["tip_to_target_m"]] for _ in range(4)]
    assert len({tuple(np.round(s, 6)) for s in starts}) == 4


def test_the_episodes_of_a_seed_do_not_depend_on_the_policy():
    # Two policies, episodes of different lengths (so different numbers of noise draws): the same
    # seed must still give the same sequence of episodes, or evaluations could not be compared.
    def episodes(policy, n=4):
        env = make_env(episode_source("paper", "random"), seed=11)
        out = []
        for _ in range(n):
            ts = env.reset()
            out.append((env.task.episode.region, tuple(np.round(env.task.episode.target_xyz, 9))))
            while not ts.last():
                ts = env.step(policy(ts.observation["observation"]))
        return out

    rng = np.random.default_rng(0)
    assert episodes(lambda o: np.zeros(6)) == episodes(lambda o: rng.uniform(-1, 1, 6))


def test_each_episode_meets_the_same_physical_draws_whatever_ran_before():
    # The conductors' true offsets, damping, friction and the sensor noise of episode k must not
    # depend on how long episodes 0..k-1 ran, or two policies on one seed are not compared fairly.
    def second_episode(steps_in_first: int):
        env = make_env(episode_source("liveline", "random"), seed=5)
        env.reset()
        for _ in range(steps_in_first):
            env.step(np.zeros(6))
        ts = env.reset()
        m = env.physics.model
        return (
            m.geom_pos[env.task._conductor_geoms].copy(),
            m.dof_damping.copy(),
            m.dof_frictionloss.copy(),
            ts.observation["observation"].copy(),  # holds the sensor noise of the first reading
        )

    short, long = second_episode(2), second_episode(15)
    for a, b in zip(short, long):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(second_episode(2)[1], _first_damping(seed=5))  # and they do vary by episode


def _first_damping(seed: int) -> np.ndarray:
    env = make_env(episode_source("liveline", "random"), seed=seed)
    env.reset()
    return env.physics.model.dof_damping.copy()


def test_scripted_reach_succeeds_on_shipped_episodes():
    sc = default_scenario("liveline")
    for k in (0, 1, 4):  # episodes that start in the ready envelope (episode 2 starts stowed)
        env = make_env(FixedEpisode(sc, k), seed=k)
        ts = env.reset()
        policy = ScriptedReach(sc, env.task.episode, seed=0)
        while not ts.last():
            ts = env.step(policy(ts.observation["observation"]))
        assert Outcome(int(ts.observation["outcome"])) == Outcome.SUCCESS
        assert ts.discount == 0.0  # termination, not truncation
        assert float(ts.observation["tip_distance_m"]) <= 0.05


def test_driving_the_arm_into_the_ground_is_a_collision():
    env = make_env(FixedEpisode(default_scenario("paper"), 0), TaskConfig(sim2real=NO_RANDOMIZATION), seed=0)
    ts = env.reset()
    down = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])  # shoulder lift: the arm falls forward to the ground
    while not ts.last():
        ts = env.step(down)
    assert Outcome(int(ts.observation["outcome"])) in (Outcome.COLLISION,)
    assert ts.reward < -5
    part, touched = env.task.hit  # what ended it, robot part first (falling forward, a post comes first)
    assert part in {c.name for c in env.task._robot.capsules}
    assert touched == "ground" or touched.startswith("obstacle/")
    names = env.task._geom_names
    data = env.physics.data
    touching = {frozenset((names[c.geom1], names[c.geom2])) for c in data.contact[: data.ncon]}
    assert frozenset((part, touched)) in touching  # the pair named is a real contact of the last state
    env.reset()
    assert env.task.hit is None  # a new episode starts clean


def test_entering_the_clearance_ends_the_episode():
    from hotstick.core.scenario import parse_scenario

    sc = default_scenario("liveline")
    # The same scene with the line lowered by 0.7 m: the folded start pose is inside the MAD.
    raw = sc.to_dict()
    for c in raw["conductors"]:
        c["p0"][2] -= 0.7
        c["p1"][2] -= 0.7
    raw["obstacles"] = []
    raw["episodes"] = [dict(raw["episodes"][0], q0_rad=list(HOME_Q_RAD))]
    low = parse_scenario(raw)
    env = make_env(FixedEpisode(low, 0), TaskConfig(sim2real=NO_RANDOMIZATION), seed=0)
    env.reset()
    ts = env.step(np.zeros(6))
    assert Outcome(int(ts.observation["outcome"])) == Outcome.CLEARANCE
    assert float(ts.observation["min_conductor_margin_m"]) < 0
    assert env.task.hit[1] == "MAD" and env.task.hit[0] in {c.name for c in env.task._robot.capsules}
    assert ts.last() and ts.discount == 0.0


def test_conductor_jitter_stays_within_the_uncertainty():
    sc = default_scenario("liveline")
    env = make_env(ListedEpisodes(sc), seed=0)
    names = [f"conductor/{c.name}" for c in sc.conductors]
    for _ in range(10):
        env.reset()
        for name, c in zip(names, sc.conductors):
            pos = env.physics.named.model.geom_pos[name]
            assert np.linalg.norm(pos - (c.p0 + c.p1) / 2) <= sc.position_uncertainty_m + 1e-9


def test_action_delay_of_one_step():
    sim2real = NO_RANDOMIZATION.__class__(**{**NO_RANDOMIZATION.__dict__, "action_delay_steps": 1})
    cfg = TaskConfig(sim2real=sim2real, jerk_limited=False)
    env = make_env(FixedEpisode(default_scenario("paper"), 0), cfg, seed=0)
    env.reset()
    env.step(np.full(6, 0.5))
    assert np.allclose(env.physics.data.ctrl, 0.0)  # the first command is still in flight
    env.step(np.zeros(6))
    assert np.all(env.physics.data.ctrl > 0)


def test_applied_command_is_acceleration_limited():
    from hotstick.core.robot import DDQ_MAX_RAD_S2, DQ_MAX_RAD_S

    cfg = TaskConfig(sim2real=NO_RANDOMIZATION, jerk_limited=False)
    env = make_env(FixedEpisode(default_scenario("paper"), 0), cfg, seed=0)
    env.reset()
    step = DDQ_MAX_RAD_S2 * env.task.config.control_timestep_s
    for k in range(1, 4):  # full speed asked at once: the command ramps at the acceleration limit
        env.step(np.ones(6))
        assert np.allclose(env.physics.data.ctrl, np.minimum(k * step, DQ_MAX_RAD_S))
    free = make_env(
        FixedEpisode(default_scenario("paper"), 0),
        TaskConfig(sim2real=NO_RANDOMIZATION, acceleration_limited=False, jerk_limited=False),
        seed=0,
    )
    free.reset()
    free.step(np.ones(6))
    assert np.allclose(free.physics.data.ctrl, DQ_MAX_RAD_S)


def test_observation_carries_the_command_sent_to_the_drives():
    from hotstick.core.observation import SLICES
    from hotstick.core.robot import DQ_MAX_RAD_S

    env = make_env(FixedEpisode(default_scenario("paper"), 0), TaskConfig(sim2real=NO_RANDOMIZATION), seed=0)
    env.reset()
    for _ in range(3):
        ts = env.step(np.ones(6))
        sent = ts.observation["observation"][SLICES["last_command_rad_s"]]
        # The smoothed setpoint velocity the drives run, not the policy's full-speed request.
        np.testing.assert_allclose(sent, env.task._smoother.state.dq_rad_s, atol=1e-6)
        assert np.all(sent < 0.5 * DQ_MAX_RAD_S)
        # ... and its acceleration: at the same speed a joint may be speeding up or braking.
        accel = ts.observation["observation"][SLICES["setpoint_accel_rad_s2"]]
        np.testing.assert_allclose(accel, env.task._smoother.state.ddq_rad_s2, atol=1e-5)
        assert np.all(accel > 0.1)  # still speeding up toward the full-speed request
    for _ in range(3):  # reversed: within 0.15 s of the jerk limit every joint is braking
        ts = env.step(-np.ones(6))
    assert np.all(ts.observation["observation"][SLICES["setpoint_accel_rad_s2"]] < 0.0)
    ts = env.reset()
    assert not ts.observation["observation"][SLICES["setpoint_accel_rad_s2"]].any()  # at rest: zero


def test_commands_reach_the_joints_jerk_limited():
    # Every physics step the setpoint moves toward the command as the controller's smoother moves it,
    # and the joints follow it through the drives' position loop.
    from hotstick.core.robot import DDDQ_MAX_RAD_S3, DDQ_MAX_RAD_S2, DQ_MAX_RAD_S
    from hotstick.core.smoothing import JerkLimitedSmoother

    env = make_env(FixedEpisode(default_scenario("paper"), 0), TaskConfig(sim2real=NO_RANDOMIZATION), seed=0)
    env.reset()
    dt = env.physics.timestep()
    ref = JerkLimitedSmoother(dt)
    ref.reset(env.physics.data.qpos[:6].copy())
    sub = round(env.task.config.control_timestep_s / dt)
    velocities = []
    for _ in range(4):
        env.step(np.ones(6))
        for _ in range(sub):
            sp = ref.step(DQ_MAX_RAD_S)[1]
        np.testing.assert_allclose(env.task._smoother.state.dq_rad_s, sp.dq_rad_s, atol=1e-9)
        velocities.append(env.physics.data.qvel[:6].copy())
    # After 50 ms from rest the jerk limit allows at most j t^2 / 2; the acceleration clip alone gave
    # a full 50 ms of the acceleration limit at once (4x more on every joint).
    t = env.task.config.control_timestep_s
    assert np.all(sp.ddq_rad_s2 <= DDQ_MAX_RAD_S2 + 1e-9)
    first = np.abs(velocities[0])
    assert np.all(first <= 0.5 * DDDQ_MAX_RAD_S3 * t * t * 1.5)
    assert np.all(first < 0.5 * DDQ_MAX_RAD_S2 * t)
    np.testing.assert_allclose(velocities[-1], sp.dq_rad_s, atol=0.05 * DQ_MAX_RAD_S.max())
    # The hook is active only inside the task's own steps: a tool stepping the physics sets the input.
    assert env.physics.before_substep is None


def test_nan_action_stops_the_drives():
    env = make_env(FixedEpisode(default_scenario("paper"), 0), TaskConfig(sim2real=NO_RANDOMIZATION), seed=0)
    env.reset()
    env.step(np.full(6, np.nan))
    np.testing.assert_allclose(env.task._smoother.state.dq_rad_s, 0.0)  # the setpoints stay at rest


@pytest.mark.parametrize("mode", ["single", "random", "episodes"])
def test_modes(mode):
    src = episode_source("paper", mode)
    env = make_env(src, seed=0)
    targets = set()
    for _ in range(3):
        env.reset()
        targets.add(tuple(env.task.episode.target_xyz))
    assert (len(targets) == 1) == (mode == "single")


def test_random_targets_in_a_fixed_scene():
    sc = default_scenario("liveline")
    src = RandomTargets(sc)
    rng = np.random.RandomState(0)
    for _ in range(3):
        scene, ep = src.next(rng)
        assert scene is sc
        assert ep.target_conductor in {c.name for c in sc.conductors}


@pytest.mark.parametrize("jerk_limited", [True, False])
def test_a_tip_passing_through_the_target_between_control_steps_reaches_it(jerk_limited, monkeypatch):
    # The controller checks the target every cycle; the task checks it every physics step. A target
    # put on the tip's path mid-way through a fast control step, farther than the tolerance from where
    # the tip is at every control step's end, is reached.
    cfg = TaskConfig(sim2real=NO_RANDOMIZATION, success_tolerance_m=0.02, jerk_limited=jerk_limited)
    action = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # the elbow at full speed: ~9 cm per step by the tenth
    env = make_env(FixedEpisode(default_scenario("paper"), 0), cfg, seed=0)
    env.reset()
    task, path = env.task, []
    if jerk_limited:
        # The path from the drive plan's Python hook, one call per physics step; the second run
        # below takes the compiled loop, which gives the same bits (tests/sim/test_drive_plan.py).
        hook = DrivePlan.__call__

        def recording(plan, ph):
            path.append(ph.data.site_xpos[task._tip_site].copy())
            hook(plan, ph)

        monkeypatch.setattr(DrivePlan, "uses_kernel", property(lambda plan: False))
        monkeypatch.setattr(DrivePlan, "__call__", recording)
    else:
        watch = task._watch_tip
        task._watch_tip = lambda ph: (path.append(ph.data.site_xpos[task._tip_site].copy()), watch(ph))
    ends = []
    for _ in range(10):
        assert env.step(action).observation["outcome"] == Outcome.RUNNING
        ends.append(env.physics.named.data.site_xpos["tip"].copy())
    monkeypatch.undo()
    n = len(path) // 10
    mid = path[-n // 2]  # half-way through the last control step
    assert min(np.linalg.norm(e - mid) for e in ends) > 0.03  # no control step ends near it

    env2 = make_env(FixedEpisode(default_scenario("paper"), 0), cfg, seed=0)
    env2.reset()
    env2.task.episode = dataclasses.replace(env2.task.episode, target_xyz=mid)
    outcomes = [int(env2.step(action).observation["outcome"]) for _ in range(10)]
    assert outcomes == [Outcome.RUNNING] * 9 + [Outcome.SUCCESS]
    assert env2.task.tip_distance_m > 0.03  # the end of the step is not where it was reached


def pressing_episode():
    """The liveline scene with its target moved 0.3 m along its conductor, and the scripted reach to
    the original target: the tool comes up against the same line 0.3 m short of the target (also used
    by tests/learn/test_evaluate.py and tests/sim/test_can_arm.py)."""
    sc = default_scenario("liveline")
    ep = sc.episodes[0]
    c = sc.conductor(ep.target_conductor)
    along = (c.p1 - c.p0) / np.linalg.norm(c.p1 - c.p0)
    moved = dataclasses.replace(ep, target_xyz=ep.target_xyz + 0.3 * along)
    return dataclasses.replace(sc, episodes=(moved,)), ScriptedReach(sc, ep, seed=0)


def test_the_tool_on_its_line_short_of_the_target_is_counted_and_costs_what_the_reward_says():
    from hotstick.sim.task import RewardConfig

    scenario, reach = pressing_episode()
    runs = {}
    for weight in (0.0, 1.5):
        config = TaskConfig(sim2real=NO_RANDOMIZATION, reward=RewardConfig(line_contact=weight))
        env = make_env(FixedEpisode(scenario, 0), config, seed=0)
        ts, rewards, pressing = env.reset(), [], []
        for _ in range(100):
            ts = env.step(reach(ts.observation["observation"]))
            rewards.append(ts.reward)
            pressing.append(env.task.line_contact)
        assert Outcome(int(ts.observation["outcome"])) == Outcome.RUNNING  # allowed: no collision
        runs[weight] = (np.array(rewards), np.array(pressing), env.task.line_contact_steps)
    (r0, p0, n0), (r1, p1, n1) = runs[0.0], runs[1.5]
    np.testing.assert_array_equal(p0, p1)  # the same motion, whatever the weight
    assert 20 < n0 == n1 == p0.sum() < 100  # the tool reaches the line and stays on it
    np.testing.assert_allclose(r0 - r1, 1.5 * p0, atol=1e-9)  # the weight per step on the line, nothing else
    env.reset()
    assert env.task.line_contact_steps == 0 and not env.task.line_contact


def test_the_start_clearance_is_the_start_poses_and_stays_so():
    env = make_env(FixedEpisode(default_scenario("paper"), 0), TaskConfig(sim2real=NO_RANDOMIZATION), seed=0)
    obs = env.reset().observation["observation"]
    start = env.task.start_clearance_m
    # The arm past the elbow against posts and ground, as the observation sees it, is among what it watches.
    assert 0.0 < start <= float(obs[SLICES["obstacle_distance_m"]][2:7].min()) + 1e-9
    down = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])  # the arm falls forward onto a post
    ts = env.step(down)
    while not ts.last():
        ts = env.step(down)
    assert env.task.outcome == Outcome.COLLISION and env.task.start_clearance_m == start
