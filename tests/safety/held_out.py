"""Held-out episodes stored beside these tests (their scene, target and start), and the safety parts
built for one of them as the stack builds them."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import RobotDescription
from hotstick.core.scenario import Scenario, parse_scenario
from hotstick.core.scene import SceneGeometry
from hotstick.safety.filter import SafetyConfig, SafetyFilter
from hotstick.safety.layer import SafetyLayer

HERE = Path(__file__).parent


def stored_starts(name: str) -> list[dict]:
    """The `starts` of tests/safety/NAME.json."""
    return json.loads((HERE / f"{name}.json").read_text())["starts"]


@dataclass(frozen=True)
class HeldOutScene:
    scenario: Scenario
    kinematics: Kinematics
    scene: SceneGeometry
    target_conductor: int

    def _options(self, config: SafetyConfig) -> dict:
        uncertainty = self.scenario.position_uncertainty_m
        return {"position_uncertainty_m": uncertainty, "target_conductor": self.target_conductor, "config": config}

    def layer(self, config: SafetyConfig) -> SafetyLayer:
        return SafetyLayer(self.kinematics, self.scene, **self._options(config))

    def filter(self, config: SafetyConfig) -> SafetyFilter:
        return SafetyFilter(self.kinematics, self.scene, **self._options(config))


def held_out_scene(scenario: dict | str, target_conductor: int) -> HeldOutScene:
    """A stored case's scene (its scenario as a dict, or as JSON text in an .npz)."""
    sc = parse_scenario(json.loads(scenario) if isinstance(scenario, str) else scenario)
    kin = Kinematics(RobotDescription(tool=sc.tool))
    return HeldOutScene(sc, kin, SceneGeometry.from_scenario(sc), int(target_conductor))
