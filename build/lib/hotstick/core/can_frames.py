"""The cyclic CAN frames between controller and drives, and their end-to-end protection.

Every cyclic PDO is 8 bytes: 6 bytes of payload, then an alive counter and a CRC, after AUTOSAR E2E
profile 1 (CRC-8 SAE J1850 over a 16-bit data id and the payload; a 4-bit counter 0..14 that
increments by one per frame). A receiver refuses a frame whose CRC does not match and counts the
frames lost between two counters; a repeated counter is a replayed or stuck frame.

    command  (controller -> drive, RPDO1, COB-ID 0x200 + node): controlword u16, target position i32
    feedback (drive -> controller, TPDO1, COB-ID 0x180 + node): statusword u16, actual position i32
    velocity (drive -> controller, TPDO2, COB-ID 0x280 + node): actual velocity i32, error code u16

Positions are encoder counts: 2^20 counts per joint revolution (a 20-bit absolute encoder, as on
UR-class joints); velocities in counts per second.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

COUNTS_PER_REV = 1 << 20
COUNTER_MODULO = 15  # E2E profile 1: 0..14; 15 is reserved
MAX_DELTA_COUNTER = 3  # at most two frames lost in a row are tolerated as LOST

COMMAND_BASE, FEEDBACK_BASE, VELOCITY_BASE = 0x200, 0x180, 0x280
SYNC_COB = 0x080
NODE_IDS = (1, 2, 3, 4, 5, 6)
"""One drive per joint, base to wrist 3."""
CONTROLLER_NODE_ID = 0x7F
"""The controller's node id (its heartbeat is 0x77F; the drives' heartbeat consumers watch it)."""
EDS_PATH = Path(__file__).resolve().parent / "assets" / "hotstick_cia402_drive.eds"
"""The drives' object dictionary, shipped with the package."""


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _crc8_table()


def crc8_sae_j1850(data: bytes, data_id: int) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final xor 0xFF) over the data id (low, high) and data."""
    crc = 0xFF
    for b in (data_id & 0xFF, (data_id >> 8) & 0xFF, *data):
        crc = _TABLE[crc ^ b]
    return crc ^ 0xFF


def rad_to_counts(q_rad: float) -> int:
    return round(q_rad / (2 * math.pi) * COUNTS_PER_REV)


def counts_to_rad(counts: int) -> float:
    return counts * (2 * math.pi) / COUNTS_PER_REV


class FrameError(IntEnum):
    OK = 0
    LENGTH = 1
    CRC = 2
    REPEATED = 3
    """Same counter as the last frame: replayed or stuck."""
    LOST = 4
    """Counter jumped: frames were lost in between (the count is in `lost`); the payload is current."""
    WRONG_SEQUENCE = 5
    """Counter moved by more than MAX_DELTA_COUNTER: an old (delayed) frame or a counter jump. Not
    used; the receiver keeps its last good counter (E2E profile 1's MaxDeltaCounter)."""


@dataclass(frozen=True)
class Checked:
    error: FrameError
    payload: bytes
    counter: int
    lost: int = 0

    @property
    def usable(self) -> bool:
        """The payload is current (frames lost before it are counted in `lost`); else it is refused."""
        return self.error in (FrameError.OK, FrameError.LOST)


def protect(payload: bytes, counter: int, data_id: int) -> bytes:
    """6 payload bytes -> 8 bytes with the counter and the CRC."""
    if len(payload) != 6:
        raise ValueError(f"payload of {len(payload)} bytes; cyclic frames carry 6")
    body = payload + bytes([counter % COUNTER_MODULO])
    return body + bytes([crc8_sae_j1850(body, data_id)])


class E2EReceiver:
    """Checks one stream of protected frames (one data id); remembers the last counter."""

    def __init__(self, data_id: int) -> None:
        self.data_id = data_id
        self.last: int | None = None

    def check(self, frame: bytes) -> Checked:
        if len(frame) != 8:
            return Checked(FrameError.LENGTH, b"", -1)
        body, crc = frame[:7], frame[7]
        counter = body[6] & 0x0F
        if crc8_sae_j1850(body, self.data_id) != crc or counter >= COUNTER_MODULO:
            return Checked(FrameError.CRC, b"", counter)
        last = self.last
        if last is not None:
            step = (counter - last) % COUNTER_MODULO
            if step == 0:
                return Checked(FrameError.REPEATED, body[:6], counter)
            if step > MAX_DELTA_COUNTER:
                return Checked(FrameError.WRONG_SEQUENCE, b"", counter)
            self.last = counter
            if step != 1:
                return Checked(FrameError.LOST, body[:6], counter, lost=step - 1)
        self.last = counter
        return Checked(FrameError.OK, body[:6], counter)


def pack_command(controlword: int, target_counts: int) -> bytes:
    return struct.pack("<Hi", controlword & 0xFFFF, target_counts)


def unpack_command(payload: bytes) -> tuple[int, int]:
    return struct.unpack("<Hi", payload)


def pack_feedback(statusword: int, position_counts: int) -> bytes:
    return struct.pack("<Hi", statusword & 0xFFFF, position_counts)


def unpack_feedback(payload: bytes) -> tuple[int, int]:
    return struct.unpack("<Hi", payload)


def pack_velocity(velocity_counts_s: int, error_code: int) -> bytes:
    return struct.pack("<iH", velocity_counts_s, error_code & 0xFFFF)


def unpack_velocity(payload: bytes) -> tuple[int, int]:
    return struct.unpack("<iH", payload)
