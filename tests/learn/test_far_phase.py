import dataclasses
import json

import numpy as np
import pytest

from hotstick.learn.checkpoint import load_checkpoint
from hotstick.learn.config import ConfigError, TrainConfig, from_jsonable, to_jsonable, validate
from hotstick.learn.far_phase import FarPhaseTargets, nearest_phase
from hotstick.learn.train import train
from hotstick.sim.episodes import FamilyEpisodes
from hotstick.sim.families import EpisodeSampler
from tests.learn.test_train import _cfg


def test_redrawn_episodes_aim_past_the_nearest_phase_and_are_the_familys_own():
    plain, far = FamilyEpisodes("liveline"), FarPhaseTargets(FamilyEpisodes("liveline"), "liveline", 1.0)
    phases_before, phases_after = [], []
    for k in range(24):
        (scene_a, ep_a), (scene_b, ep_b) = plain.next(np.random.RandomState(k)), far.next(np.random.RandomState(k))
        assert scene_a.to_dict() == scene_b.to_dict()  # the scene stays
        assert nearest_phase(scene_b) == "A"  # the family's phase A is the nearest
        phases_before.append(ep_a.target_conductor)
        phases_after.append(ep_b.target_conductor)
        if ep_a.target_conductor != "A":  # already past the nearest phase: kept as it was
            np.testing.assert_array_equal(ep_a.target_xyz, ep_b.target_xyz)
            np.testing.assert_array_equal(ep_a.q0_rad, ep_b.q0_rad)
        sampler = EpisodeSampler(scene_b, "liveline")
        assert sampler.config_ok(ep_b.q0_rad, -1, at_goal=False)  # a free start
        assert sampler.goal_configuration(ep_b, np.random.default_rng(k)) is not None  # a reachable target
    assert far.redrawn + far.missed == phases_before.count("A")
    assert far.redrawn >= phases_before.count("A") // 2
    assert phases_after.count("A") == far.missed < phases_before.count("A")


def test_the_nearest_phase_is_the_conductor_nearest_the_base_axis_not_the_first_listed():
    from hotstick.core.scenario import Conductor

    def line(name, x0, y0, x1, y1):
        return Conductor(name, np.array([x0, y0, 1.8]), np.array([x1, y1, 1.8]), 0.01)

    scene = FamilyEpisodes("liveline").next(np.random.RandomState(0))[0]
    # Its line passes 0.3 m from the base, but the segment ends 1.04 m away; one behind the base at
    # 0.5 m is nearer than one 0.8 m in front.
    far_end = line("P", 0.3, 1.0, 0.3, 2.0)
    behind = line("Q", -0.5, -1.0, -0.5, 1.0)
    front = line("R", 0.8, -1.0, 0.8, 1.0)
    assert nearest_phase(dataclasses.replace(scene, conductors=(far_end, front, behind))) == "Q"
    assert nearest_phase(dataclasses.replace(scene, conductors=(far_end, front))) == "R"
    assert nearest_phase(dataclasses.replace(scene, conductors=())) is None


def test_redrawn_episodes_keep_the_runs_start_kind():
    from hotstick.sim.families import STARTS

    far = FarPhaseTargets(FamilyEpisodes("liveline", start="stowed"), "liveline", 1.0, start="stowed")
    rng = np.random.RandomState(5)
    for _ in range(12):
        _, episode = far.next(rng)
        assert STARTS.stowed_elbow_rad[0] <= episode.q0_rad[2] <= STARTS.stowed_elbow_rad[1]  # folded
    assert far.redrawn > 0


def test_far_phase_options_are_checked_and_recorded():
    with pytest.raises(ConfigError, match="far_phase_targets"):
        validate(TrainConfig(family="liveline", far_phase_targets=1.5))
    with pytest.raises(ConfigError, match="far_phase_targets"):
        validate(TrainConfig(family="paper", far_phase_targets=0.5))
    with pytest.raises(ConfigError, match="--mode single"):
        validate(TrainConfig(family="liveline", mode="single", far_phase_targets=0.5))
    with pytest.raises(ValueError, match="need conductors"):
        FarPhaseTargets(FamilyEpisodes("paper"), "paper", 0.5)
    with pytest.raises(ValueError, match="chance of a far-phase target"):
        FarPhaseTargets(FamilyEpisodes("liveline"), "liveline", 1.5)
    cfg = TrainConfig(family="liveline", far_phase_targets=0.4)
    assert from_jsonable(json.loads(json.dumps(to_jsonable(cfg)))) == cfg


def test_a_training_run_aims_past_the_nearest_phase(tmp_path):
    # Seed 4's first scene has a far phase in reach (in some scenes no phase past A is reachable).
    run = train(_cfg(tmp_path, family="liveline", seed=4, demo_steps=0, far_phase_targets=1.0, total_steps=400))
    state = json.loads(load_checkpoint(run / "checkpoint.pt")["loop"]["episode_source"])
    assert state["redrawn"] > 0 and state["inner"]["scene"] is not None
