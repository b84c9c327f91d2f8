"""A bus analyser in a process of its own: the candump log of a realtime HIL run with the arm elsewhere.

On a real bus the log comes from an analyser, a separate device listening on the wires. Written from
the controller's process, the log needs a second, listen-only bus object there: every frame is
received twice, unpacked twice and formatted once more, in threads that take the interpreter lock the
controller's cycle needs (at 250 Hz, 13 frames a cycle and more than 3,000 a second). Here a process
of its own joins the same udp_multicast group and writes the log; the controller's process only
controls.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from pathlib import Path

import can

from hotstick.core.can_frames import BusConfig

QUIET_S = 0.05
"""After the run, the log is closed once the bus has been quiet this long (frames still on their way)."""
DRAIN_LIMIT_S = 1.0
"""... or after this long at most."""


class _LastFrame(can.Listener):
    """When the last frame arrived."""

    def __init__(self) -> None:
        self.at = time.monotonic()

    def on_message_received(self, msg: can.Message) -> None:
        self.at = time.monotonic()


def _analyser_process(conn, parent_pid: int, path: str, bus_kwargs: dict) -> None:
    """Listen on the bus and log every frame until told to stop (or the parent is gone), then drain;
    says "ready" once listening, or why not."""
    from hotstick.harness.backend import die_with_parent

    die_with_parent(parent_pid)
    try:
        bus = can.Bus(**bus_kwargs)
    except Exception as exc:  # the parent reports it; nothing was written
        conn.send(f"{type(exc).__name__}: {exc}")
        return
    last = _LastFrame()
    logger = can.Logger(path)
    notifier = can.Notifier(bus, [logger, last])
    try:
        conn.send("ready")
        with contextlib.suppress(EOFError):
            conn.recv()
        t_stop = time.monotonic()
        while time.monotonic() - last.at < QUIET_S and time.monotonic() - t_stop < DRAIN_LIMIT_S:
            time.sleep(QUIET_S / 5)
    finally:
        notifier.stop()
        logger.stop()
        bus.shutdown()


@contextlib.contextmanager
def bus_log_elsewhere(path: Path, interface: str, channel: str, bus: BusConfig, bus_options: dict) -> Iterator[None]:
    """Log the bus `interface`/`channel` to `path` (candump format) from a process of its own, from
    before the block starts to after its last frame (the log is closed when the block ends).
    RuntimeError when the analyser cannot join the bus."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    ours, theirs = ctx.Pipe()
    kwargs = {"interface": interface, "channel": channel, **bus.python_can_options(), **bus_options}
    proc = ctx.Process(target=_analyser_process, args=(theirs, os.getpid(), str(path), kwargs), daemon=True)
    proc.start()
    try:
        msg = ours.recv() if ours.poll(60) else "no answer in 60 s"
        if msg != "ready":
            raise RuntimeError(f"the bus analyser's process did not start: {msg}")
        yield
    finally:
        with contextlib.suppress(OSError):
            ours.send("stop")
        proc.join(timeout=DRAIN_LIMIT_S + 10)
        if proc.is_alive():
            proc.kill()


__all__ = ["bus_log_elsewhere"]
