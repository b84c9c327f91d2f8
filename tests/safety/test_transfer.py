"""The planned transfer from a start outside the ready envelope: refusals, the plan, its following."""

import itertools

import numpy as np
import pytest

from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import DQ_MAX_RAD_S, RobotDescription
from hotstick.core.scene import SceneGeometry
from hotstick.safety.filter import SafetyConfig, filter_rows
from hotstick.safety.transfer import (
    READY_Q_RAD,
    READY_SPREAD_RAD,
    JointSpacePlanner,
    PlanStatus,
    Transfer,
    in_ready_envelope,
    policy_view,
    ready_copy_near,
    revolutions_from_ready,
    start_problem,
    wound_past_a_fold,
)
from hotstick.sim.episodes import default_scenario
from hotstick.sim.families import EpisodeSampler

from .held_out import held_out_scene, stored_starts

SCENARIO = default_scenario("liveline")


@pytest.fixture(scope="module")
def planner():
    kin = Kinematics(RobotDescription(tool=SCENARIO.tool))
    scene = SceneGeometry.from_scenario(SCENARIO)
    rows = filter_rows(kin, scene, SCENARIO.position_uncertainty_m, scene.conductor_index("A"), SafetyConfig())
    return JointSpacePlanner(rows)


def _stowed(n: int, seed: int = 0) -> list[np.ndarray]:
    sampler = EpisodeSampler(SCENARIO, "liveline", "stowed")
    rng = np.random.default_rng(seed)
    return [sampler.sample_start(rng, tries=2000, kind="stowed") for _ in range(n)]


def test_a_start_in_contact_or_outside_the_range_is_refused_by_name(planner):
    q = READY_Q_RAD.copy()
    q[1] = 0.3  # the upper arm pointing down: the elbow in the ground
    problem = start_problem(planner.rows, q)
    assert problem is not None and "ground" in problem and "in contact" in problem
    q = READY_Q_RAD.copy()
    q[3] = 7.0
    assert start_problem(planner.rows, q).startswith("wrist_1 = 7.000 rad: outside the joint range")
    assert start_problem(planner.rows, np.full(6, np.nan)).startswith("q0_rad = ")
    assert start_problem(planner.rows, _stowed(1)[0]) is None


def test_a_ready_start_needs_no_transfer_and_the_policy_sees_it_unchanged(planner):
    q = READY_Q_RAD + 0.9 * READY_SPREAD_RAD
    plan = planner.plan(q)
    assert plan.status == PlanStatus.IN_ENVELOPE and plan.ok
    none = revolutions_from_ready(q)
    np.testing.assert_array_equal(policy_view(q, none), q)  # bit for bit: nothing the policy knew changes
    # Later in the episode a joint more than pi from the ready pose is still shown as measured: the
    # policy was trained so.
    far = q + np.array([3.5, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(policy_view(far, none), far)
    turned = q.copy()
    turned[5] += 2 * np.pi  # wrist 3 a revolution on: the same arm
    assert in_ready_envelope(turned)
    np.testing.assert_allclose(policy_view(turned, revolutions_from_ready(turned)), q, atol=1e-12)


def test_the_handoff_copy_stays_on_the_elbow_and_wrists_side_of_their_folds():
    q = READY_Q_RAD.copy()
    q[4] = -2.4  # wrist 2 on the other side of 0, inside (-pi, pi): its copy is the ready one
    assert ready_copy_near(q)[4] == READY_Q_RAD[4]
    q[4] = -4.0  # between -3pi and -pi: the copy a revolution down
    assert ready_copy_near(q)[4] == pytest.approx(READY_Q_RAD[4] - 2 * np.pi)
    q[4] = 4.0  # between pi and 3pi: no copy inside the joint range
    assert wound_past_a_fold(q) is not None and wound_past_a_fold(READY_Q_RAD) is None


def _self_slack(planner, q: np.ndarray) -> float:
    """The smallest margin over the filter's requirement of the rows between the arm's own links."""
    d, _ = planner.rows.evaluate(q)
    own = planner.rows.is_self_row & planner.rows.active
    return float(np.min((d - planner.rows.d_min)[own]))


def test_wrist_1_folds_at_half_pi_whatever_wrist_2_does(planner):
    # Wrist 3 folds back onto the forearm: at wrist 1 = pi/2 no wrist 2 keeps the filter's distance
    # between the arm's own links, in any posture of the shoulder and elbow; at the ready pose's
    # wrist 1 some wrist 2 does. So wrist 1 cannot turn through pi/2 + 2 pi k.
    wrist_2 = np.linspace(-np.pi, np.pi, 181)
    for shoulder, elbow in ((-np.pi / 2, 0.5), (-1.0, 1.5), (-2.0, -1.2)):
        q = READY_Q_RAD.copy()
        q[1], q[2] = shoulder, elbow
        folded = [_self_slack(planner, np.r_[q[:3], np.pi / 2, w2, 0.0]) for w2 in wrist_2]
        open_ = [_self_slack(planner, np.r_[q[:3], -np.pi / 2, w2, 0.0]) for w2 in wrist_2]
        assert max(folded) < 0.0 < max(open_)


def test_a_start_with_wrist_1_past_its_fold_is_refused(planner):
    q = READY_Q_RAD.copy()
    q[3] = -6.0  # between the folds at -7 pi/2 and -3 pi/2: their ready copy (-5 pi/2) is past the limit
    assert "wrist_1" in wound_past_a_fold(q)
    assert start_problem(planner.rows, q) is None and planner.plan(q).status == PlanStatus.WOUND
    q[3] = -4.0  # between the folds at -3 pi/2 and pi/2, as the ready pose is
    assert wound_past_a_fold(q) is None and ready_copy_near(q)[3] == READY_Q_RAD[3]
    q[3] = 4.0  # past the fold at pi/2: the copy a revolution up
    assert wound_past_a_fold(q) is None and ready_copy_near(q)[3] == pytest.approx(READY_Q_RAD[3] + 2 * np.pi)


def test_the_shoulder_folds_at_half_pi_the_upper_arm_in_the_ground(planner):
    ground = [i for i in range(len(planner.rows.d_min)) if planner.rows.names[i] == "upper_arm / ground"]
    for elbow, wrist_1 in itertools.product(np.linspace(-np.pi, np.pi, 9), np.linspace(-np.pi, np.pi, 5)):
        q = READY_Q_RAD.copy()
        q[1], q[2], q[3] = np.pi / 2, elbow, wrist_1
        d, _ = planner.rows.evaluate(q)
        assert d[ground[0]] < planner.rows.d_min[ground[0]]
    q = READY_Q_RAD.copy()
    q[1] = -6.2  # the upper arm level, a revolution below the copies of the ready pose's: past the fold
    assert "shoulder_lift" in wound_past_a_fold(q)


def test_stowed_starts_get_a_clear_path_into_the_ready_envelope(planner):
    plans = [planner.plan(q) for q in _stowed(6, seed=1)]
    assert sum(p.status == PlanStatus.OK for p in plans) >= 5
    for p in plans:
        if p.status != PlanStatus.OK:
            continue
        assert in_ready_envelope(p.waypoints_rad[-1])
        # Every segment clear, checked again at a finer step than the planner's own.
        planner._need = planner._needs_between(p.waypoints_rad[0], p.waypoints_rad[-1])
        for a, b in zip(p.waypoints_rad[:-1], p.waypoints_rad[1:], strict=True):
            for f in np.linspace(0, 1, 40):
                d = planner._distances(a + f * (b - a))
                assert np.all(d >= planner._need - 1e-9)


def test_the_follower_reaches_the_handoff_at_its_speed_and_then_hands_over(planner):
    plan = next(p for p in (planner.plan(q) for q in _stowed(4, seed=2)) if p.status == PlanStatus.OK)
    follow = Transfer(plan)
    q = plan.waypoints_rad[0].copy()
    dt, steps = 0.01, 0
    while (v := follow.command(q)) is not None:
        assert np.all(np.abs(v) <= follow.cfg.speed_fraction * DQ_MAX_RAD_S + 1e-9)
        q = q + v * dt  # an arm that follows its command exactly
        steps += 1
        assert steps < 10_000
    assert np.max(np.abs(q - plan.waypoints_rad[-1])) < follow.cfg.arrive_rad
    assert follow.command(q) is None and follow.done


def test_where_no_path_keeps_the_full_extra_a_narrower_one_the_filter_allows_is_taken():
    # Episode 90 of the paper family's held-out stream with stowed starts: two posts leave no passage
    # into the ready envelope that keeps 30 mm beyond the filter's requirements; 10 mm does.
    from hotstick.safety.transfer import TransferConfig
    from hotstick.sim.episodes import FamilyEpisodes
    from hotstick.sim.task import make_env

    env = make_env(FamilyEpisodes("paper", start="stowed"), seed=30000)
    for _ in range(90):
        env.task.skip_episode()
    env.reset()
    task = env.task
    rows = filter_rows(
        task.kinematics, task.surveyed, task.scenario.position_uncertainty_m, task.target_conductor, SafetyConfig()
    )
    q0 = task.episode.q0_rad
    assert JointSpacePlanner(rows, TransferConfig(fallback_extras_m=())).plan(q0).status == PlanStatus.NO_PATH
    plan = JointSpacePlanner(rows).plan(q0)
    assert plan.status == PlanStatus.OK and in_ready_envelope(plan.waypoints_rad[-1])

    def distances(q):
        d, jac = rows.evaluate(q)
        return np.where(rows.active & (np.abs(jac).max(axis=1) > 1e-9), d, np.inf)

    # Along the whole path every row keeps the filter's requirement (or, tighter at an end, that end's).
    ends = np.minimum(distances(plan.waypoints_rad[0]), distances(plan.waypoints_rad[-1])) - 1e-4
    need = np.minimum(rows.d_min, ends)
    for a, b in itertools.pairwise(plan.waypoints_rad):
        for f in np.linspace(0, 1, 40):
            assert np.all(distances(a + f * (b - a)) >= need - 1e-9)


STOWED = stored_starts("stowed_starts")


@pytest.mark.parametrize("case", STOWED, ids=lambda c: f"episode{c['episode']}")
def test_a_transfer_keeps_the_tool_off_its_target_line(case):
    # Held-out stowed liveline starts whose transfers, planned to the filter's touching requirement
    # for the tool's own line, laid the tool on it between checks; the line held it there, the
    # follower pressed on, and the episode ran out. A transfer keeps the tool off its target as off
    # any other conductor.
    h = held_out_scene(case["scenario"], case["target_conductor"])
    rows = filter_rows(h.kinematics, h.scene, h.scenario.position_uncertainty_m, h.target_conductor, SafetyConfig())
    plan = JointSpacePlanner(rows).plan(np.array(case["q0_rad"]))
    assert plan.status == PlanStatus.OK
    assert rows.target_row >= 0 and rows.tool_off_conductor_m > rows.d_min[rows.target_row]
    for a, b in itertools.pairwise(plan.waypoints_rad):
        for f in np.linspace(0, 1, 80):
            d = rows.evaluate(a + f * (b - a))[0][rows.target_row]
            assert d >= rows.tool_off_conductor_m


def _two_posts_planner() -> tuple[JointSpacePlanner, np.ndarray]:
    """Two posts beside the ready envelope (tests/safety/narrow_handoff_starts.json, a held-out scene of
    the independent generator): only a narrow corner of the envelope keeps the filter's requirements,
    and the start lies just outside the envelope on the shoulder."""
    (case,) = stored_starts("narrow_handoff_starts")
    held = held_out_scene(case["scenario"], case["target_conductor"])
    rows = filter_rows(
        held.kinematics, held.scene, held.scenario.position_uncertainty_m, held.target_conductor, SafetyConfig()
    )
    return JointSpacePlanner(rows), np.array(case["q0_rad"])


def test_a_handoff_in_a_narrow_clear_corner_of_the_envelope_is_found_by_climbing():
    planner, q0 = _two_posts_planner()
    assert not in_ready_envelope(q0) and start_problem(planner.rows, q0) is None
    centre = ready_copy_near(q0)
    cfg = planner.cfg  # the planner's own draws of the envelope, as `handoff_pose` makes them
    draws = np.random.default_rng(cfg.seed).uniform(-1.0, 1.0, (cfg.handoff_tries, 6)) * READY_SPREAD_RAD
    assert max(planner._slack(centre + u) for u in [np.zeros(6), *draws]) <= 0.0  # none is clear
    plan = planner.plan(q0)
    assert plan.status == PlanStatus.OK
    handoff = plan.waypoints_rad[-1]
    assert in_ready_envelope(handoff) and planner._slack(handoff) > 0.0
    np.testing.assert_array_equal(planner.plan(q0).waypoints_rad, plan.waypoints_rad)  # deterministic
