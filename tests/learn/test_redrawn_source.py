"""What every episode source built on `learn.redrawn_source.RedrawnSource` shares: at chance 0 it is
its inner source, and its state restores its stream of redrawn episodes."""

import json

import numpy as np
import pytest

from hotstick.learn.far_phase import FarPhaseTargets
from hotstick.learn.near_hazard import NearHazardStarts
from hotstick.sim.episodes import FamilyEpisodes

SOURCES = {
    "near-hazard": lambda p: NearHazardStarts(FamilyEpisodes("liveline"), "liveline", p, (0.0, 0.1)),
    "far-phase": lambda p: FarPhaseTargets(FamilyEpisodes("liveline"), "liveline", p),
}
REDRAWN_IN_FIRST_FOUR = {"near-hazard": 4, "far-phase": 0}
"""How many of the first four episodes at chance 1 are redrawn at least (a far phase can be out of reach)."""


@pytest.mark.parametrize("kind", SOURCES)
def test_with_no_chance_the_episodes_are_the_inner_sources(kind):
    plain, wrapped = FamilyEpisodes("liveline"), SOURCES[kind](0.0)
    rng_a, rng_b = np.random.RandomState(4), np.random.RandomState(4)
    for _ in range(5):
        (_, a), (_, b) = plain.next(rng_a), wrapped.next(rng_b)
        np.testing.assert_array_equal(a.target_xyz, b.target_xyz)
        np.testing.assert_array_equal(a.q0_rad, b.q0_rad)
        rng_a.random_sample()  # the wrapper's draw that decides whether to redraw
    assert wrapped.redrawn == 0


@pytest.mark.parametrize("kind", SOURCES)
def test_a_restored_source_gives_the_same_episodes(kind):
    src = SOURCES[kind](1.0)
    rng = np.random.RandomState(5)
    for _ in range(4):
        src.next(rng)
    restored = SOURCES[kind](1.0)
    restored.load_state(json.loads(json.dumps(src.state())))
    before = src.redrawn
    assert before >= REDRAWN_IN_FIRST_FOUR[kind]
    rng_a, rng_b = np.random.RandomState(6), np.random.RandomState(6)
    for _ in range(4):
        (_, a), (_, b) = src.next(rng_a), restored.next(rng_b)
        np.testing.assert_array_equal(a.target_xyz, b.target_xyz)
        np.testing.assert_array_equal(a.q0_rad, b.q0_rad)
    assert restored.redrawn == src.redrawn > before  # redrawn after the restore too
