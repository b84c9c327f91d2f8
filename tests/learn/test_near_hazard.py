import json

import numpy as np
import pytest

from hotstick.core.observation import N_ARM
from hotstick.learn.checkpoint import load_checkpoint
from hotstick.learn.config import ConfigError, TrainConfig, from_jsonable, to_jsonable, validate
from hotstick.learn.near_hazard import NearHazardStarts, hazard_gap_m
from hotstick.learn.train import train
from hotstick.sim.episodes import FamilyEpisodes
from hotstick.sim.families import EpisodeSampler
from tests.learn.test_train import _cfg

BAND = (0.0, 0.1)


def test_every_redrawn_start_is_a_free_ready_start_in_the_band_and_keeps_its_target():
    plain, moved = FamilyEpisodes("liveline"), NearHazardStarts(FamilyEpisodes("liveline"), "liveline", 1.0, BAND)
    gaps_before, gaps_after = [], []
    for k in range(12):
        (scene_a, ep_a), (scene_b, ep_b) = plain.next(np.random.RandomState(k)), moved.next(np.random.RandomState(k))
        assert scene_a.to_dict() == scene_b.to_dict()
        np.testing.assert_array_equal(ep_a.target_xyz, ep_b.target_xyz)
        sampler = EpisodeSampler(scene_b, "liveline")
        target = sampler.scene.conductor_index(ep_b.target_conductor)
        gaps_before.append(hazard_gap_m(sampler, ep_a.q0_rad, target))
        if moved.redrawn == len(gaps_after) + 1:  # this one was redrawn
            gap = hazard_gap_m(sampler, ep_b.q0_rad, target)
            _, clear = sampler.obs.build(ep_b.q0_rad, np.zeros(6), np.zeros(3), target)
            assert gap <= clear.obstacle_distance_m[N_ARM]  # the tool counts
            assert BAND[0] <= gap <= BAND[1]
            assert sampler.config_ok(ep_b.q0_rad, -1, at_goal=False)
            gaps_after.append(gap)
    assert moved.redrawn + moved.missed == 12 and moved.redrawn >= 10
    assert np.median(gaps_after) < np.median(gaps_before)


def test_near_hazard_options_are_checked_and_recorded():
    with pytest.raises(ConfigError, match="near_hazard_starts"):
        validate(TrainConfig(near_hazard_starts=1.5))
    with pytest.raises(ConfigError, match="near_hazard_band_m"):
        validate(TrainConfig(near_hazard_band_m=(0.2, 0.1)))
    with pytest.raises(ConfigError, match="near_hazard_band_m"):
        validate(TrainConfig(near_hazard_band_m=(0.1,)))
    with pytest.raises(ConfigError, match="--start stowed"):
        validate(TrainConfig(near_hazard_starts=0.5, start="stowed"))
    with pytest.raises(ValueError, match="chance of a near-hazard start"):
        NearHazardStarts(FamilyEpisodes("paper"), "paper", -0.1, BAND)
    cfg = TrainConfig(near_hazard_starts=0.5, near_hazard_band_m=(0.01, 0.2))
    assert from_jsonable(json.loads(json.dumps(to_jsonable(cfg)))) == cfg


def test_a_training_run_moves_its_starts_near_hazards(tmp_path):
    run = train(_cfg(tmp_path, family="liveline", seed=5, demo_steps=0, near_hazard_starts=1.0, total_steps=400))
    state = json.loads(load_checkpoint(run / "checkpoint.pt")["loop"]["episode_source"])
    assert state["redrawn"] > 0 and state["inner"]["scene"] is not None
