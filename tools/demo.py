"""`hotstick demo`: the main job on the embedded default.

The shipped liveline policy (ONNX) on the default scenario through the hardware-in-the-loop harness:
six simulated CiA 402 drives on a virtual CAN bus, the CANopen controller with the safety layer, in
lockstep. Writes the HIL report (report.json, report.md, plots, candump log, telemetry) and a video
and still of the first episode rendered from the joint positions measured over CAN, and prints what
happened in each episode.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

from core.io import atomic_write_text

if TYPE_CHECKING:
    from tools.cli import Demo


def run_demo(cfg: Demo) -> int:
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from sim.episodes import FixedEpisode
    from sim.render import render_trajectory
    from sim.task import NO_RANDOMIZATION, TaskConfig, make_env
    from tools.cli import _scenario_arg
    from tools.hil import hil
    from tools.shipped import shipped_policy

    console = Console()
    scenario = _scenario_arg(cfg.scenario)
    policy = cfg.policy or shipped_policy("liveline")
    n = min(cfg.episodes, len(scenario.episodes))
    cycle_s = 1.0 / cfg.cycle_hz
    console.print(
        f"[bold]hotstick demo[/bold]: scenario '{scenario.name}', {scenario.voltage_kv:g} kV, MAD "
        f"{scenario.clearance_m:.2f} m; policy {policy.name}; {n} episode(s) through the HIL harness "
        f"(6 CiA 402 drives on a virtual CAN bus, lockstep at {cfg.cycle_hz:g} Hz)"
    )
    with console.status("running the controller against the simulated drives ..."):
        report = hil(scenario, list(range(n)), policy, cfg.out, cfg.duration_s, cycle_s)
    table = Table(title=f"{scenario.name}: {policy.name} over CAN")
    for col in ("episode", "outcome", "cycles", "closest beyond MAD", "stops"):
        table.add_column(col)
    for r in report["per_episode"]:
        margin = r["min_clearance_m"]
        table.add_row(
            str(r["episode"]),
            "success" if r["success"] else r["final_state"],
            str(r["cycles"]),
            "-" if margin is None else f"{margin:+.3f} m",
            "; ".join(s["cause"] for s in r["stops"]) or "none",
        )
    console.print(table)
    tel = np.load(cfg.out / "telemetry-0.npz")
    env = make_env(FixedEpisode(scenario, 0), TaskConfig(sim2real=NO_RANDOMIZATION), seed=cfg.seed)
    env.reset()
    video = cfg.out / "episode0.mp4"
    render_trajectory(env, tel["q_rad"], video, cycle_s=cycle_s, still_out=cfg.out / "episode0.png")
    cc = report["cycle_time_us"]
    console.print(
        f"success {report['success_rate']:.0%}; clearance violations {report['clearance_violations']}, "
        f"collisions {report['collisions']}, limit violations {report['limit_violations']}; "
        f"invariants {'held' if report['invariants_ok'] else '[red]BROKEN[/red]'}"
    )
    console.print(
        f"cycle compute p50 {cc['p50']:.0f} us, p99 {cc['p99']:.0f} us; bus load {100 * report['bus_load']:.1f} %"
    )
    summary = {"scenario": scenario.name, "policy": str(policy), "report": str(cfg.out / "report.json")}
    atomic_write_text(cfg.out / "summary.json", json.dumps(summary, indent=1))
    console.print(f"wrote {cfg.out / 'report.md'}, {video} and the plots beside them")
    return 0 if report["invariants_ok"] else 1
