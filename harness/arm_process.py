"""The simulated arm in a process of its own, for realtime HIL runs.

A controller and its drives are separate machines on a real bus. In one process the drives' physics,
python-can's notifier threads and the controller share one interpreter lock and take turns: on a
2-core machine the largest source of missed deadlines. Here the arm runs in its own interpreter and
the two meet on python-can's `udp_multicast` bus over loopback, a free port per run so that runs side
by side do not hear each other.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from hotstick.core.can_frames import BusConfig
from hotstick.core.robot import N_JOINTS
from hotstick.core.scenario import Scenario, parse_scenario
from hotstick.deploy.gc_quiet import frozen_heap
from hotstick.deploy.scheduling import realtime_priority
from hotstick.sim.can_arm import REST_RAD_S, SimulatedArm

UDP_GROUP = "239.74.163.2"
"""Multicast group of the two-process realtime bus (python-can's udp_multicast, over loopback)."""


def _free_udp_port() -> int:
    """A UDP port no socket holds now: one private bus per run, even with runs side by side."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def arm_stats(arm: SimulatedArm) -> dict:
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
        "at_rest": bool(np.all(np.abs(arm.physics.data.qvel[:N_JOINTS]) < REST_RAD_S)),
        "drive_states": [d.state.value for d in arm.drives],
    }


def _arm_process(
    conn, scenario: dict, k: int, port: int, cycle_s: float, rt_priority: int, rates: tuple[int, int | None]
) -> None:
    """The simulated arm in its own interpreter, on the udp_multicast bus, until told to stop; then its
    counts back through the pipe."""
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
                bus=BusConfig(*rates),
                cycle_s=cycle_s,
                mode="realtime",
                bus_options={"port": port},
            )
            with arm, frozen_heap():  # the drives' clock must not wait out a full collection either
                arm.set_target_conductor(ep.target_conductor, ep.target_xyz)
                conn.send("ready")
                conn.recv()  # the controller's run is over
        conn.send({**arm_stats(arm), "arm_scheduling": obtained})
    except Exception as exc:  # report, do not hang the parent
        conn.send({"error": f"{type(exc).__name__}: {exc}"})


@contextlib.contextmanager
def arm_elsewhere(scenario: Scenario, k: int, cycle_s: float, rt_priority: int, bus: BusConfig | None = None):
    """Start the arm's process; yield (bus arguments for the controller, a function returning the
    arm's counts once the run is over)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    ours, theirs = ctx.Pipe()
    port = _free_udp_port()
    bus = bus or BusConfig()
    args = (theirs, scenario.to_dict(), k, port, cycle_s, rt_priority, (bus.bitrate, bus.data_bitrate))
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
