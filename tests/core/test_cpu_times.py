from hotstick.core.cpu_times import CpuTimes, cpu_times, steal_fraction


def test_the_counters_read_from_proc_stat_only_grow():
    a = cpu_times()
    sum(i * i for i in range(200_000))  # some CPU time in between
    b = cpu_times()
    assert a is not None and b is not None  # Linux
    assert b.busy_s >= a.busy_s and b.idle_s >= a.idle_s and b.steal_s >= a.steal_s
    s = steal_fraction(a, b)
    assert s is None or 0.0 <= s <= 1.0


def test_steal_is_the_hypervisors_share_of_all_cpu_time_between_two_readings():
    start = CpuTimes(busy_s=10.0, idle_s=5.0, steal_s=1.0)
    end = CpuTimes(busy_s=14.0, idle_s=7.0, steal_s=3.0)  # 4 busy + 2 idle + 2 stolen
    assert steal_fraction(start, end) == 0.25
    assert steal_fraction(start, start) is None  # no time passed
    assert steal_fraction(None, end) is None
