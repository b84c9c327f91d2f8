import os

import pytest

from hotstick.deploy.scheduling import realtime_priority


def test_realtime_priority_is_obtained_or_explained_and_always_restored():
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    with realtime_priority(30) as got:
        now = os.sched_getscheduler(0)
        if got.startswith("SCHED_FIFO"):
            assert got == "SCHED_FIFO 30" and now == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == 30
        else:  # no permission on this machine: the reason is given and nothing changed
            assert got.startswith("SCHED_OTHER (") and now == before[0]
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before


def test_priority_zero_leaves_the_scheduler_alone_and_out_of_range_is_refused():
    before = os.sched_getscheduler(0)
    with realtime_priority(0) as got:
        assert got == "SCHED_OTHER (not requested)" and os.sched_getscheduler(0) == before
    with pytest.raises(ValueError, match="1-99"), realtime_priority(120):
        pass
    assert os.sched_getscheduler(0) == before


def test_the_block_is_restored_when_it_raises():
    before = os.sched_getscheduler(0)
    with pytest.raises(RuntimeError), realtime_priority(10):
        raise RuntimeError("the loop failed")
    assert os.sched_getscheduler(0) == before
