"""Real-time scheduling for a control loop on Linux: SCHED_FIFO where the process may have it.

A fixed-rate loop on a general-purpose kernel misses its deadlines when the scheduler runs something
else at the moment it should wake (on a shared 2-core machine the period jitter reached 2.4 ms at
p99 under SCHED_OTHER, more than half of a 4 ms cycle). A real controller runs its cycle thread
SCHED_FIFO, usually on PREEMPT_RT; this is the same request on whatever kernel is there. Threads
started inside the block (python-can's notifier, the drives' clock) inherit the policy.

The loop sleeps every cycle, so it cannot starve the machine; the kernel's RT throttling (95 % of
each second by default) is the backstop. Without the permission (CAP_SYS_NICE, an rtprio limit) the
block runs as it is and says why.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator


@contextlib.contextmanager
def realtime_priority(priority: int) -> Iterator[str]:
    """Run the block with the calling thread SCHED_FIFO at `priority` (1-99; 0 leaves scheduling
    alone). Yields what was obtained, for the report: "SCHED_FIFO 50" or "SCHED_OTHER (reason)"."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        yield "SCHED_OTHER (not requested)" if priority <= 0 else "SCHED_OTHER (no sched_setscheduler here)"
        return
    if not 1 <= priority <= 99:
        raise ValueError(f"real-time priority {priority}: SCHED_FIFO takes 1-99")
    old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        yield f"SCHED_OTHER ({exc.strerror or exc})"
        return
    try:
        yield f"SCHED_FIFO {priority}"
    finally:
        os.sched_setscheduler(0, old_policy, old_param)
