"""What every bench reports beside its figures: how busy the machine was, and its JSON file.

A bench's figures mean little without the load they were taken under. Each bench opens a
`MachineWatch` around its timed work; it records the load averages at the start and the end, the
CPU time other processes used meanwhile (from /proc/stat, less this process's own) and the share the
hypervisor stole, and calls the machine idle when the others used under a tenth of a core and under
5 % was stolen.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hotstick.core.cpu_times import CpuTimes, cpu_times, steal_fraction

IDLE_OTHERS_CORES = 0.1
"""The machine counts as idle while other processes use less than this many cores on average..."""
IDLE_STEAL = 0.05
"""... and the hypervisor steals less than this share of the CPU time (`core.cpu_times`)."""


def _load() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


@dataclass
class MachineWatch:
    """Context manager: the machine's load over a bench's timed work (`summary()` after exit)."""

    load_start: list[float] = field(default_factory=list)
    load_end: list[float] = field(default_factory=list)
    others_cores: float | None = None
    """Average cores used by other processes while the bench ran."""
    steal: float | None = None
    """Share of the CPU time the hypervisor took meanwhile."""
    _t0: float = 0.0
    _cpu0: CpuTimes | None = None
    _own0: float = 0.0

    def __enter__(self) -> MachineWatch:
        self.load_start = _load()
        self._t0, self._cpu0, self._own0 = time.perf_counter(), cpu_times(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        wall = time.perf_counter() - self._t0
        cpu1, own = cpu_times(), time.process_time() - self._own0
        self.load_end = _load()
        if self._cpu0 is not None and cpu1 is not None and wall > 0:
            self.others_cores = max(0.0, (cpu1.busy_s - self._cpu0.busy_s - own) / wall)
            self.steal = steal_fraction(self._cpu0, cpu1)

    @property
    def idle(self) -> bool | None:
        if self.others_cores is None:
            return None
        return self.others_cores < IDLE_OTHERS_CORES and (self.steal or 0.0) < IDLE_STEAL

    def summary(self) -> dict[str, Any]:
        return {
            "idle": self.idle,
            "others_cores": None if self.others_cores is None else round(self.others_cores, 2),
            "cpu_steal": None if self.steal is None else round(self.steal, 3),
            "load_average_start": self.load_start,
            "load_average_end": self.load_end,
            "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
        }

    def line(self) -> str:
        """One printed line: idle or not, and the load averages."""
        if self.others_cores is None:
            state = "machine load unknown"
        else:
            state = f"{'idle' if self.idle else 'busy'} machine: other processes used {self.others_cores:.2f} cores"
            if self.steal is not None:
                state += f", the hypervisor stole {100 * self.steal:.0f} % of the CPU time"
        return f"{state}; load average {self.load_start[:1]} at the start, {self.load_end[:1]} at the end"


def write_bench_json(path: Path | str | None, bench: str, figures: dict[str, Any], watch: MachineWatch) -> None:
    """`figures` with the bench's name, the machine's load and the code version, written atomically."""
    if path is None:
        return
    from hotstick.core.io import atomic_write_text
    from hotstick.learn.run_files import code_version

    doc = {"bench": bench, **figures, "machine": watch.summary(), "code_version": code_version()}
    atomic_write_text(Path(path), json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}")
