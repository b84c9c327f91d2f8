"""What every bench reports beside its figures: how busy the machine was, and its JSON file.

A bench's figures mean little without the load they were taken under. Each bench opens a
`MachineWatch` around its timed work; it records the load averages at the start and the end and
the CPU time other processes used meanwhile (from /proc/stat, less this process's own), and calls
the machine idle when the others used under a tenth of a core.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

IDLE_OTHERS_CORES = 0.1
"""The machine counts as idle while other processes use less than this many cores on average."""


def _busy_seconds() -> float | None:
    """All CPUs' non-idle time since boot, in seconds (None where /proc/stat is missing)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except OSError:
        return None
    ticks = [int(x) for x in fields]
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)  # idle + iowait
    return (sum(ticks[:8]) - idle) / os.sysconf("SC_CLK_TCK")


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
    _t0: float = 0.0
    _busy0: float | None = None
    _own0: float = 0.0

    def __enter__(self) -> MachineWatch:
        self.load_start = _load()
        self._t0, self._busy0, self._own0 = time.perf_counter(), _busy_seconds(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        wall = time.perf_counter() - self._t0
        busy1, own = _busy_seconds(), time.process_time() - self._own0
        self.load_end = _load()
        if self._busy0 is not None and busy1 is not None and wall > 0:
            self.others_cores = max(0.0, (busy1 - self._busy0 - own) / wall)

    @property
    def idle(self) -> bool | None:
        return None if self.others_cores is None else self.others_cores < IDLE_OTHERS_CORES

    def summary(self) -> dict[str, Any]:
        return {
            "idle": self.idle,
            "others_cores": None if self.others_cores is None else round(self.others_cores, 2),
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
