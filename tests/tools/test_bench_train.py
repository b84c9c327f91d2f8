def test_bench_train_times_every_part_of_a_step_and_their_sum(capsys):
    # A tiny run on real parts: the figures are not asserted (shared machines are noisy), only that
    # each part is timed, the shares of a step add up to it, and the peer ratio is printed.
    from hotstick.tools.cli import main

    assert main(["bench", "train", "--steps", "20", "--blocks", "1", "--fill", "300"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.endswith("%")]
    assert len(rows) == 3
    shares = [float(line.split()[-1].rstrip("%")) for line in rows]
    assert abs(sum(shares) - 100) <= 2  # rounded to whole percent each
    for line in rows:
        median, p99 = (float(x) for x in line.split()[-4:-2])
        assert 0 < median <= p99
    assert "training step / env step alone:" in out
