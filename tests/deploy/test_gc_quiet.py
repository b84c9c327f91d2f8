import gc

from hotstick.deploy.gc_quiet import frozen_heap


def test_the_start_up_heap_is_frozen_inside_and_released_after():
    start_up = [[i] for i in range(10_000)]  # tracked containers alive before the loop
    assert gc.get_freeze_count() == 0
    with frozen_heap():
        assert gc.get_freeze_count() >= len(start_up)
        # A full collection inside walks only what the loop allocated, not the frozen heap.
        loop_garbage = [[i] for i in range(100)]
        del loop_garbage
        gc.collect()
        assert gc.get_freeze_count() >= len(start_up)
    assert gc.get_freeze_count() == 0
    del start_up


def test_the_heap_is_released_when_the_loop_raises():
    try:
        with frozen_heap():
            raise RuntimeError("a fault in the loop")
    except RuntimeError:
        pass
    assert gc.get_freeze_count() == 0
