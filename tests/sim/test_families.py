import numpy as np
import pytest

from hotstick.core.clearance import minimum_approach_distance_m
from hotstick.core.scenario import parse_scenario
from hotstick.sim.families import LIVELINE, PAPER, EpisodeSampler, family_scene, generate


def test_liveline_scenes_stay_in_the_envelope():
    rng = np.random.default_rng(0)
    overhangs, insulator_radii, sections = [], [], []
    for _ in range(30):
        sc = family_scene("liveline", rng)
        assert sc.voltage_kv in LIVELINE.voltages_kv
        assert sc.clearance_m == minimum_approach_distance_m(sc.voltage_kv)
        assert 0 <= sc.position_uncertainty_m <= 0.03
        assert len(sc.conductors) == 3
        mids = np.array([(c.p0 + c.p1) / 2 for c in sc.conductors])
        direction = sc.conductors[0].p1 - sc.conductors[0].p0
        yaw = np.degrees(np.arctan2(-direction[0], direction[1]))
        assert -30 <= yaw <= 30
        spacing = np.linalg.norm(np.diff(mids[:, :2], axis=0), axis=1)
        assert np.all((spacing >= 0.6 - 1e-9) & (spacing <= 0.9 + 1e-9))
        outer = mids[[0, 2], 2]
        assert np.all((outer >= 1.5) & (outer <= 2.1))
        assert 0 <= mids[1, 2] - outer[0] <= 0.25 + 1e-9
        for c in sc.conductors:
            assert 0.005 <= c.radius_m <= 0.015
        near = np.abs(np.cross(direction[:2] / np.linalg.norm(direction[:2]), -sc.conductors[0].p0[:2]))
        assert 0.4 - 1e-9 <= near <= 0.9 + 1e-9
        assert sc.clearance_m + 0.15 - 1e-9 <= sc.tool.length_m <= 1.2
        obstacles = {o.name: o for o in sc.obstacles}
        assert {"crossarm", "pole", "insulator_A", "insulator_B", "insulator_C"} <= set(obstacles)
        arm, pole = obstacles["crossarm"], obstacles["pole"]
        # The cross-arm spans the phases with an overhang of its own at each end, its section drawn.
        across = np.array([np.cos(np.radians(yaw)), np.sin(np.radians(yaw))])
        ends = np.dot(arm.center[:2], across) + np.array([-1.0, 1.0]) * arm.half_extents_m[0]
        phases = mids[:, :2] @ across
        overhang = np.array([phases[0] - ends[0], ends[1] - phases[2]])
        assert np.all((overhang >= 0.1 - 1e-9) & (overhang <= 0.5 + 1e-9)), overhang
        assert 0.07 - 1e-9 <= 2 * arm.half_extents_m[1] <= 0.15 + 1e-9
        assert 0.07 - 1e-9 <= 2 * arm.half_extents_m[2] <= 0.15 + 1e-9
        drop = outer[0] - arm.center[2]
        assert 0.1 - 1e-9 <= drop <= 0.3 + 1e-9
        # The pole stands under the cross-arm's middle, up to its underside; insulators sit on its top.
        np.testing.assert_allclose(pole.p0[:2], arm.center[:2])
        np.testing.assert_allclose(pole.p1[2], arm.center[2] - arm.half_extents_m[2])
        for phase in "ABC":
            ins = obstacles[f"insulator_{phase}"]
            assert 0.04 <= ins.radius_m <= 0.08
            np.testing.assert_allclose(ins.p0[2], arm.center[2] + arm.half_extents_m[2])
        overhangs.append(overhang)
        sections.append(2 * arm.half_extents_m[1:])
        insulator_radii.append([obstacles[f"insulator_{p}"].radius_m for p in "ABC"])
    # Drawn, not fixed: each end's overhang on its own, each insulator its own radius.
    overhangs, insulator_radii = np.array(overhangs), np.array(insulator_radii)
    assert np.ptp(overhangs[:, 0]) > 0.2 and np.ptp(overhangs[:, 1]) > 0.2
    assert not np.allclose(overhangs[:, 0], overhangs[:, 1])
    assert np.all(np.ptp(insulator_radii, axis=1) > 0)
    assert np.all(np.ptp(np.array(sections), axis=0) > 0.04)


def test_liveline_targets_are_drawn_on_every_phase_the_arm_reaches(monkeypatch):
    from collections import Counter

    # Count the phases proposed to the reach witness as well as the ones that pass it.
    proposed = Counter()
    draw = EpisodeSampler._liveline_target

    def counted(self, rng):
        got = draw(self, rng)
        if got is not None:
            proposed[got[2]] += 1
        return got

    monkeypatch.setattr(EpisodeSampler, "_liveline_target", counted)
    phases = Counter()
    for seed in range(12):
        sampler = EpisodeSampler(family_scene("liveline", np.random.default_rng(seed)), "liveline")
        rng = np.random.default_rng(100 + seed)
        for _ in range(8):
            got = sampler.sample_episode(rng)
            assert got is not None
            phases[got[0].target_conductor] += 1
    # Every phase is proposed alike; the witness keeps the ones the arm reaches with clearance.
    # Phase A is nearest and the most often reachable, B often, C mostly out of reach.
    total = sum(proposed.values())
    assert set(proposed) == {"A", "B", "C"} and all(n > 0.25 * total for n in proposed.values()), proposed
    assert phases["A"] > phases["B"] >= 12, phases


def test_no_configuration_puts_the_flange_past_the_reach_bound():
    from hotstick.core.kinematics import Kinematics
    from hotstick.core.robot import RobotDescription
    from hotstick.sim.families import FLANGE_REACH_BOUND_M, SHOULDER_XYZ_M

    kin = Kinematics(RobotDescription())  # no tool: the tip is the flange
    rng = np.random.default_rng(4)
    reach = [np.linalg.norm(kin.tip(q) - SHOULDER_XYZ_M) for q in rng.uniform(-np.pi, np.pi, (2000, 6))]
    assert max(reach) <= FLANGE_REACH_BOUND_M
    assert max(reach) > 0.8 * FLANGE_REACH_BOUND_M  # a bound, not the reach itself, but near it


def test_a_target_past_the_reach_bound_is_refused_before_inverse_kinematics(monkeypatch):
    import dataclasses

    import hotstick.sim.families as families
    from hotstick.core.scenario import Conductor

    scene = family_scene("liveline", np.random.default_rng(0))
    calls = []
    real_ik = families.solve_point_ik
    monkeypatch.setattr(families, "solve_point_ik", lambda *a, **k: calls.append(1) or real_ik(*a, **k))
    assert EpisodeSampler(scene, "liveline").sample_episode(np.random.default_rng(1), tries=5) is not None
    assert calls  # within reach, the witness is searched for
    calls.clear()
    away = np.array([3.0, 0.0, 0.0])  # every phase moved 3 m farther out: beyond the arm and the tool
    far = dataclasses.replace(
        scene, conductors=tuple(Conductor(c.name, c.p0 + away, c.p1 + away, c.radius_m) for c in scene.conductors)
    )
    assert EpisodeSampler(far, "liveline").sample_episode(np.random.default_rng(1), tries=5) is None
    assert not calls


def test_paper_scenes_stay_in_the_envelope():
    rng = np.random.default_rng(1)
    for _ in range(30):
        sc = family_scene("paper", rng)
        assert not sc.conductors and sc.tool is None
        assert PAPER.n_posts[0] <= len(sc.obstacles) <= PAPER.n_posts[1]
        for o in sc.obstacles:
            assert o.p0[2] == 0.0 and 0.6 <= o.p1[2] <= 1.4
            assert 0.45 <= np.linalg.norm(o.p0[:2]) <= 0.9
            assert abs(np.degrees(np.arctan2(o.p0[1], o.p0[0]))) <= 60


@pytest.mark.parametrize("family", ["paper", "liveline"])
def test_episodes_come_with_witnesses(family):
    rng = np.random.default_rng(2)
    sampler = EpisodeSampler(family_scene(family, rng), family)
    for _ in range(10):
        ep, witness = sampler.sample_episode(rng)
        tip = sampler.kin.tip(witness)
        assert np.linalg.norm(tip - ep.target_xyz) < 1e-3
        tc = sampler.scene.conductor_index(ep.target_conductor)
        assert sampler.config_ok(witness, tc, at_goal=True)
        assert sampler.config_ok(ep.q0_rad, -1, at_goal=False)
        if family == "paper":
            r = np.linalg.norm(ep.target_xyz - [0, 0, 0.1273])
            assert 0.35 <= r <= 1.2 and 0.1 <= ep.target_xyz[2] <= 1.4


def test_generation_is_deterministic_and_valid():
    a = generate("liveline", 5, 4)
    b = generate("liveline", 5, 4)
    assert a.to_dict() == b.to_dict()
    parse_scenario(a.to_dict())  # what it writes passes the validator
    assert generate("liveline", 6, 4).to_dict() != a.to_dict()


@pytest.mark.parametrize("family", ["paper", "liveline"])
def test_each_start_kind_is_drawn_inside_its_envelope_free_of_contact_and_clearance(family):
    from hotstick.sim.families import STARTS

    rng = np.random.default_rng(7)
    sampler = EpisodeSampler(family_scene(family, rng), family)
    for kind in ("ready", "stowed", "any"):
        q = sampler.sample_start(rng, tries=2000, kind=kind)
        assert q is not None, kind
        margin = 0.02 if kind == "ready" else STARTS.moved_start_margin_m
        assert sampler.config_ok(q, -1, at_goal=False, contact_margin_m=margin)
        if kind == "ready":
            assert np.all(np.abs(q - np.array(STARTS.ready_centre_rad)) <= np.array(STARTS.ready_spread_rad))
        elif kind == "stowed":
            assert abs(q[0]) <= STARTS.stowed_base_yaw_rad[1]  # within 70 deg of facing -x
            assert STARTS.stowed_elbow_rad[0] <= q[2] <= STARTS.stowed_elbow_rad[1]  # folded
        else:
            assert np.all(np.abs(q) <= 2 * np.pi)


def test_any_start_lies_where_a_collision_free_motion_leads_to_the_ready_pose():
    from hotstick.core.robot import wound_past_a_fold

    rng = np.random.default_rng(3)
    sampler = EpisodeSampler(family_scene("paper", rng), "paper")
    starts = np.array([sampler.sample_start(rng, tries=2000, kind="any") for _ in range(40)])
    assert all(wound_past_a_fold(q) is None for q in starts)
    # The elbow at pi/2 has copies on both sides of the fold at -pi; past +pi it has none.
    assert starts[:, 2].max() < np.pi and starts[:, 2].min() < -np.pi < starts[:, 2].max()
    # Wrist 1 at -pi/2 has copies on both sides of its fold at pi/2; below -3 pi/2 it has none.
    assert starts[:, 3].min() > -1.5 * np.pi and starts[:, 3].min() < np.pi / 2 < starts[:, 3].max()


def test_the_same_seed_gives_the_same_scenes_and_targets_for_every_start_kind():
    from hotstick.sim.episodes import FamilyEpisodes

    draws = {}
    for kind in ("ready", "stowed", "any"):
        src = FamilyEpisodes("liveline", start=kind)
        draws[kind] = [src.next(np.random.RandomState(s)) for s in range(3)]
    for k in range(3):
        targets = {tuple(np.round(draws[kind][k][1].target_xyz, 12)) for kind in draws}
        assert len(targets) == 1
        assert not np.allclose(draws["ready"][k][1].q0_rad, draws["stowed"][k][1].q0_rad)
