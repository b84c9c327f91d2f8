def test_bench_update_times_both_thread_counts_and_prints_their_ratio(capsys):
    # A tiny run: the figures are not asserted (shared machines are noisy), only that both thread
    # counts are timed on real updates and their ratio is printed.
    from hotstick.tools.bench_update import main

    assert main(["--threads", "2", "--updates", "3", "--blocks", "1"]) == 0
    out = capsys.readouterr().out
    table = [line.split() for line in out.splitlines() if line[:1].isdigit() and "/" not in line]
    rows = {cells[0]: cells[1:] for cells in table}
    assert set(rows) == {"1", "2"}
    for median, p99 in rows.values():
        assert 0 < float(median) <= float(p99)
    assert "1 thread / 2 threads:" in out
