"""Where a task's episodes come from: one fixed target, a scenario file's list, or a family's envelope."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from hotstick.core.scenario import Episode, Scenario, ScenarioError, load_scenario, parse_scenario
from hotstick.sim.families import FAMILIES, START_KINDS, EpisodeSampler, family_scene

MODES = ("single", "random", "episodes")


class EpisodeSource(Protocol):
    """Gives the scene and the episode of each reset. Whatever it carries from one episode to the
    next besides `rng` is in `state()` (JSON-able), so a resumed training run meets the same episodes."""

    def next(self, rng: np.random.RandomState) -> tuple[Scenario, Episode]: ...

    def state(self) -> dict[str, Any]: ...

    def load_state(self, state: dict[str, Any]) -> None: ...


class _Stateless:
    def state(self) -> dict[str, Any]:
        return {}

    def load_state(self, state: dict[str, Any]) -> None:
        pass


def _gen(rng: np.random.RandomState) -> np.random.Generator:
    # dm_control tasks own a legacy RandomState; derive a Generator from it so a seed fixes both.
    return np.random.default_rng(int(rng.randint(0, 2**31 - 1)))


class FixedEpisode(_Stateless):
    """Always the same episode of one scenario (the paper's single-target setting)."""

    def __init__(self, scenario: Scenario, index: int = 0) -> None:
        if not scenario.episodes:
            raise ValueError(f"scenario {scenario.name!r} lists no episodes to fix on")
        if not 0 <= index < len(scenario.episodes):
            raise ValueError(f"episode = {index}: scenario {scenario.name!r} has {len(scenario.episodes)} episodes")
        self.scenario, self.episode = scenario, scenario.episodes[index]

    def next(self, rng: np.random.RandomState) -> tuple[Scenario, Episode]:
        return self.scenario, self.episode


class ListedEpisodes:
    """A scenario file's episodes in order, cycling (evaluation runs exactly these)."""

    def __init__(self, scenario: Scenario, start: int = 0) -> None:
        if not scenario.episodes:
            raise ValueError(f"scenario {scenario.name!r} lists no episodes")
        self.scenario, self._i = scenario, start

    def next(self, rng: np.random.RandomState) -> tuple[Scenario, Episode]:
        ep = self.scenario.episodes[self._i % len(self.scenario.episodes)]
        self._i += 1
        return self.scenario, ep

    def state(self) -> dict[str, Any]:
        return {"next": self._i}

    def load_state(self, state: dict[str, Any]) -> None:
        self._i = int(state["next"])


class RandomTargets(_Stateless):
    """Fresh reachable targets and start poses in one fixed scene, by the family's rules."""

    def __init__(self, scenario: Scenario, family: str | None = None) -> None:
        family = family or ("liveline" if scenario.conductors else "paper")
        self.scenario, self.sampler = scenario, EpisodeSampler(scenario, family)

    def next(self, rng: np.random.RandomState) -> tuple[Scenario, Episode]:
        g = _gen(rng)
        while True:
            got = self.sampler.sample_episode(g)
            if got is not None:
                return self.scenario, got[0]


class FamilyEpisodes:
    """Scenes drawn from a family's envelope, a new one every `scene_every` episodes, the arm starting
    from the `start` envelope (`sim.families.StartEnvelope`; the same seed gives the same scenes and
    targets for every start kind)."""

    def __init__(self, family: str, scene_every: int = 10, start: str = "ready") -> None:
        if family not in FAMILIES:
            raise ValueError(f"family = {family!r}: must be one of {', '.join(FAMILIES)}")
        if start not in START_KINDS:
            raise ValueError(f"start = {start!r}: must be one of {', '.join(START_KINDS)}")
        self.family, self.scene_every, self.start = family, scene_every, start
        self._count = 0
        self._sampler: EpisodeSampler | None = None

    def next(self, rng: np.random.RandomState) -> tuple[Scenario, Episode]:
        g = _gen(rng)
        while True:
            if self._sampler is None or self._count % self.scene_every == 0:
                self._sampler = EpisodeSampler(family_scene(self.family, g), self.family, self.start)
            self._count += 1
            got = self._sampler.sample_episode(g)
            if got is not None:
                return self._sampler.scenario, got[0]
            self._count = 0  # a scene without reachable targets: draw another

    def state(self) -> dict[str, Any]:
        """The scene in use and how many of its episodes have been drawn."""
        scene = None if self._sampler is None else self._sampler.scenario.to_dict()
        return {"count": self._count, "scene": scene}

    def load_state(self, state: dict[str, Any]) -> None:
        self._count = int(state["count"])
        scene = state["scene"]
        self._sampler = (
            None if scene is None else EpisodeSampler(parse_scenario(scene, "checkpoint"), self.family, self.start)
        )


def episode_source(scenarios: str | Path | Scenario, mode: str, episode_index: int = 0) -> EpisodeSource:
    """Build a source from a family name or a scenario (file) and a mode (see `MODES`)."""
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}: must be one of {', '.join(MODES)}")
    if isinstance(scenarios, str) and scenarios in FAMILIES:
        if mode == "random":
            return FamilyEpisodes(scenarios)
        scenarios = default_scenario(scenarios)
    scenario = scenarios if isinstance(scenarios, Scenario) else load_scenario(scenarios)
    if mode == "single":
        return FixedEpisode(scenario, episode_index)
    if mode == "episodes":
        return ListedEpisodes(scenario, episode_index)
    return RandomTargets(scenario)


SCENARIO_DIR = Path(__file__).parent / "scenarios"


def default_scenario(name: str = "liveline") -> Scenario:
    """A shipped scenario by name: `liveline` (10 kV cross-arm), `paper`, or a file stem."""
    aliases = {"liveline": "liveline-10kv", "paper": "paper-3posts"}
    path = SCENARIO_DIR / f"{aliases.get(name, name)}.json"
    return load_scenario(path)


def scenario_from_arg(arg: str | Path) -> Scenario:
    """A scenario named on a command line: a file path, a shipped scenario's name, or a family (its
    default scenario). ScenarioError when it is none of them."""
    p = Path(arg)
    if p.suffix in (".json", ".yaml", ".yml") or p.exists():
        return load_scenario(p)
    if str(arg) in FAMILIES or (SCENARIO_DIR / f"{arg}.json").exists():
        return default_scenario(str(arg))
    raise ScenarioError(str(arg), "", str(arg), "no such file, shipped scenario or family")


def with_starts(scenario: Scenario, start: str, seed: int = 0) -> Scenario:
    """The scenario with each episode's start drawn again from the `start` envelope (`ready`,
    `stowed` or `any`) in its scene, free of contact and clearance; targets kept. RuntimeError when
    no such start is found for an episode."""
    if start not in START_KINDS:
        raise ValueError(f"start = {start!r}: must be one of {', '.join(START_KINDS)}")
    family = "liveline" if scenario.conductors else "paper"
    sampler = EpisodeSampler(scenario, family, start)
    rng = np.random.default_rng(seed)
    episodes = []
    for k, ep in enumerate(scenario.episodes):
        q0 = sampler.sample_start(rng, tries=2000, kind=start)
        if q0 is None:
            raise RuntimeError(f"{scenario.name} episode {k}: no {start} start free of contact and clearance found")
        episodes.append(dataclasses.replace(ep, q0_rad=q0))
    return dataclasses.replace(scenario, episodes=tuple(episodes))


def shipped_scenarios() -> list[Path]:
    """Every scenario file shipped with the package."""
    return sorted(SCENARIO_DIR.glob("*.json"))
