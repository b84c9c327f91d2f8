"""The garbage collector out of the control cycle's way.

CPython's cyclic collector stops the whole interpreter while it walks every tracked object; with
MuJoCo, CasADi, canopen and onnxruntime loaded that is millions of them, and a full (generation 2)
collection measured 58-156 ms on this machine, in a 10 ms cycle. It came at random cycles and was
behind both the realtime runs' ~80 ms stalls and the drives' heartbeat consumer tripping in lockstep
runs (the controller's heartbeat thread waits for the interpreter too).

`gc.freeze()` after start-up moves everything alive into a permanent generation the collector no
longer walks; the loop's own garbage (a few objects a cycle) is still collected, in microseconds.
This is the standard treatment for a long-lived Python service with a large start-up heap.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Run the block with everything allocated before it exempt from garbage collection.

    No `gc.collect()` first, although that would keep start-up garbage out of the permanent
    generation: with one, the realtime HIL test (the arm in its own process on the udp_multicast bus)
    lost every start-up SDO answer whenever it ran beside other tests, 4 runs of 4; without it, none.
    Collecting something an earlier run left (a bus's finalizer) is the likely reason; not proven."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
