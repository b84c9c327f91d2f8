"""`hotstick demo`: the main job on the embedded default.

The shipped liveline policy (ONNX) on the default scenario through the hardware-in-the-loop harness:
six simulated CiA 402 drives on a virtual CAN bus, the CANopen controller with the safety layer, in
lockstep. Writes the HIL report (report.json, report.md, plots, candump log, telemetry), a video and a
still of the first episode rendered from the joint positions measured over CAN, and summary.json.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hotstick.core.io import atomic_write_text
from hotstick.core.scenario import Scenario
from hotstick.harness.hil import hil
from hotstick.sim.episodes import FixedEpisode
from hotstick.sim.render import render_trajectory
from hotstick.sim.task import NO_RANDOMIZATION, TaskConfig, make_env


@dataclass(frozen=True)
class DemoResult:
    report: dict
    """The HIL report (report.json)."""
    video: Path
    """The first episode rendered from the joint positions measured over CAN."""
    still: Path
    """Its last frame with the tool tip's trail."""


def run_demo(
    scenario: Scenario, policy: Path, out: Path, episodes: int, duration_s: float | None, cycle_s: float, seed: int = 0
) -> DemoResult:
    """The first `episodes` episodes of `scenario` through the harness, the first one rendered."""
    n = min(episodes, len(scenario.episodes))
    report = hil(scenario, list(range(n)), policy, out, duration_s, cycle_s)
    tel = np.load(out / "telemetry-0.npz")
    env = make_env(FixedEpisode(scenario, 0), TaskConfig(sim2real=NO_RANDOMIZATION), seed=seed)
    env.reset()
    video, still = out / "episode0.mp4", out / "episode0.png"
    render_trajectory(env, tel["q_rad"], video, cycle_s=cycle_s, still_out=still)
    summary = {"scenario": scenario.name, "policy": str(policy), "report": str(out / "report.json")}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    return DemoResult(report, video, still)
