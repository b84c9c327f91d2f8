"""CANopen master for the six joint drives, on any python-can bus (virtual here, socketcan/can0 on a
real arm, by configuration alone).

Classic CAN by default; with `BusConfig.data_bitrate`, CAN FD (CANopen FD): the same commands in FD
frames with the bit rate switched, and one 16-byte feedback frame per drive (`core.can_frames`).

Start-up: NMT pre-operational, identity and mode checks over SDO, the drives' heartbeat consumer
pointed at this controller, controller heartbeat produced, NMT start, then the CiA 402 enable
sequence with timeouts and a first command equal to the measured position. Per cycle: command
frames (controlword, target position, alive counter, CRC), then SYNC; feedback frames are checked on
arrival (CRC, counter) and time-stamped, so the loop can refuse stale or corrupted feedback.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import canopen
import numpy as np

from hotstick.core import cia402
from hotstick.core.can_frames import (
    CLASSIC_FRAME_LEN,
    COMMAND_BASE,
    CONTROLLER_NODE_ID,
    EDS_PATH,
    FD_FEEDBACK_LEN,
    FEEDBACK_BASE,
    NODE_IDS,
    SYNC_COB,
    VELOCITY_BASE,
    BusConfig,
    Checked,
    E2EReceiver,
    counts_to_rad,
    pack_command,
    protect,
    rad_to_counts,
    unpack_feedback,
    unpack_feedback_fd,
    unpack_velocity,
)
from hotstick.core.robot import N_JOINTS

EXPECTED_DEVICE_TYPE = 0x00020192
EXPECTED_PRODUCT = 0x402
_HEARTBEAT = (0x700 + CONTROLLER_NODE_ID, bytes([0x05]))
"""The controller's heartbeat frame: its COB id and its NMT state (operational)."""


class StartupError(RuntimeError):
    """A drive did not answer, is not what the controller expects, or would not enable."""


@dataclass
class Feedback:
    """The latest checked feedback of every joint."""

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    statusword: np.ndarray
    error_code: np.ndarray
    stamp_s: np.ndarray
    """Monotonic time each joint's position frame arrived (nan: never)."""
    rejected: int = 0
    lost: int = 0


class CanMaster:
    """The controller's side of the bus. A context manager; `close` is safe twice."""

    def __init__(
        self,
        *,
        interface: str = "virtual",
        channel: str = "hotstick",
        bus: BusConfig | None = None,
        heartbeat_ms: int = 50,
        consumer_timeout_ms: int = 150,
        log_path: Path | None = None,
        bus_options: dict | None = None,
    ) -> None:
        """`bus_options`: further arguments of python-can's bus (e.g. `port` of `udp_multicast`).
        `log_path`: the candump log of every frame, the controller's own included (the bus returns
        them); on a bus that does not (udp_multicast) a bus analyser logs instead
        (`harness.bus_analyser`). `bus`: the rates, classic CAN at 1 Mbit/s by default."""
        self.network = canopen.Network()
        self._logger = None
        self.bus = bus or BusConfig()
        options = {**self.bus.python_can_options(), **(bus_options or {})}
        if log_path is not None:
            self._logger = can.Logger(str(log_path))  # .log: candump format
            self.network.listeners.append(self._logger)
        # Own frames come back to the logger too, so the log holds every frame.
        echo = self._logger is not None
        self.network.connect(interface=interface, channel=channel, receive_own_messages=echo, **options)
        self.nodes = {i: self.network.add_node(i, str(EDS_PATH)) for i in NODE_IDS}
        feedback_len = FD_FEEDBACK_LEN if self.bus.fd else CLASSIC_FRAME_LEN
        self._rx = {i: E2EReceiver(FEEDBACK_BASE + i, feedback_len) for i in NODE_IDS}
        self._rxv = {i: E2EReceiver(VELOCITY_BASE + i) for i in NODE_IDS}
        nan = np.full(N_JOINTS, np.nan)
        self.fb = Feedback(nan.copy(), nan.copy(), np.zeros(N_JOINTS, int), np.zeros(N_JOINTS, int), nan.copy())
        self._tx_counter = {i: 0 for i in NODE_IDS}
        self._lock = threading.Lock()
        self._cycle_event = threading.Event()
        self._fresh = set()
        self.heartbeat_ms, self.consumer_timeout_ms = heartbeat_ms, consumer_timeout_ms
        self._hb_task = None
        self._hb_on = False
        self._hb_cycle_s: float | None = None
        self._hb_elapsed_s = 0.0
        self.sent_frames: list[tuple[int, int, bool]] = []
        """(cob id, data length, FD frame) of every cyclic frame on the bus, for its load."""
        self.emcy: list[tuple[int, int]] = []
        self.bus_off: str | bool = False
        """False, or why the bus refused a frame (latched)."""
        for i in NODE_IDS:
            self.network.subscribe(FEEDBACK_BASE + i, self._on_feedback)
            if not self.bus.fd:  # on FD the feedback frame carries the velocity; TPDO2 is not sent
                self.network.subscribe(VELOCITY_BASE + i, self._on_velocity)
            self.network.subscribe(0x80 + i, self._on_emcy)
        self._closed = False

    # -- receive -------------------------------------------------------------------------------
    def _on_feedback(self, cob: int, data: bytearray, ts: float) -> None:
        i = cob - FEEDBACK_BASE
        c = self._rx[i].check(bytes(data))
        self.sent_frames.append((cob, len(data), self.bus.fd))
        with self._lock:
            if not self._accept(c):
                return
            if self.bus.fd:  # one frame carries the velocity too
                sw, pos, v, err = unpack_feedback_fd(c.payload)
                self.fb.dq_rad_s[i - 1] = counts_to_rad(v)
                self.fb.error_code[i - 1] = err
                self._arrived((i, 1))
            else:
                sw, pos = unpack_feedback(c.payload)
            self.fb.statusword[i - 1] = sw
            self.fb.q_rad[i - 1] = counts_to_rad(pos)
            self.fb.stamp_s[i - 1] = time.monotonic()
            self._arrived((i, 0))

    def _on_velocity(self, cob: int, data: bytearray, ts: float) -> None:
        i = cob - VELOCITY_BASE
        c = self._rxv[i].check(bytes(data))
        self.sent_frames.append((cob, len(data), False))
        with self._lock:
            if not self._accept(c):
                return
            v, err = unpack_velocity(c.payload)
            self.fb.dq_rad_s[i - 1] = counts_to_rad(v)
            self.fb.error_code[i - 1] = err
            self._arrived((i, 1))

    def _accept(self, c: Checked) -> bool:
        """Count a checked frame (under the lock): refused, or used with the frames lost before it."""
        if not c.usable:
            self.fb.rejected += 1
            return False
        self.fb.lost += c.lost
        return True

    def _arrived(self, frame: tuple[int, int]) -> None:
        """A cycle's feedback is complete with both frames of every drive: the velocity frame follows
        the position frame, and a cycle taken on the last position frame alone read the last joint's
        previous velocity whenever its frame was still on its way (lockstep runs differed under load)."""
        self._fresh.add(frame)
        if len(self._fresh) == 2 * N_JOINTS:
            self._cycle_event.set()

    def _on_emcy(self, cob: int, data: bytearray, ts: float) -> None:
        code = int.from_bytes(bytes(data[:2]), "little")
        if code:
            self.emcy.append((cob - 0x80, code))

    # -- start-up ------------------------------------------------------------------------------
    def start(self, timeout_s: float = 2.0) -> None:
        """NMT, identity and mode checks, heartbeats, NMT start. Raises StartupError naming the node.
        `timeout_s`: how long one SDO request may go unanswered (two tries of half each). canopen's own
        0.3 s is short for a drive that is still starting or a busy machine: in a fresh-clone test run
        (two test workers and the arm's own process on two cores) node 1's first answer came too late."""
        for i, node in self.nodes.items():
            node.sdo.RESPONSE_TIMEOUT = timeout_s / 2
            node.sdo.MAX_RETRIES = 1
            try:
                device = node.sdo[0x1000].raw
                product = node.sdo[0x1018][2].raw
                mode = node.sdo[0x6060].raw
                node.sdo[0x1016][1].raw = (CONTROLLER_NODE_ID << 16) | self.consumer_timeout_ms
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
                raise StartupError(f"node {i}: no SDO answer ({exc})") from None
            if device != EXPECTED_DEVICE_TYPE or product != EXPECTED_PRODUCT:
                raise StartupError(
                    f"node {i}: device type {device:#x} product {product:#x}, expected "
                    f"{EXPECTED_DEVICE_TYPE:#x} / {EXPECTED_PRODUCT:#x}"
                )
            if mode != cia402.MODE_CYCLIC_SYNC_POSITION:
                raise StartupError(f"node {i}: mode of operation {mode}, expected cyclic synchronous position (8)")
        self.resume_heartbeat()
        for node in self.nodes.values():
            node.nmt.state = "OPERATIONAL"
        time.sleep(0.02)

    def heartbeat_on_cycles(self, cycle_s: float) -> None:
        """Lockstep: produce the heartbeat on the controller's cycle clock, with the SYNC of each cycle
        that completes a heartbeat period (every `cycle_s` of `sync` counts), not from a wall-clock
        thread. In lockstep the drives count time in cycles too: a heartbeat thread starved on a
        loaded machine would otherwise miss beats the controller never missed."""
        beating = self._hb_on
        self.pause_heartbeat()
        self._hb_cycle_s = cycle_s
        if beating:
            self.resume_heartbeat()

    def resume_heartbeat(self) -> None:
        """Produce the controller's heartbeat (NMT state operational) every heartbeat_ms, one now
        (one task, however often it is called: a re-armed run starts the master again)."""
        self.pause_heartbeat()
        self._hb_on = True
        if self._hb_cycle_s is None:
            self._hb_task = self.network.send_periodic(*_HEARTBEAT, self.heartbeat_ms / 1000)
        else:
            self._hb_elapsed_s = 0.0
            self._send(*_HEARTBEAT)

    def pause_heartbeat(self) -> None:
        """Stop the heartbeat (a stalled controller, for fault injection)."""
        self._hb_on = False
        if self._hb_task is not None:
            with contextlib.suppress(can.CanError, OSError):  # the bus is already gone: nothing is sent
                self._hb_task.stop()
            self._hb_task = None

    def enable(self, cycle, timeout_cycles: int = 200, admit=None) -> np.ndarray | None:
        """The CiA 402 enable sequence; each step repeated until every drive reports it. `cycle` sends
        one cycle (commands then SYNC). Returns the measured position the first command equals.
        `admit(q)`, when given, sees that position first, with every drive still disabled: False
        ends here (None returned, nothing enabled)."""
        fb = cycle(None, cia402.DISABLE_VOLTAGE)
        if fb is None or np.any(np.isnan(fb.q_rad)):
            raise StartupError("no position feedback from every drive")
        q = fb.q_rad.copy()
        if admit is not None and not admit(q.copy()):
            return None
        if any(cia402.state_of(int(w)) == cia402.State.FAULT for w in fb.statusword):
            cycle(q, cia402.FAULT_RESET)
        for cw, want in (
            (cia402.SHUTDOWN, cia402.State.READY_TO_SWITCH_ON),
            (cia402.SWITCH_ON, cia402.State.SWITCHED_ON),
            (cia402.ENABLE_OPERATION, cia402.State.OPERATION_ENABLED),
        ):
            for _ in range(timeout_cycles):
                fb = cycle(q, cw)
                if all(cia402.state_of(int(w)) == want for w in fb.statusword):
                    break
            else:
                bad = [i for i, w in zip(NODE_IDS, fb.statusword) if cia402.state_of(int(w)) != want]
                raise StartupError(f"nodes {bad} did not reach '{want.value}' within {timeout_cycles} cycles")
        return q

    # -- cycle ---------------------------------------------------------------------------------
    def send_commands(self, q_target_rad: np.ndarray | None, controlword: int) -> None:
        for k, i in enumerate(NODE_IDS):
            target = 0 if q_target_rad is None or not math.isfinite(q_target_rad[k]) else rad_to_counts(q_target_rad[k])
            cob = COMMAND_BASE + i
            data = protect(pack_command(controlword, target), self._tx_counter[i], cob)
            if not self._send(cob, data, fd=self.bus.fd):
                return
            self._tx_counter[i] += 1
            self.sent_frames.append((cob, 8, self.bus.fd))

    def sync(self) -> None:
        """End the cycle: the heartbeat when due on the cycle clock (`heartbeat_on_cycles`), then SYNC."""
        with self._lock:
            self._fresh.clear()
            self._cycle_event.clear()
        if self._hb_on and self._hb_cycle_s is not None:
            self._hb_elapsed_s += self._hb_cycle_s
            if self._hb_elapsed_s >= self.heartbeat_ms / 1000 - 1e-9:  # a period on average, at most a cycle more
                self._hb_elapsed_s -= self.heartbeat_ms / 1000
                self._send(*_HEARTBEAT)
        if self._send(SYNC_COB, b""):
            self.sent_frames.append((SYNC_COB, 0, False))

    def send_raw(self, cob: int, data: bytes, fd: bool = False) -> None:
        """Put one frame with an 11-bit id on the bus as it is (an FD frame with the bit rate switched,
        with `fd`), without this master's bookkeeping: its own frames and injected faults."""
        if not fd:
            self.network.send_message(cob, data)
            return
        msg = can.Message(arbitration_id=cob, data=data, is_extended_id=False, is_fd=True, bitrate_switch=True)
        with self.network.send_lock:
            self.network.bus.send(msg)
        self.network.check()

    def _send(self, cob: int, data: bytes, fd: bool = False) -> bool:
        """Send one frame (`send_raw`); a bus that refuses it (bus-off, interface down) latches
        `bus_off`: the controller must stop and the drives' heartbeat consumers take over."""
        if self.bus_off:
            return False
        try:
            self.send_raw(cob, data, fd)
        except (can.CanError, OSError) as exc:
            self.bus_off = f"{type(exc).__name__}: {exc}"
            self.pause_heartbeat()
            return False
        return True

    def wait_feedback(self, timeout_s: float) -> bool:
        return self._cycle_event.wait(timeout_s)

    def snapshot(self) -> Feedback:
        with self._lock:
            f = self.fb
            return Feedback(
                f.q_rad.copy(),
                f.dq_rad_s.copy(),
                f.statusword.copy(),
                f.error_code.copy(),
                f.stamp_s.copy(),
                f.rejected,
                f.lost,
            )

    # -- lifecycle -----------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._hb_task is not None:
            self._hb_task.stop()
        try:
            self.network.disconnect()
        except can.CanOperationError:
            # After bus-off the notifier's receive thread meets the dead interface; canopen re-raises
            # that at disconnect (or not, depending on which thread got there first). The fault is
            # already on record (`bus_off`); closing must still release the logger.
            if not self.bus_off:
                raise
        if self._logger is not None:
            self._logger.stop()

    def __enter__(self) -> CanMaster:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
