"""What the training sources that redraw part of an episode share: the wrapped source, whose state a
checkpoint keeps so a resumed run meets the same episodes, a sampler per scene, and how many episodes
were redrawn."""

from __future__ import annotations

from typing import Any

from hotstick.core.scenario import Scenario
from hotstick.sim.episodes import EpisodeSource
from hotstick.sim.families import EpisodeSampler


class RedrawnSource:
    """The base of `NearHazardStarts` and `FarPhaseTargets`: `next` is theirs."""

    def __init__(self, inner: EpisodeSource, family: str, start: str = "ready") -> None:
        self.inner, self.family, self.start = inner, family, start
        self._sampler: EpisodeSampler | None = None
        self.redrawn = 0
        """Episodes redrawn (kept in the checkpoint with the source's state)."""
        self.missed = 0
        """Episodes where no redraw was found, kept as drawn."""

    def sampler_for(self, scenario: Scenario) -> EpisodeSampler:
        """The family's sampler on `scenario` with the run's start kind, built once a scene (a scene
        lasts several episodes)."""
        if self._sampler is None or self._sampler.scenario is not scenario:
            self._sampler = EpisodeSampler(scenario, self.family, self.start)
        return self._sampler

    def state(self) -> dict[str, Any]:
        return {"inner": self.inner.state(), "redrawn": self.redrawn, "missed": self.missed}

    def load_state(self, state: dict[str, Any]) -> None:
        self.inner.load_state(state["inner"])
        self.redrawn, self.missed = int(state["redrawn"]), int(state["missed"])
