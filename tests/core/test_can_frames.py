import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hotstick.core.can_frames import (
    COUNTER_MODULO,
    FEEDBACK_BASE,
    E2EReceiver,
    FrameError,
    counts_to_rad,
    crc8_sae_j1850,
    pack_command,
    pack_feedback,
    protect,
    rad_to_counts,
    unpack_command,
    unpack_feedback,
)


def test_crc8_sae_j1850_check_value():
    # The AUTOSAR CRC library's check value for "123456789" (no data id): 0x4B.
    crc = 0xFF
    from hotstick.core.can_frames import _TABLE

    for b in b"123456789":
        crc = _TABLE[crc ^ b]
    assert crc ^ 0xFF == 0x4B
    assert crc8_sae_j1850(b"\x00" * 6, 0x201) != crc8_sae_j1850(b"\x00" * 6, 0x202)  # the id is covered


@given(st.integers(-(2**31), 2**31 - 1), st.integers(0, 0xFFFF), st.integers(0, 100))
def test_round_trip_and_every_single_bit_flip_is_caught(pos, word, counter):
    rx = E2EReceiver(0x205)
    frame = protect(pack_command(word, pos), counter, 0x205)
    got = rx.check(frame)
    assert got.error == FrameError.OK and unpack_command(got.payload) == (word, pos)
    for bit in range(64):
        bad = bytearray(frame)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert E2EReceiver(0x205).check(bytes(bad)).error in (FrameError.CRC,)


def test_counter_sequence_repeat_and_loss():
    rx = E2EReceiver(0x181)
    frames = [protect(pack_feedback(0x27, k), k, 0x181) for k in range(40)]
    assert all(rx.check(f).error == FrameError.OK for f in frames[:20])  # wraps past 14
    assert rx.check(frames[19]).error == FrameError.REPEATED  # replayed
    got = rx.check(frames[22])
    assert got.error == FrameError.LOST and got.lost == 2
    assert rx.check(frames[21]).error == FrameError.WRONG_SEQUENCE  # delayed: older than the last
    assert rx.check(frames[30]).error == FrameError.WRONG_SEQUENCE  # a counter jump of 8
    assert rx.check(frames[23]).error == FrameError.OK  # the last good counter was kept
    assert rx.check(b"\x00" * 7).error == FrameError.LENGTH
    assert unpack_feedback(frames[5][:6]) == (0x27, 5)
    assert COUNTER_MODULO == 15


def test_counts_resolution():
    assert rad_to_counts(2 * math.pi) == 2**20
    assert abs(counts_to_rad(rad_to_counts(1.2345)) - 1.2345) < 2 * math.pi / 2**20


def test_fd_feedback_frame_round_trip_and_length_check():
    from hotstick.core.can_frames import FD_FEEDBACK_LEN, pack_feedback_fd, unpack_feedback_fd

    cob = FEEDBACK_BASE + 3
    frame = protect(pack_feedback_fd(0x0637, -123456, 7890, 0x8611), 4, cob)
    assert len(frame) == FD_FEEDBACK_LEN
    rx = E2EReceiver(cob, FD_FEEDBACK_LEN)
    got = rx.check(frame)
    assert got.usable and unpack_feedback_fd(got.payload) == (0x0637, -123456, 7890, 0x8611)
    flipped = bytearray(protect(pack_feedback_fd(0x0637, 1, 2, 3), 5, cob))
    flipped[9] ^= 0x10
    assert rx.check(bytes(flipped)).error == FrameError.CRC
    # A classic 8-byte frame on the FD stream, and the FD frame on a classic one, are refused.
    assert rx.check(protect(pack_feedback(0x0637, 1), 5, cob)).error == FrameError.LENGTH
    assert E2EReceiver(cob).check(frame).error == FrameError.LENGTH
    with pytest.raises(ValueError, match="payload of 9 bytes"):
        protect(bytes(9), 0, cob)


def test_frame_times_on_the_wire():
    from hotstick.core.can_frames import BusConfig, classic_frame_bits, fd_frame_bits

    # The textbook worst case of a classic 8-byte frame with an 11-bit id: 111 bits, 24 stuff bits, 3 of
    # interframe space.
    assert classic_frame_bits(8) == 135 and classic_frame_bits(0) == 55
    # FD, bit rate switched: 33 bits at the nominal rate whatever the data; the data phase grows by 8
    # bits a byte plus their stuff bits, and the CRC grows from 17 to 21 bits beyond 16 bytes.
    assert fd_frame_bits(8) == (33, 114) and fd_frame_bits(16) == (33, 194) and fd_frame_bits(64) == (33, 679)
    assert fd_frame_bits(0) == (33, 34)  # a frame with no data: its control and CRC fields alone
    assert fd_frame_bits(16)[1] - fd_frame_bits(8)[1] == 64 + 16
    assert fd_frame_bits(20)[1] - fd_frame_bits(16)[1] == 32 + 8 + 4 + 1
    with pytest.raises(ValueError, match="9 data bytes"):
        fd_frame_bits(9)
    fd = BusConfig(1_000_000, 5_000_000)
    assert fd.fd and fd.python_can_options() == {"bitrate": 1_000_000, "fd": True, "data_bitrate": 5_000_000}
    assert fd.frame_time_s(8, True) < fd.frame_time_s(8, False)  # the data phase at 5 Mbit/s pays off
    # Without the faster data phase an FD frame is longer than a classic one (a longer CRC, more control bits).
    assert BusConfig(1_000_000, 1_000_000).frame_time_s(8, True) > BusConfig().frame_time_s(8, False)
    with pytest.raises(ValueError, match="FD frame on a classic bus"):
        BusConfig().frame_time_s(8, True)
    with pytest.raises(ValueError, match="at least at the nominal rate"):
        BusConfig(1_000_000, 500_000)
