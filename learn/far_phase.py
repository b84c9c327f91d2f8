"""Training targets past the nearest phase: more of the run spent reaching over a live conductor.

`FarPhaseTargets` wraps the liveline family's source: with probability `p` an episode whose target
lies on the phase nearest the base keeps its scene and is drawn again by the family's sampler (its
target and its start, of the run's start kind) until the target lies on another phase. Every episode
it gives is one the family can give, with its witness; only the mix changes. Evaluation never sees it: it only wraps
the training source. A target on a far phase is reached past the nearest one, and held-out episodes
collide there several times as often (docs/results.md, "targets on every phase").
"""

from __future__ import annotations

import numpy as np

from hotstick.core.scenario import Episode, Scenario
from hotstick.learn.redrawn_source import RedrawnSource
from hotstick.sim.episodes import EpisodeSource


def nearest_phase(scenario: Scenario) -> str | None:
    """The name of the conductor whose axis passes nearest the base's vertical axis (None without
    conductors)."""
    best, best_d = None, np.inf
    for c in scenario.conductors:
        a, b = np.asarray(c.p0, float)[:2], np.asarray(c.p1, float)[:2]
        ab = b - a
        t = float(np.clip(-np.dot(a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
        d = float(np.linalg.norm(a + t * ab))
        if d < best_d:
            best, best_d = c.name, d
    return best


class FarPhaseTargets(RedrawnSource):
    """An `EpisodeSource` that, with probability `p`, replaces an episode of `inner` aimed at the
    nearest phase (`nearest_phase`) by one of the same scene aimed at another phase; it keeps the
    episode as it was when `tries` draws find none (a scene whose far phases are out of reach)."""

    def __init__(self, inner: EpisodeSource, family: str, p: float, tries: int = 60, start: str = "ready") -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p = {p}: the chance of a far-phase target must be in [0, 1]")
        if family != "liveline":
            raise ValueError(f"family = {family!r}: far-phase targets need conductors (liveline)")
        super().__init__(inner, family, start)
        self.p, self.tries = p, tries

    def next(self, rng: np.random.RandomState) -> tuple[Scenario, Episode]:
        scenario, episode = self.inner.next(rng)
        if rng.random_sample() >= self.p:
            return scenario, episode
        near = nearest_phase(scenario)
        if episode.target_conductor != near:
            return scenario, episode  # already past the nearest phase
        sampler = self.sampler_for(scenario)
        g = np.random.default_rng(int(rng.randint(0, 2**31 - 1)))
        for _ in range(self.tries):
            got = sampler.sample_episode(g, tries=1)
            if got is not None and got[0].target_conductor != near:
                self.redrawn += 1
                return scenario, got[0]
        self.missed += 1
        return scenario, episode
