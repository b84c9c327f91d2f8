import numpy as np
import pytest

from hotstick.core.clearance import minimum_approach_distance_m
from hotstick.core.scenario import parse_scenario
from hotstick.sim.families import LIVELINE, PAPER, EpisodeSampler, family_scene, generate


def test_liveline_scenes_stay_in_the_envelope():
    rng = np.random.default_rng(0)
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
        names = {o.name for o in sc.obstacles}
        assert {"crossarm", "pole", "insulator_A", "insulator_B", "insulator_C"} <= names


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
