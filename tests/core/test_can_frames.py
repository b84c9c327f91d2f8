import math

from hypothesis import given
from hypothesis import strategies as st

from hotstick.core.can_frames import (
    COUNTER_MODULO,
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
