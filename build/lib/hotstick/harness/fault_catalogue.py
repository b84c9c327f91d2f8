"""`hotstick hil-faults`: every fault kind once, injected while a policy moves the arm, with the
measured detection and reaction times: the fault catalogue of docs/hil.md.

`tests/harness/test_faults.py` injects each kind under a policy that holds still, so a stop there can
only come from the fault; here the shipped policy is driving, so the figures say how long a real
approach takes to detect the fault and bring the arm to rest from the speed it had.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from hotstick.core.io import atomic_write_text
from hotstick.core.scenario import Scenario
from hotstick.harness.faults import KINDS, PARAMS, Fault
from hotstick.harness.hil import hil


def catalogue(
    scenario: Scenario,
    episode: int,
    policy: Path,
    out: Path,
    cycle_hz: float,
    at_s: float,
    duration_s: float,
    kinds: tuple[str, ...] = KINDS,
    progress: Callable[[int, int, dict], None] | None = None,
) -> dict:
    """One lockstep HIL run per kind, the fault at `at_s` into the episode; report.json and
    report.md in `out`, each run's own HIL report in `out/KIND/`."""
    out.mkdir(parents=True, exist_ok=True)
    cycle = max(1, round(at_s * cycle_hz))
    rows = []
    for i, kind in enumerate(kinds):
        plan = [Fault(kind=kind, cycle=cycle, **PARAMS.get(kind, {}))]
        r = hil(scenario, [episode], policy, out / kind, duration_s, 1.0 / cycle_hz, plan=plan)
        ep = r["per_episode"][0]
        fault = ep["faults"][0] if ep["faults"] else None
        stop = next((s for s in r["stops"] if s["cycle"] >= cycle), None)
        rows.append(
            {
                "kind": kind,
                "injected": fault is not None,
                "cause": stop["cause"] if stop else None,
                # Cycles from the injection to the controller's stop decision (0: the same cycle).
                "detected_after_s": (stop["cycle"] - cycle) / cycle_hz if stop else None,
                "speed_at_fault_rad_s": fault["speed_at_fault_rad_s"] if fault else None,
                # The controller's view: its stop decision to its setpoints at rest.
                "stop_reaction_s": stop["reaction_s"] if stop else None,
                # The physics' view: the injection to every joint below 0.01 rad/s for good.
                "rest_after_s": fault["rest_after_s"] if fault else None,
                "at_rest": ep["at_rest"],
                "emcy": [f"0x{code:04X}" for _, code in ep["emcy"]],
                "min_clearance_m": r["min_clearance_m"],
                "invariants_ok": r["invariants_ok"],
                # A target inside the clearance needs no stop, only the clearance kept: the layer
                # may hold the arm short of it without ever braking.
                "handled": r["faults_handled"] == 1 or (kind == "target_in_clearance" and r["invariants_ok"]),
            }
        )
        if progress is not None:
            progress(i + 1, len(kinds), rows[-1])
    report = {
        "scenario": scenario.name,
        "episode": episode,
        "policy": str(policy),
        "cycle_hz": cycle_hz,
        "fault_at_s": cycle / cycle_hz,
        "duration_s": duration_s,
        "kinds": rows,
        "all_handled": all(row["handled"] and row["invariants_ok"] for row in rows),
    }
    atomic_write_text(out / "report.json", json.dumps(report, indent=1))
    atomic_write_text(out / "report.md", markdown(report))
    return report


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{1e3 * x:.0f}"


def markdown(report: dict) -> str:
    lines = [
        f"# Fault catalogue: {report['scenario']} episode {report['episode']}, lockstep at "
        f"{report['cycle_hz']:g} Hz, each fault at {report['fault_at_s']:.2f} s",
        "",
        "| kind | stop cause | detected after (ms) | speed at fault (rad/s) | stop to setpoints at rest (ms) "
        "| fault to arm at rest (ms) | EMCY | invariants |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in report["kinds"]:
        speed = "-" if r["speed_at_fault_rad_s"] is None else f"{r['speed_at_fault_rad_s']:.2f}"
        lines.append(
            f"| `{r['kind']}` | {r['cause'] or 'none'} | {_ms(r['detected_after_s'])} | {speed} "
            f"| {_ms(r['stop_reaction_s'])} | {_ms(r['rest_after_s'])} | {', '.join(sorted(set(r['emcy']))) or '-'} "
            f"| {'held' if r['invariants_ok'] else 'BROKEN'}{'' if r['handled'] else ', not handled'} |"
        )
    return "\n".join(lines) + "\n"
