"""The CANopen master's cyclic receive path over python-can's virtual bus, fed frame by frame."""

import time

import can
import numpy as np

from hotstick.core.can_frames import (
    FEEDBACK_BASE,
    NODE_IDS,
    VELOCITY_BASE,
    pack_feedback,
    pack_velocity,
    protect,
    rad_to_counts,
)
from hotstick.deploy.can_master import CanMaster


def _send(bus: can.BusABC, cob: int, payload: bytes, counter: int, corrupt: bool = False) -> None:
    frame = bytearray(protect(payload, counter, cob))
    if corrupt:
        frame[2] ^= 0x01
    bus.send(can.Message(arbitration_id=cob, data=bytes(frame), is_extended_id=False))


def test_a_cycle_is_complete_only_with_both_frames_of_every_drive_and_bad_velocity_frames_count(request):
    channel = f"test-{request.node.name}"
    with CanMaster(channel=channel) as master, can.Bus(interface="virtual", channel=channel) as drives:
        master.sync()
        for i in NODE_IDS:
            _send(drives, FEEDBACK_BASE + i, pack_feedback(0x0237, rad_to_counts(0.1 * i)), 0)
        # Every position frame is in, no velocity frame yet: the cycle's feedback is not complete.
        assert not master.wait_feedback(0.1)
        for i in NODE_IDS:
            _send(drives, VELOCITY_BASE + i, pack_velocity(rad_to_counts(0.5), 0), 0)
        assert master.wait_feedback(1.0)
        fb = master.snapshot()
        np.testing.assert_allclose(fb.q_rad, 0.1 * np.array(NODE_IDS), atol=1e-5)
        np.testing.assert_allclose(fb.dq_rad_s, 0.5, atol=1e-5)
        # A corrupted velocity frame is counted as rejected and never used.
        master.sync()
        _send(drives, VELOCITY_BASE + 3, pack_velocity(rad_to_counts(-2.0), 0), 1, corrupt=True)
        deadline = time.monotonic() + 1.0
        while master.snapshot().rejected == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        fb = master.snapshot()
        assert fb.rejected == 1 and abs(fb.dq_rad_s[2] - 0.5) < 1e-5
