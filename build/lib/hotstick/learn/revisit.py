"""Revisiting failed training episodes: a curriculum that spends more of the run where the policy fails.

On the paper family one scene in a hundred (two posts within 0.4 m of the base) held a quarter of the
shipped policy's collisions on the 1,000 held-out episodes; drawn uniformly, a training run meets such
a scene as rarely as the evaluation does. `FailureRevisits` wraps the family's source: an episode the
learner fails (a collision or a time-out) joins a pool, and each new training episode is, with
probability `p`, one drawn from the pool instead of a fresh one, the same scene, target and start pose.
An episode leaves the pool when the learner succeeds on it or after `tries` more failures (some may be
beyond the policy for good). It is the replay-of-levels idea of Prioritized Level Replay (Jiang et al.
2021) with success as the score. Evaluation never sees it: it only wraps the training source.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Any

import numpy as np

from hotstick.core.scenario import Episode, Scenario, parse_scenario
from hotstick.sim.episodes import EpisodeSource


@dataclasses.dataclass(eq=False)  # compared by identity: the pool removes the very entry revisited
class _Failed:
    scenario: Scenario
    episode: Episode
    failures: int = 1


class FailureRevisits:
    """An `EpisodeSource` that replays failed episodes of `inner` with probability `p`.

    The training loop calls `record(success)` once per episode, after it ends: `True` or `False` for
    an episode the learner drove, `None` for one it did not (a scripted demonstration), which neither
    enters the pool nor counts against a revisit."""

    def __init__(self, inner: EpisodeSource, p: float, capacity: int = 500, tries: int = 3) -> None:
        if not 0.0 <= p < 1.0:
            raise ValueError(f"p = {p}: the chance of a revisit must be in [0, 1)")
        if capacity < 1 or tries < 1:
            raise ValueError(f"capacity = {capacity}, tries = {tries}: both must be at least 1")
        self.inner, self.p, self.capacity, self.tries = inner, p, capacity, tries
        self._pool: deque[_Failed] = deque()
        self._current: _Failed | None = None  # the pool entry being revisited, if this episode is one
        self._fresh: tuple[Scenario, Episode] | None = None  # else the fresh episode
        self.revisits = 0
        """Episodes handed out from the pool, for the logs."""

    def __len__(self) -> int:
        return len(self._pool)

    def next(self, rng: np.random.RandomState) -> tuple[Scenario, Episode]:
        if self._pool and rng.random_sample() < self.p:
            self._current = self._pool[rng.randint(len(self._pool))]
            self._fresh = None
            self.revisits += 1
            return self._current.scenario, self._current.episode
        self._current = None
        self._fresh = self.inner.next(rng)
        return self._fresh

    def record(self, success: bool | None) -> None:
        """The outcome of the episode `next` last gave."""
        if success is None:
            pass
        elif self._current is not None:
            self._current.failures += not success
            if success or self._current.failures > self.tries:
                self._pool.remove(self._current)
        elif self._fresh is not None and not success:
            if len(self._pool) == self.capacity:
                self._pool.popleft()  # the oldest: the policy has changed most since it failed there
            self._pool.append(_Failed(*self._fresh))
        self._current = self._fresh = None

    def state(self) -> dict[str, Any]:
        pool = [
            {"scenario": dataclasses.replace(f.scenario, episodes=(f.episode,)).to_dict(), "failures": f.failures}
            for f in self._pool
        ]
        return {"inner": self.inner.state(), "pool": pool, "revisits": self.revisits}

    def load_state(self, state: dict[str, Any]) -> None:
        self.inner.load_state(state["inner"])
        self._pool.clear()
        for d in state["pool"]:
            scenario = parse_scenario(d["scenario"], "checkpoint")
            episode = scenario.episodes[0]
            self._pool.append(_Failed(dataclasses.replace(scenario, episodes=()), episode, int(d["failures"])))
        self.revisits = int(state["revisits"])
        self._current = self._fresh = None
