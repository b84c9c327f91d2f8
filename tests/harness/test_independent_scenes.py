"""The second generator: scenes inside DESIGN.md's envelopes, drawn without sim/families.py, whose
targets have witnesses and whose starts are clear as the simulator and the contract judge them."""

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from hotstick.core.clearance import minimum_approach_distance_m
from hotstick.core.robot import HOME_Q_RAD, wound_past_a_fold
from hotstick.core.scenario import parse_scenario
from hotstick.harness import independent_scenes as ind


def test_it_shares_no_code_with_the_families_generator():
    tree = ast.parse(Path(ind.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not any("families" in m or m.endswith("sim.episodes") for m in imported), imported


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_liveline_scenes_are_inside_the_envelope(seed):
    sc = ind.generate("liveline", seed, 3)
    assert sc.voltage_kv in (10.0, 20.0, 35.0) and sc.clearance_m == minimum_approach_distance_m(sc.voltage_kv)
    assert 0.0 <= sc.position_uncertainty_m <= 0.03
    assert sc.clearance_m + 0.15 <= sc.tool.length_m <= 1.2 and 0.015 <= sc.tool.radius_m <= 0.03
    a, b, c = sc.conductors
    line = (a.p1 - a.p0) / np.linalg.norm(a.p1 - a.p0)
    assert abs(math.degrees(math.atan2(-line[0], line[1]))) <= 30.0  # within +-30 deg of base y
    foot = a.p0 - np.dot(a.p0, line) * line  # the nearest phase's closest point to the base's z axis
    assert 0.4 <= np.linalg.norm(foot[:2]) <= 0.9 and foot[0] > 0
    for x, y in ((a, b), (b, c)):
        d = (y.p0 - x.p0)[:2]
        across = d - np.dot(d, line[:2]) * line[:2]
        assert 0.6 - 1e-9 <= np.linalg.norm(across) <= 0.9 + 1e-9  # phase spacing, across the line
    assert 1.5 <= a.p0[2] <= 2.1 and a.p0[2] == c.p0[2] and 0.0 <= b.p0[2] - a.p0[2] <= 0.25
    obstacles = {o.name: o for o in sc.obstacles}
    arm = obstacles["crossarm"]
    assert 0.1 <= a.p0[2] - arm.center[2] <= 0.3
    assert all(0.04 <= obstacles[f"insulator_{p}"].radius_m <= 0.08 for p in "ABC")
    pole = obstacles["pole"]
    assert pole.p0[2] == 0.0 and 0.10 <= pole.radius_m <= 0.15
    np.testing.assert_allclose(pole.p0[:2], arm.center[:2])  # from the ground to the cross-arm's middle
    for ep in sc.episodes:
        cond = sc.conductor(ep.target_conductor)
        d = np.linalg.norm(np.cross(ep.target_xyz - cond.p0, line))
        assert d < 1e-9  # on the conductor's axis
        pin = obstacles[f"insulator_{ep.target_conductor}"]
        assert abs(np.dot(ep.target_xyz - pin.p1, line)) >= 0.15


def test_paper_scenes_are_inside_the_envelope():
    for seed in range(4):
        sc = ind.generate("paper", seed, 3)
        assert sc.conductors == () and sc.tool is None and 1 <= len(sc.obstacles) <= 3
        for post in sc.obstacles:
            rho, az = np.linalg.norm(post.p0[:2]), math.degrees(math.atan2(post.p0[1], post.p0[0]))
            assert 0.45 <= rho <= 0.9 and abs(az) <= 60 and 0.05 <= post.radius_m <= 0.12
            assert 0.6 <= post.p1[2] <= 1.4
        for ep in sc.episodes:
            t = ep.target_xyz
            assert abs(math.degrees(math.atan2(t[1], t[0]))) <= 90 and 0.1 <= t[2] <= 1.4
            assert 0.35 <= np.linalg.norm(t - [0, 0, ind.SHOULDER_Z_M]) <= 1.2
            assert all(ind._post_gap(t, p) >= 0.15 for p in sc.obstacles)


@pytest.mark.parametrize("start", ["ready", "stowed", "any"])
def test_starts_are_of_their_kind_and_clear(start):
    from hotstick.safety.transfer import in_ready_envelope

    sc = ind.generate("liveline", 5, 4, start)
    checks = ind.SceneChecks(sc)
    for ep in sc.episodes:
        q = ep.q0_rad
        assert checks.clear(q, -1, gap_m=ind.START_GAP_M, tool_gap_m=ind.START_GAP_M)
        assert wound_past_a_fold(q) is None
        if start == "ready":
            assert np.all(np.abs(q - HOME_Q_RAD) <= 0.3 + 1e-12)
        if start == "stowed":
            facing = HOME_Q_RAD[0] - math.pi
            assert abs((q[0] - facing + math.pi) % (2 * math.pi) - math.pi) <= math.radians(70) + 1e-9
            assert not in_ready_envelope(q)
    # The file round-trips through the scenario format, and the task takes every start: it refuses one
    # outside the joint range, in contact or inside a clearance before anything moves.
    from hotstick.sim.episodes import ListedEpisodes
    from hotstick.sim.task import make_env

    env = make_env(ListedEpisodes(parse_scenario(sc.to_dict())), seed=0)
    for _ in sc.episodes:
        env.reset()
        assert env.physics.data.ncon == 0  # and MuJoCo finds no contact there


def test_a_stowed_start_is_folded_low():
    from hotstick.core.kinematics import Kinematics
    from hotstick.core.robot import RobotDescription

    rng = np.random.default_rng(0)
    kin = Kinematics(RobotDescription())
    starts = [q for q in (ind._stowed(rng, kin) for _ in range(400)) if q is not None]
    assert len(starts) > 20
    for q in starts:
        frames = kin.frames(q)
        assert np.linalg.norm(frames[-1][:3, 3] - frames[0][:3, 3]) <= 0.55  # the flange by the shoulder
        assert frames[2][2, 3] <= 0.75  # the elbow low
        assert 30 <= abs(math.degrees(q[1] + math.pi / 2)) <= 75  # the upper arm lowered


def test_eval_runs_on_independent_scenes(tmp_path, capsys):
    import json

    from hotstick.deploy.shipped import shipped_policy
    from hotstick.tools.cli import main

    out = tmp_path / "ind.json"
    args = ["eval", "--policy", str(shipped_policy("paper")), "--scenarios", "independent:paper"]
    assert main([*args, "--episodes", "3", "--seed", "4", "--quiet", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["episodes"] == 3 and r["scenarios"] == "independent:paper" and r["start"] == "ready"
    assert r["code_version"] and r["code_version"] != "unknown"  # the commit the figures came from
    assert main(["eval", "--policy", str(shipped_policy("paper")), "--scenarios", "independent:moon"]) != 0
    assert "independent:liveline or independent:paper" in capsys.readouterr().err
    gen = tmp_path / "scene.json"
    args = ["scenarios", "generate", "--family", "liveline", "--generator", "independent", "--n", "2"]
    assert main([*args, "--out", str(gen)]) == 0
    assert len(json.loads(gen.read_text())["episodes"]) == 2


def test_a_start_keeps_the_tool_off_every_conductor():
    sc = ind.generate("liveline", 8, 6, "any")
    checks = ind.SceneChecks(sc)
    for ep in sc.episodes:
        assert checks.tool_to_conductors_m(ep.q0_rad).min() >= ind.START_GAP_M
