"""What `hotstick hil` writes beside report.json: report.md and the plots of the first episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hotstick.core.can_frames import BusConfig
from hotstick.core.robot import DQ_MAX_RAD_S
from hotstick.core.scenario import Scenario


def bus_label(bus: BusConfig) -> str:
    """The bus in words: classic CAN at its rate, or CAN FD at its two rates."""
    if bus.data_bitrate is None:
        return f"classic CAN at {bus.bitrate / 1e6:g} Mbit/s"
    return f"CAN FD at {bus.bitrate / 1e6:g} / {bus.data_bitrate / 1e6:g} Mbit/s"


def write_plots(out: Path, scenario: Scenario, k: int, bus: BusConfig, cycle_s: float, load: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    ax.set_ylabel(f"% of the bus's time ({bus_label(bus)})", fontsize=8)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "bus_load.png")
    plt.close(fig)


def markdown(report: dict, bus: BusConfig) -> str:
    """report.md: the outcome, the invariants, cycle times, bus load and every stop."""
    load = report["bus_load"]
    md = [
        f"# HIL report: {report['scenario']}, {report['episodes']} episode(s), {report['mode']} at "
        f"{1 / report['cycle_s']:g} Hz",
        "",
        f"- success rate {report['success_rate']:.2f}; invariants {'held' if report['invariants_ok'] else 'BROKEN'}",
        f"- clearance violations {report['clearance_violations']}, collisions {report['collisions']}, "
        f"limit violations {report['limit_violations']} (physics steps)",
        f"- cycle compute p50 {report['cycle_time_us']['p50']:.0f} us, p99 {report['cycle_time_us']['p99']:.0f} us, "
        f"max {report['cycle_time_us']['max']:.0f} us; deadline misses {report['deadline_misses']}"
        + (
            f" (the hypervisor took {100 * report['cpu_steal']:.0f} % of the CPU time meanwhile)"
            if report["mode"] == "realtime" and report.get("cpu_steal") is not None
            else ""
        ),
        f"- bus load {100 * load:.1f} % of {bus_label(bus)} (worst-case stuffing)",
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
        f"{report['episodes']} episode(s) (allowed; a tool held by the line makes the arm lag its setpoints)",
        "",
        "![clearance](clearance.png) ![joints](joints.png) ![cycle time](cycle_time.png) ![bus](bus_load.png)",
        "",
    ]
    return "\n".join(md)
