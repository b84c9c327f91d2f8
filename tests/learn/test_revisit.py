import json

import numpy as np
import pytest

from hotstick.learn.checkpoint import load_checkpoint
from hotstick.learn.config import ConfigError, TrainConfig, validate
from hotstick.learn.revisit import FailureRevisits
from hotstick.learn.train import train
from hotstick.sim.episodes import FamilyEpisodes
from tests.learn.test_train import _cfg


def _key(item) -> tuple:
    scenario, episode = item
    return (json.dumps(scenario.to_dict(), sort_keys=True), tuple(episode.target_xyz), tuple(episode.q0_rad))


def test_a_failed_episode_is_revisited_until_it_succeeds():
    src = FailureRevisits(FamilyEpisodes("paper"), p=0.999, tries=3)
    rng = np.random.RandomState(0)
    first = src.next(rng)
    src.record(False)  # a fresh failure joins the pool
    assert len(src) == 1
    again = src.next(rng)
    assert _key(again) == _key(first) and src.revisits == 1
    src.record(None)  # not the learner's episode: no verdict, it stays
    assert len(src) == 1
    src.next(rng)
    src.record(True)  # solved: it leaves
    assert len(src) == 0
    fresh = src.next(rng)
    assert _key(fresh) != _key(first)
    src.record(True)  # a fresh success never enters
    assert len(src) == 0


def test_an_episode_failed_too_often_leaves_the_pool_and_the_oldest_goes_first():
    src = FailureRevisits(FamilyEpisodes("paper"), p=0.999, tries=2)
    rng = np.random.RandomState(1)
    src.next(rng)
    src.record(False)
    for _ in range(2):  # the first failure and two more
        src.next(rng)
        src.record(False)
    assert len(src) == 0
    small = FailureRevisits(FamilyEpisodes("paper"), p=0.0 + 1e-9, capacity=2)
    got = []
    for _ in range(3):
        got.append(_key(small.next(rng)))
        small.record(False)
    assert [_key((f.scenario, f.episode)) for f in small._pool] == got[1:]


def test_the_pool_survives_a_checkpoint_and_the_revisits_retrace():
    rng = np.random.RandomState(2)
    outcomes = np.random.default_rng(0)
    src = FailureRevisits(FamilyEpisodes("paper"), p=0.3)
    for _ in range(30):
        src.next(rng)
        src.record(bool(outcomes.random() < 0.2))
    assert len(src) > 3
    state = json.loads(json.dumps(src.state()))  # as the checkpoint stores it
    restored = FailureRevisits(FamilyEpisodes("paper"), p=0.3)
    restored.load_state(state)
    rng_a, rng_b = np.random.RandomState(3), np.random.RandomState(3)
    for _ in range(20):
        a, b = src.next(rng_a), restored.next(rng_b)
        assert _key(a) == _key(b)
        verdict = bool(outcomes.random() < 0.5)
        src.record(verdict)
        restored.record(verdict)
    assert restored.revisits == src.revisits > 0


def test_revisit_options_are_checked():
    with pytest.raises(ConfigError, match="revisit_failures"):
        validate(TrainConfig(revisit_failures=1.0))
    with pytest.raises(ConfigError, match="--mode random"):
        validate(TrainConfig(revisit_failures=0.3, mode="single"))
    with pytest.raises(ValueError, match="chance of a revisit"):
        FailureRevisits(FamilyEpisodes("paper"), p=-0.1)


def test_a_training_run_revisits_its_failures(tmp_path):
    run = train(_cfg(tmp_path, demo_steps=0, revisit_failures=0.5, total_steps=600))
    state = json.loads(load_checkpoint(run / "checkpoint.pt")["loop"]["episode_source"])
    # Random warm-up actions fail nearly every episode; half the later ones replay them.
    assert state["revisits"] > 0 and len(state["pool"]) > 0
    assert state["inner"]["scene"] is not None
