"""`hotstick hil`: the controller and the simulated arm on one CAN bus, a report at the end.

Lockstep (and realtime with `--arm-process off`): one process, python-can's in-process virtual bus.
Realtime by default: the simulated arm in a process of its own, the two on python-can's udp_multicast
bus over loopback, as a controller and its drives are separate machines on a real bus.

    runs/hil/NAME/report.json  report.md  bus.log (candump)  telemetry.npz  *.png

report.json: episodes, success_rate, clearance_violations, collisions, limit_violations (counted on
the physics, every physics step), min_clearance_m, faults_injected, faults_handled, stops (cause and
reaction time), cycle_time_us (p50, p99, max), deadline_misses, bus_load (fraction at the bitrate,
from the frames actually sent, worst-case bit stuffing), invariants_ok. Exit status 1 if an invariant
broke.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from core import cia402
from core.io import atomic_write_bytes, atomic_write_text
from core.scenario import Scenario
from deploy.can_master import CanMaster, frame_bits_worst_case
from deploy.controller import Controller, ControllerState
from deploy.gc_quiet import frozen_heap
from deploy.onnx_policy import OnnxPolicy
from deploy.scheduling import realtime_priority
from sim.can_arm import REST_RAD_S, SimulatedArm


@contextlib.contextmanager
def _short_gil_slices(on: bool, interval_s: float = 2e-4):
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


UDP_GROUP = "239.74.163.2"
"""Multicast group of the two-process realtime bus (python-can's udp_multicast, over loopback)."""


def _free_udp_port() -> int:
    """A UDP port no socket holds now: one private bus per run, even with runs side by side."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def _arm_stats(arm: SimulatedArm) -> dict:
    """What the report needs from the physics side (counted every physics step)."""
    return {
        "late_physics_cycles": arm.late_cycles,
        "free_physics_cycles": arm.free_cycles,
        "physics_steps": arm.physics_steps,
        "clearance_violations": arm.clearance_violations,
        "collisions": arm.collisions,
        "first_collision": arm.first_collision,
        "line_contact_steps": arm.line_contact_steps,
        "limit_violations": arm.limit_violations,
        "min_clearance_m": arm.min_margin_m if math.isfinite(arm.min_margin_m) else None,
        "at_rest": bool(np.all(np.abs(arm.physics.data.qvel[:6]) < REST_RAD_S)),
        "drive_states": [d.state.value for d in arm.drives],
    }


def _arm_process(conn, scenario: dict, k: int, port: int, cycle_s: float, rt_priority: int) -> None:
    """The simulated arm in its own interpreter, on the udp_multicast bus, until told to stop; then its
    counts back through the pipe. A controller and its drives are separate machines: in one process the
    drives' physics and the controller share one interpreter lock and take turns, on a 2-core machine
    the largest source of missed deadlines."""
    from core.scenario import parse_scenario

    try:
        # The arm's threads (its clock, the bus's notifier) start inside and inherit the priority.
        with realtime_priority(rt_priority) as obtained:
            sc = parse_scenario(scenario)
            ep = sc.episodes[k]
            arm = SimulatedArm(
                sc,
                ep.q0_rad,
                interface="udp_multicast",
                channel=UDP_GROUP,
                cycle_s=cycle_s,
                mode="realtime",
                bus_options={"port": port},
            )
            with arm, frozen_heap():  # the drives' clock must not wait out a full collection either
                arm.set_target_conductor(ep.target_conductor, ep.target_xyz)
                conn.send("ready")
                conn.recv()  # the controller's run is over
        conn.send({**_arm_stats(arm), "arm_scheduling": obtained})
    except Exception as exc:  # report, do not hang the parent
        conn.send({"error": f"{type(exc).__name__}: {exc}"})


@contextlib.contextmanager
def _arm_elsewhere(scenario: Scenario, k: int, cycle_s: float, rt_priority: int):
    """Start the arm's process; yield (bus arguments for the controller, a function returning the
    arm's counts once the run is over)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    ours, theirs = ctx.Pipe()
    port = _free_udp_port()
    args = (theirs, scenario.to_dict(), k, port, cycle_s, rt_priority)
    proc = ctx.Process(target=_arm_process, args=args, daemon=True)
    proc.start()
    try:
        msg = ours.recv() if ours.poll(120) else "no answer in 120 s"
        if msg != "ready":
            raise RuntimeError(f"the simulated arm's process did not start: {msg}")

        def finish() -> dict:
            ours.send("stop")
            got = ours.recv() if ours.poll(30) else {"error": "no counts in 30 s"}
            if "error" in got:
                raise RuntimeError(f"the simulated arm's process failed: {got['error']}")
            return got

        yield {"interface": "udp_multicast", "channel": UDP_GROUP, "bus_options": {"port": port}}, finish
    finally:
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()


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
) -> dict:
    """One episode. With `arm_process` (realtime only) the simulated arm runs in its own process and
    the two meet on python-can's udp_multicast bus over loopback; fault plans need the arm here."""
    ep = scenario.episodes[k]
    policy = OnnxPolicy(policy_path)
    if arm_process:
        if mode != "realtime":
            raise ValueError("the arm runs in its own process only in realtime mode (lockstep needs no wall clock)")
        if plan:
            raise ValueError("fault plans reach into the simulated arm: run them with the arm in this process")
        with (
            _arm_elsewhere(scenario, k, cycle_s, rt_priority) as (bus, finish),
            realtime_priority(rt_priority) as scheduling,
        ):
            with CanMaster(log_path=out / f"bus-{k}.log", log_tap=True, **bus) as master:
                ctl = Controller(scenario, ep, policy, master, cycle_s=cycle_s, mode=mode)
                n0, t_run = len(master.sent_frames), time.perf_counter()
                with _short_gil_slices(True):
                    ctl.run(duration_s)
                run_wall_s = time.perf_counter() - t_run
                frames = master.sent_frames[n0:]  # the bus load of the run, not of the set-up before it
            stats = finish()
        arm_scheduling = stats.pop("arm_scheduling")
        injector = None
    else:
        channel = f"hil-{uuid.uuid4().hex[:8]}"  # one private virtual bus per run
        with (
            realtime_priority(rt_priority if mode == "realtime" else 0) as scheduling,
            SimulatedArm(scenario, ep.q0_rad, channel=channel, cycle_s=cycle_s, mode=mode) as arm,
        ):
            arm.set_target_conductor(ep.target_conductor, ep.target_xyz)
            with CanMaster(channel=channel, log_path=out / f"bus-{k}.log") as master:
                ctl = Controller(scenario, ep, policy, master, cycle_s=cycle_s, mode=mode)
                injector = None
                if plan:
                    from tools.faults import Injector

                    injector = Injector(plan, arm)
                n0, t_run = len(master.sent_frames), time.perf_counter()
                with _short_gil_slices(mode == "realtime"):
                    ctl.run(duration_s, fault_hook=injector)
                run_wall_s = time.perf_counter() - t_run
                if master.bus_off and mode == "lockstep":
                    # The controller can send nothing more, so no SYNC advances the physics: wait out
                    # the drives' heartbeat consumer (wall clock), then let their clock run while
                    # they stop.
                    time.sleep(arm.consumer_timeout_s)
                    deadline = time.monotonic() + 2.0  # a loaded machine may run the watchdog late
                    while time.monotonic() < deadline and any(
                        d.state == cia402.State.OPERATION_ENABLED for d in arm.drives
                    ):
                        time.sleep(0.005)
                    arm.advance(1.0)
                if mode == "lockstep":
                    arm.settle(1.0)
                frames = master.sent_frames[n0:]
        stats = _arm_stats(arm)
        arm_scheduling = scheduling  # one process: the arm's threads share the controller's
    cycles = len(ctl.telemetry.t_s)
    # Bus time: cycles x period in lockstep; in realtime the wall time the run took (the drives
    # send on their own clock, enabling included).
    sim_s = max(cycles, 1) * cycle_s if mode == "lockstep" else run_wall_s
    heartbeat_bits = 7 * frame_bits_worst_case(1) * sim_s / 0.05  # 6 drives at 100 ms, controller at 50 ms
    bits = sum(frame_bits_worst_case(n) for _, n in frames) + heartbeat_bits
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
        "bus_bits": bits,
        "sim_s": sim_s,
        "rejected_frames": master.fb.rejected,
        "emcy": master.emcy,
        "done": ctl.state in (ControllerState.DONE, ControllerState.FAULT),
        "faults_injected": [] if injector is None else [f.kind for f, _ in injector.injected],
        "faults": [] if injector is None else injector.outcomes(),
        "arm_process": arm_process,
        "scheduling": {"controller": scheduling, "arm": arm_scheduling},
    }


def _plots(out: Path, scenario: Scenario, k: int, bitrate: int, cycle_s: float, load: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from core.robot import DQ_MAX_RAD_S

    tel = np.load(out / f"telemetry-{k}.npz")
    t = tel["t_s"]
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    ax.plot(t, np.minimum(tel["min_margin_m"], 2.0), label="closest conductive capsule beyond the MAD")
    ax.axhline(0.0, color="r", lw=1, label=f"MAD ({scenario.clearance_m:.2f} m)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("margin (m)")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "clearance.png")
    plt.close(fig)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), dpi=110, sharex=True)
    axes[0].plot(t, tel["q_rad"])
    axes[0].set_ylabel("q (rad)")
    axes[1].plot(t, tel["dq_rad_s"])
    for lim in np.unique(DQ_MAX_RAD_S):
        axes[1].axhline(lim, color="r", lw=0.8)
        axes[1].axhline(-lim, color="r", lw=0.8)
    axes[1].set_ylabel("dq (rad/s)")
    axes[1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out / "joints.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.hist(tel["compute_us"], bins=60)
    ax.axvline(cycle_s * 1e6, color="r", label=f"period {cycle_s * 1e6:.0f} us")
    ax.set_xlabel("cycle compute (us)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "cycle_time.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(4, 3.5), dpi=110)
    ax.bar(["bus load"], [100 * load])
    ax.axhline(70, color="r", lw=1, label="70 % ceiling")
    ax.set_ylabel(f"% of {bitrate / 1e6:g} Mbit/s")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "bus_load.png")
    plt.close(fig)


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
    duration_s: float,
    cycle_s: float,
    bitrate: int = 1_000_000,
    plan: list | None = None,
    mode: str = "lockstep",
    progress=None,
    arm_process: bool = False,
    rt_priority: int = 0,
) -> dict:
    """Episodes through the harness; report.json, report.md, plots. `rt_priority` (realtime only):
    SCHED_FIFO priority of the controller and the simulated arm, 0 to leave the scheduler alone."""
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for i, k in enumerate(episodes):
        runs.append(run_episode(scenario, k, policy, out, duration_s, cycle_s, plan, mode, arm_process, rt_priority))
        if progress is not None:
            progress(i + 1, len(episodes), runs[-1])
    compute = np.concatenate([np.array(r["compute_us"]) for r in runs])
    load = sum(r["bus_bits"] for r in runs) / (sum(r["sim_s"] for r in runs) * bitrate)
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
        "cycle_time_us": {
            "p50": float(np.median(compute)),
            "p99": float(np.percentile(compute, 99)),
            "max": float(compute.max()),
        },
        # Lockstep: cycles whose compute exceeded the period (the schedule waits for the physics);
        # realtime: cycles whose work ran past the next cycle's start on the wall clock.
        "deadline_misses": (
            int(np.sum(compute > cycle_s * 1e6)) if mode == "lockstep" else sum(r["overruns"] for r in runs)
        ),
        "cycles": int(compute.size),
        "period_jitter_us": _jitter(runs, cycle_s) if mode == "realtime" else None,
        "late_physics_cycles": sum(r["late_physics_cycles"] for r in runs),
        # Realtime: drive cycles their own clock started because no SYNC came within the grace.
        "free_physics_cycles": sum(r["free_physics_cycles"] for r in runs),
        "bus_load": load,
        "rejected_frames": sum(r["rejected_frames"] for r in runs),
        "per_episode": [{k: v for k, v in r.items() if k not in ("compute_us", "period_us")} for r in runs],
    }
    report["invariants_ok"] = report["clearance_violations"] == report["collisions"] == report["limit_violations"] == 0
    atomic_write_text(out / "report.json", json.dumps(report, indent=1, default=float))
    _plots(out, scenario, episodes[0], bitrate, cycle_s, load)
    md = [
        f"# HIL report: {scenario.name}, {len(runs)} episode(s), {mode} at {1 / cycle_s:g} Hz",
        "",
        f"- success rate {report['success_rate']:.2f}; invariants {'held' if report['invariants_ok'] else 'BROKEN'}",
        f"- clearance violations {report['clearance_violations']}, collisions {report['collisions']}, "
        f"limit violations {report['limit_violations']} (physics steps)",
        f"- cycle compute p50 {report['cycle_time_us']['p50']:.0f} us, p99 {report['cycle_time_us']['p99']:.0f} us, "
        f"max {report['cycle_time_us']['max']:.0f} us; deadline misses {report['deadline_misses']}",
        f"- bus load {100 * load:.1f} % of {bitrate / 1e6:g} Mbit/s (worst-case stuffing)",
        "- stops: "
        + (
            "; ".join(
                f"ep {s['episode']} cycle {s['cycle']}: {s['cause']}"
                + (" (tool on its line)" if s["tool_on_line"] else "")
                for s in report["stops"]
            )
            or "none"
        ),
        f"- the tool touched its target conductor short of the target in {report['line_contact_episodes']} of "
        f"{len(runs)} episode(s) (allowed; a tool held by the line makes the arm lag its setpoints)",
        "",
        "![clearance](clearance.png) ![joints](joints.png) ![cycle time](cycle_time.png) ![bus](bus_load.png)",
        "",
    ]
    atomic_write_bytes(out / "report.md", "\n".join(md).encode())
    return report
