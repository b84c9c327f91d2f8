"""`hotstick hil`: the controller and the simulated arm on one CAN bus, a report at the end.

Lockstep (and realtime with `--arm-process off`): one process, python-can's in-process virtual bus.
Realtime by default: the simulated arm in a process of its own, the two on python-can's udp_multicast
bus over loopback, as a controller and its drives are separate machines on a real bus.

    runs/hil/NAME/report.json  report.md  bus.log (candump)  telemetry.npz  *.png

report.json: episodes, success_rate, clearance_violations, collisions, limit_violations (counted on
the physics, every physics step), min_clearance_m, faults_injected, faults_handled, stops (cause and
reaction time), cycle_time_us (p50, p99, max), deadline_misses, cycles, bus_load (the fraction of time
the bus was busy, from the frames actually sent, worst-case bit stuffing; FD frames with their data
phase at the data rate), can (the rates), code_version (the commit run), invariants_ok. Exit status
1 if an invariant broke.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
import uuid
from collections import Counter
from pathlib import Path

import numpy as np

from hotstick.core.can_frames import BusConfig
from hotstick.core.cpu_times import cpu_times, steal_fraction
from hotstick.core.io import atomic_write_text
from hotstick.core.scenario import Scenario
from hotstick.deploy.can_master import CanMaster
from hotstick.deploy.controller import Controller, ControllerState
from hotstick.deploy.onnx_policy import OnnxPolicy
from hotstick.deploy.scheduling import realtime_priority
from hotstick.harness.arm_process import arm_elsewhere, arm_stats
from hotstick.harness.bus_analyser import bus_log_elsewhere
from hotstick.harness.hil_report import markdown, write_plots
from hotstick.harness.staged import episode_limit_s
from hotstick.learn.run_files import code_version
from hotstick.sim.can_arm import DRIVE_HEARTBEAT_MS, SimulatedArm


@contextlib.contextmanager
def short_gil_slices(on: bool, interval_s: float = 2e-4):
    """Realtime: the controller shares the interpreter with the drives' clock and the bus threads.
    Python hands the GIL to a waiting thread only every `sys.getswitchinterval()` (5 ms by default,
    more than a 4 ms cycle), so a controller waking for its cycle could wait a whole period."""
    old = sys.getswitchinterval()
    if on:
        sys.setswitchinterval(interval_s)
    try:
        yield
    finally:
        sys.setswitchinterval(old)


def run_episode(
    scenario: Scenario,
    k: int,
    policy_path: Path,
    out: Path,
    duration_s: float,
    cycle_s: float,
    plan: list | None = None,
    mode: str = "lockstep",
    arm_process: bool = False,
    rt_priority: int = 0,
    bus: BusConfig | None = None,
) -> dict:
    """One episode. With `arm_process` (realtime only) the simulated arm runs in its own process and
    the two meet on python-can's udp_multicast bus over loopback; fault plans need the arm here."""
    ep = scenario.episodes[k]
    bus = bus or BusConfig()
    policy = OnnxPolicy(policy_path)
    if arm_process:
        if mode != "realtime":
            raise ValueError("the arm runs in its own process only in realtime mode (lockstep needs no wall clock)")
        if plan:
            raise ValueError("fault plans reach into the simulated arm: run them with the arm in this process")
        with (
            arm_elsewhere(scenario, k, cycle_s, rt_priority, bus) as (where, finish),
            bus_log_elsewhere(out / f"bus-{k}.log", where["interface"], where["channel"], bus, where["bus_options"]),
            realtime_priority(rt_priority) as scheduling,
        ):
            with CanMaster(bus=bus, **where) as master:
                ctl = Controller(scenario, ep, policy, master, cycle_s=cycle_s, mode=mode)
                n0, t_run, cpu0 = len(master.sent_frames), time.perf_counter(), cpu_times()
                with short_gil_slices(True):
                    ctl.run(duration_s)
                run_wall_s, cpu1 = time.perf_counter() - t_run, cpu_times()
                frames = master.sent_frames[n0:]  # the bus load of the run, not of the set-up before it
            stats = finish()
        arm_scheduling = stats.pop("arm_scheduling")
        injector = None
    else:
        channel = f"hil-{uuid.uuid4().hex[:8]}"  # one private virtual bus per run
        with (
            realtime_priority(rt_priority if mode == "realtime" else 0) as scheduling,
            SimulatedArm(scenario, ep.q0_rad, channel=channel, bus=bus, cycle_s=cycle_s, mode=mode) as arm,
        ):
            arm.set_target_conductor(ep.target_conductor, ep.target_xyz)
            with CanMaster(channel=channel, bus=bus, log_path=out / f"bus-{k}.log") as master:
                ctl = Controller(scenario, ep, policy, master, cycle_s=cycle_s, mode=mode)
                injector = None
                if plan:
                    from hotstick.harness.faults import Injector

                    injector = Injector(plan, arm)
                n0, t_run, cpu0 = len(master.sent_frames), time.perf_counter(), cpu_times()
                with short_gil_slices(mode == "realtime"):
                    ctl.run(duration_s, fault_hook=injector)
                run_wall_s, cpu1 = time.perf_counter() - t_run, cpu_times()
                if master.bus_off and mode == "lockstep":
                    # The controller can send nothing more, so no SYNC advances the physics: the
                    # drives' own clock runs while their heartbeat consumer times out and they stop.
                    arm.advance(1.0)
                if mode == "lockstep":
                    arm.settle(1.0)
                frames = master.sent_frames[n0:]
        stats = arm_stats(arm)
        arm_scheduling = scheduling  # one process: the arm's threads share the controller's
    cycles = len(ctl.telemetry.t_s)
    # Bus time: cycles x period in lockstep; in realtime the wall time the run took (the drives
    # send on their own clock, enabling included).
    sim_s = max(cycles, 1) * cycle_s if mode == "lockstep" else run_wall_s
    heartbeat_s = heartbeat_frames_per_s(master.heartbeat_ms) * bus.frame_time_s(1, fd_frame=False) * sim_s
    busy_s = sum(bus.frame_time_s(n, fd) for _, n, fd in frames) + heartbeat_s
    tel = ctl.telemetry.columns()
    np.savez(out / f"telemetry-{k}.npz", **tel)
    period = np.diff(tel["wall_s"]) * 1e6
    return {
        "episode": k,
        "overruns": ctl.overruns,
        "period_us": period.tolist(),
        "success": bool(ctl.success),
        "final_state": ctl.state.value,
        "cycles": cycles,
        # How the stack started: already in the policy's start envelope, a planned transfer, refused.
        "start": ctl.plan.status.value if ctl.plan is not None else "refused",
        "handoff_s": None if ctl.handoff_cycle is None else ctl.handoff_cycle * cycle_s,
        "time_to_target_s": cycles * cycle_s if ctl.success else None,
        **stats,
        "stops": [
            {
                "cycle": s.cycle,
                "cause": s.cause,
                "reaction_s": None if s.reaction_cycles is None else s.reaction_cycles * cycle_s,
            }
            for s in ctl.stops
        ],
        "compute_us": tel["compute_us"].tolist(),
        "bus_busy_s": busy_s,
        "sim_s": sim_s,
        "rejected_frames": master.fb.rejected,
        "emcy": master.emcy,
        "done": ctl.state in (ControllerState.DONE, ControllerState.FAULT),
        "faults_injected": [] if injector is None else [f.kind for f, _ in injector.injected],
        "faults": [] if injector is None else injector.outcomes(),
        "arm_process": arm_process,
        "scheduling": {"controller": scheduling, "arm": arm_scheduling},
        "run_wall_s": run_wall_s,
        # The hypervisor's share of the CPU time while the loop ran: deadlines cannot be met through it.
        "cpu_steal": steal_fraction(cpu0, cpu1),
    }


def heartbeat_frames_per_s(controller_ms: float, drive_ms: float = DRIVE_HEARTBEAT_MS) -> float:
    """Heartbeat frames a second on the bus: six drives' and the controller's."""
    return 6 * 1000.0 / drive_ms + 1000.0 / controller_ms


def _percentiles(values: list[float]) -> dict:
    """Median and 90th percentile, or {} for none."""
    if not values:
        return {}
    return {"p50": float(np.median(values)), "p90": float(np.percentile(values, 90))}


def _weighted_steal(runs: list[dict]) -> float | None:
    """The hypervisor's share of the CPU time over all runs' loops, weighted by their wall time."""
    known = [(r["cpu_steal"], r["run_wall_s"]) for r in runs if r["cpu_steal"] is not None]
    wall = sum(w for _, w in known)
    return sum(s * w for s, w in known) / wall if known and wall > 0 else None


def _jitter(runs: list[dict], cycle_s: float) -> dict:
    """Realtime: how far each cycle's start lay from one period after the last one's."""
    dev = np.abs(np.concatenate([np.array(r["period_us"]) for r in runs]) - cycle_s * 1e6)
    if dev.size == 0:
        return {}
    return {"p50": float(np.median(dev)), "p99": float(np.percentile(dev, 99)), "max": float(dev.max())}


def hil(
    scenario: Scenario,
    episodes: list[int],
    policy: Path,
    out: Path,
    duration_s: float | None,
    cycle_s: float,
    bus: BusConfig | None = None,
    plan: list | None = None,
    mode: str = "lockstep",
    progress=None,
    arm_process: bool = False,
    rt_priority: int = 0,
) -> dict:
    """Episodes through the harness; report.json, report.md, plots. `duration_s` None: each episode's
    own limit (`episode_limit_s`). `rt_priority` (realtime only): SCHED_FIFO priority of the
    controller and the simulated arm, 0 to leave the scheduler alone. `bus`: classic CAN at 1 Mbit/s
    by default."""
    bus = bus or BusConfig()
    out.mkdir(parents=True, exist_ok=True)
    version = code_version()  # the code as the run starts
    runs = []
    for i, k in enumerate(episodes):
        limit = episode_limit_s(scenario.episodes[k]) if duration_s is None else duration_s
        runs.append(run_episode(scenario, k, policy, out, limit, cycle_s, plan, mode, arm_process, rt_priority, bus))
        if progress is not None:
            progress(i + 1, len(episodes), runs[-1])
    compute = np.concatenate([np.array(r["compute_us"]) for r in runs])
    load = sum(r["bus_busy_s"] for r in runs) / sum(r["sim_s"] for r in runs)
    margins = [r["min_clearance_m"] for r in runs if r["min_clearance_m"] is not None]
    report = {
        "scenario": scenario.name,
        "policy": str(policy),
        "mode": mode,
        "arm_process": arm_process,
        "scheduling": runs[0]["scheduling"],
        "cycle_s": cycle_s,
        "episodes": len(runs),
        "success_rate": sum(r["success"] for r in runs) / len(runs),
        "time_to_target_s": _percentiles([r["time_to_target_s"] for r in runs if r["success"]]),
        "starts": dict(Counter(r["start"] for r in runs)),
        "clearance_violations": sum(r["clearance_violations"] for r in runs),
        "collisions": sum(r["collisions"] for r in runs),
        "limit_violations": sum(r["limit_violations"] for r in runs),
        "min_clearance_m": min(margins) if margins else None,
        "faults_injected": sum(len(r["faults_injected"]) for r in runs),
        # Handled: a controlled stop followed the fault and the arm ended at rest.
        "faults_handled": sum(len(r["faults_injected"]) for r in runs if r["stops"] and r["at_rest"]),
        "stops": [
            {"episode": r["episode"], **s, "tool_on_line": r.get("line_contact_steps", 0) > 0}
            for r in runs
            for s in r["stops"]
        ],
        # Allowed (the tool works on that conductor), but an arm held by the line lags its setpoints.
        "line_contact_episodes": sum(r.get("line_contact_steps", 0) > 0 for r in runs),
        "cycle_time_us": (
            {"p50": float(np.median(compute)), "p99": float(np.percentile(compute, 99)), "max": float(compute.max())}
            if compute.size
            else {"p50": 0.0, "p99": 0.0, "max": 0.0}
        ),
        # Lockstep: cycles whose compute exceeded the period (the schedule waits for the physics);
        # realtime: cycles whose work ran past the next cycle's start on the wall clock.
        "deadline_misses": (
            int(np.sum(compute > cycle_s * 1e6)) if mode == "lockstep" else sum(r["overruns"] for r in runs)
        ),
        "cycles": int(compute.size),
        "period_jitter_us": _jitter(runs, cycle_s) if mode == "realtime" else None,
        "cpu_steal": _weighted_steal(runs),
        "late_physics_cycles": sum(r["late_physics_cycles"] for r in runs),
        # Realtime: drive cycles their own clock started because no SYNC came within the grace.
        "free_physics_cycles": sum(r["free_physics_cycles"] for r in runs),
        "bus_load": load,
        "can": {"fd": bus.fd, "bitrate": bus.bitrate, "data_bitrate": bus.data_bitrate},
        "rejected_frames": sum(r["rejected_frames"] for r in runs),
        "per_episode": [{k: v for k, v in r.items() if k not in ("compute_us", "period_us")} for r in runs],
        "code_version": version,
    }
    report["invariants_ok"] = report["clearance_violations"] == report["collisions"] == report["limit_violations"] == 0
    atomic_write_text(out / "report.json", json.dumps(report, indent=1, default=float))
    write_plots(out, scenario, episodes[0], bus, cycle_s, load)
    atomic_write_text(out / "report.md", markdown(report, bus))
    return report
