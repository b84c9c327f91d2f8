"""The cyclic CAN frames between controller and drives, their end-to-end protection, and their time on the wire.

Every cyclic PDO ends in an alive counter and a CRC, after AUTOSAR E2E profile 1 (CRC-8 SAE J1850
over a 16-bit data id and the payload; a 4-bit counter 0..14 that increments by one per frame). A
receiver refuses a frame whose CRC does not match or whose length is not its stream's, and counts
the frames lost between two counters; a repeated counter is a replayed or stuck frame.

Classic CAN (the default): 8-byte frames, 6 bytes of payload.

    command  (controller -> drive, RPDO1, COB-ID 0x200 + node): controlword u16, target position i32
    feedback (drive -> controller, TPDO1, COB-ID 0x180 + node): statusword u16, actual position i32
    velocity (drive -> controller, TPDO2, COB-ID 0x280 + node): actual velocity i32, error code u16

CAN FD (CANopen FD, CiA 1301; `BusConfig.data_bitrate` set): one frame per drive each way, with the
bit rate switched for the data phase. The command frame is the same 8 bytes; TPDO1 carries 16 bytes
and TPDO2 is not sent:

    feedback (TPDO1, COB-ID 0x180 + node): statusword u16, actual position i32, actual velocity i32,
                                           error code u16, 2 reserved bytes, counter, CRC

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
CLASSIC_FRAME_LEN, FD_FEEDBACK_LEN = 8, 16
"""Bytes of a protected cyclic frame: every classic one and the FD command; the FD feedback."""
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
    """6 (or, for the FD feedback, 14) payload bytes -> a frame of 8 (16) bytes with the counter and the CRC."""
    if len(payload) + 2 not in (CLASSIC_FRAME_LEN, FD_FEEDBACK_LEN):
        raise ValueError(f"payload of {len(payload)} bytes; cyclic frames carry 6 (or 14 in the FD feedback)")
    body = payload + bytes([counter % COUNTER_MODULO])
    return body + bytes([crc8_sae_j1850(body, data_id)])


class E2EReceiver:
    """Checks one stream of protected frames (one data id, frames of `length` bytes); remembers the last counter."""

    def __init__(self, data_id: int, length: int = CLASSIC_FRAME_LEN) -> None:
        self.data_id = data_id
        self.length = length
        self.last: int | None = None

    def check(self, frame: bytes) -> Checked:
        if len(frame) != self.length:
            return Checked(FrameError.LENGTH, b"", -1)
        body, crc = frame[:-1], frame[-1]
        counter = body[-1] & 0x0F
        if crc8_sae_j1850(body, self.data_id) != crc or counter >= COUNTER_MODULO:
            return Checked(FrameError.CRC, b"", counter)
        last = self.last
        if last is not None:
            step = (counter - last) % COUNTER_MODULO
            if step == 0:
                return Checked(FrameError.REPEATED, body[:-1], counter)
            if step > MAX_DELTA_COUNTER:
                return Checked(FrameError.WRONG_SEQUENCE, b"", counter)
            self.last = counter
            if step != 1:
                return Checked(FrameError.LOST, body[:-1], counter, lost=step - 1)
        self.last = counter
        return Checked(FrameError.OK, body[:-1], counter)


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


def pack_feedback_fd(statusword: int, position_counts: int, velocity_counts_s: int, error_code: int) -> bytes:
    """The FD feedback's 14 payload bytes (two reserved, zero)."""
    return struct.pack("<HiiH2x", statusword & 0xFFFF, position_counts, velocity_counts_s, error_code & 0xFFFF)


def unpack_feedback_fd(payload: bytes) -> tuple[int, int, int, int]:
    """(statusword, position counts, velocity counts/s, error code) of an FD feedback payload."""
    return struct.unpack("<HiiH2x", payload)


FD_DATA_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
"""The data lengths a CAN FD frame can have (its 4-bit DLC)."""


def classic_frame_bits(data_len: int) -> int:
    """Bits on the wire of a classic CAN data frame with an 11-bit id, worst-case bit stuffing:
    44 + 8n bits of frame, of which 34 + 8n can be stuffed (one stuff bit per 4), plus 3 of interframe."""
    return 44 + 8 * data_len + (34 + 8 * data_len - 1) // 4 + 3


def fd_frame_bits(data_len: int) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of a CAN FD frame with an 11-bit id and the
    bit rate switched (ISO 11898-1:2015), worst-case stuffing.

    Nominal: SOF, identifier, RRS, IDE, FDF, res, BRS (17 bits; 4 stuff bits counted, one more than
    can occur, as FDF, res and BRS break a run), then ACK slot and
    delimiter, EOF and interframe (12). Data rate: ESI, DLC and the data (dynamic stuffing goes on from
    the arbitration field: one bit per 4 over the whole stretch), the stuff count (4), the CRC (17
    bits up to 16 data bytes, 21 beyond) with its fixed stuff bits (one before the stuff count and one
    after every 4 bits), and the CRC delimiter, where the rate switches back."""
    if data_len not in FD_DATA_LENGTHS:
        raise ValueError(f"{data_len} data bytes: a CAN FD frame has one of {FD_DATA_LENGTHS}")
    arbitration, tail = 17, 12
    stuffed = 17 + 5 + 8 * data_len  # SOF to the end of the data field
    data_stuff = (stuffed - 1) // 4 - (arbitration - 1) // 4
    crc = 17 if data_len <= 16 else 21
    fixed_stuff = 1 + (4 + crc - 1) // 4
    nominal = arbitration + (arbitration - 1) // 4 + tail
    data = 5 + 8 * data_len + data_stuff + 4 + crc + fixed_stuff + 1
    return nominal, data


@dataclass(frozen=True)
class BusConfig:
    """The bus's rates: classic CAN at `bitrate`, or CAN FD with the data phase at `data_bitrate`."""

    bitrate: int = 1_000_000
    """Nominal (arbitration) bit rate, bit/s."""
    data_bitrate: int | None = None
    """CAN FD's data-phase bit rate, bit/s; None for classic CAN."""

    def __post_init__(self) -> None:
        if self.bitrate <= 0 or (self.data_bitrate is not None and self.data_bitrate < self.bitrate):
            raise ValueError(
                f"bitrate {self.bitrate}, data bitrate {self.data_bitrate}: "
                "the data phase runs at least at the nominal rate"
            )

    @property
    def fd(self) -> bool:
        return self.data_bitrate is not None

    def python_can_options(self) -> dict:
        """Arguments of python-can's bus for these rates (FD frames allowed on an FD bus)."""
        return {"bitrate": self.bitrate, **({"fd": True, "data_bitrate": self.data_bitrate} if self.fd else {})}

    def frame_time_s(self, data_len: int, fd_frame: bool) -> float:
        """Worst-case time on the wire of one frame of `data_len` bytes, classic or FD."""
        if not fd_frame:
            return classic_frame_bits(data_len) / self.bitrate
        if self.data_bitrate is None:
            raise ValueError("an FD frame on a classic bus")
        nominal, data = fd_frame_bits(data_len)
        return nominal / self.bitrate + data / self.data_bitrate
