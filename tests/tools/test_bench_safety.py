def test_bench_safety_prints_every_stage_and_how_it_was_scheduled(capsys):
    # A tiny run: the figures themselves are not asserted (shared machines are noisy), only that every
    # stage is timed on the recorded cycles and the scheduling it ran under is said.
    from hotstick.tools.bench_safety import main

    assert main(["--episodes", "1", "--seconds", "0.2"]) == 0
    out = capsys.readouterr().out
    for stage in ("constraints", "filter (QP)", "smoothing", "monitor", "whole layer", "every row", "policy"):
        row = next(line for line in out.splitlines() if line.startswith(stage))
        median, p99, worst = (float(x) for x in row[len(stage) :].split())
        assert 0 < median <= p99 <= worst
    assert "timed under SCHED_" in out and "whole layer / policy" in out and "whole layer / every row" in out
