"""This machine's CPU time counters (/proc/stat): how much of the CPUs' time went to work, to idling,
and to the hypervisor.

Steal is time a virtual CPU was ready to run while the host ran something else. A fixed-rate loop
cannot meet its deadlines through it, and a bench's timings stretch with it, however idle the guest
looks: during one 250 Hz realtime HIL run on this 2-core virtual machine a third of the CPU time was
stolen, and a fifth of the cycles missed their deadline.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class CpuTimes:
    """All CPUs' time since boot, seconds."""

    busy_s: float
    """user + nice + system + irq + softirq."""
    idle_s: float
    """idle + iowait."""
    steal_s: float


def cpu_times() -> CpuTimes | None:
    """The counters now (None where /proc/stat is missing or unreadable)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
        ticks = [int(x) for x in fields[:8]] + [0] * max(0, 8 - len(fields))
    except (OSError, ValueError, IndexError):
        return None
    hz = os.sysconf("SC_CLK_TCK")
    user, nice, system, idle, iowait, irq, softirq, steal = ticks[:8]
    return CpuTimes((user + nice + system + irq + softirq) / hz, (idle + iowait) / hz, steal / hz)


def steal_fraction(start: CpuTimes | None, end: CpuTimes | None) -> float | None:
    """The share of all CPU time between two readings that the hypervisor took (None if unknown)."""
    if start is None or end is None:
        return None
    total = (end.busy_s - start.busy_s) + (end.idle_s - start.idle_s) + (end.steal_s - start.steal_s)
    return (end.steal_s - start.steal_s) / total if total > 0 else None


__all__ = ["CpuTimes", "cpu_times", "steal_fraction"]
