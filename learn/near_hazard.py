"""Training starts near a hazard: more of the run spent where a ready start leaves little room.

`NearHazardStarts` wraps the family's source: with probability `p` an episode keeps its scene and
target and has its start drawn again from the same ready envelope, kept only when an arm link or the
tool lies within `band_m` of a hazard. Every start it gives is one the envelope can give (free of
contact and clearance); only the mix changes. Evaluation never sees it: it only wraps the training
source. docs/results.md ("With starts near hazards") has what it did to the liveline recipe.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hotstick.core.observation import N_ARM
from hotstick.core.robot import N_JOINTS
from hotstick.core.scenario import Episode, Scenario
from hotstick.learn.redrawn_source import RedrawnSource
from hotstick.sim.episodes import EpisodeSource
from hotstick.sim.families import EpisodeSampler
from hotstick.sim.task import nearest_hazard_m


def hazard_gap_m(sampler: EpisodeSampler, q: np.ndarray, target_conductor: int) -> float:
    """The room at q: the nearest hazard of an arm link as evaluation bins starts
    (`sim.task.nearest_hazard_m`: a conductor's minimum approach distance, an obstacle, the ground
    past the upper arm), or the tool's distance to an obstacle, the ground or a conductor other than
    `target_conductor` (an index of the sampler's scene, -1 for none), whichever is nearer."""
    _, clear = sampler.obs.build(q, np.zeros(N_JOINTS), np.zeros(3), target_conductor)
    return min(nearest_hazard_m(clear), float(clear.obstacle_distance_m[N_ARM]))  # the tool follows the arm


class NearHazardStarts(RedrawnSource):
    """An `EpisodeSource` that, with probability `p`, redraws an episode of `inner` from a ready start
    whose hazard gap (`hazard_gap_m`) lies in `band_m`; it keeps the episode as it was when `tries`
    draws find none."""

    def __init__(
        self, inner: EpisodeSource, family: str, p: float, band_m: tuple[float, float], tries: int = 200
    ) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p = {p}: the chance of a near-hazard start must be in [0, 1]")
        lo, hi = band_m
        if not 0.0 <= lo < hi:
            raise ValueError(f"band_m = {band_m}: needs 0 <= low < high")
        super().__init__(inner, family)
        self.p, self.band_m, self.tries = p, (lo, hi), tries

    def next(self, rng: np.random.RandomState) -> tuple[Scenario, Episode]:
        scenario, episode = self.inner.next(rng)
        if rng.random_sample() >= self.p:
            return scenario, episode
        sampler = self.sampler_for(scenario)
        g = np.random.default_rng(int(rng.randint(0, 2**31 - 1)))
        lo, hi = self.band_m
        target = sampler.scene.conductor_index(episode.target_conductor)  # the tool may touch its own line
        for _ in range(self.tries):
            q = sampler.sample_start(g, tries=50)
            if q is not None and lo <= hazard_gap_m(sampler, q, target) <= hi:
                self.redrawn += 1
                return scenario, dataclasses.replace(episode, q0_rad=q)
        self.missed += 1
        return scenario, episode
