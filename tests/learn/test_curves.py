import numpy as np

from hotstick.learn.curves import episodes_to_converge, moving_average


def test_moving_average_is_trailing():
    np.testing.assert_allclose(moving_average(np.array([1.0, 3.0, 5.0, 7.0]), 2), [1.0, 2.0, 4.0, 6.0])


def test_converged_only_when_it_stays_above():
    s = np.r_[np.zeros(100), np.ones(200)]
    # Window 50 reaches 0.9 at episode 145 (45 of the last 50 are successes) and stays.
    assert episodes_to_converge(s, 50, 0.9) == 145
    dip = s.copy()
    dip[180:190] = 0  # a later dip below 0.9 moves the answer past it
    assert 190 < episodes_to_converge(dip, 50, 0.9) <= 245
    assert episodes_to_converge(np.r_[np.ones(100), np.zeros(60)], 50, 0.9) is None
    assert episodes_to_converge(np.ones(10), 50, 0.9) is None


def test_demonstration_episodes_are_not_the_learners(tmp_path):
    from hotstick.learn.curves import read_progress

    rows = ["episode,step,return,outcome,region,length,wall_s,demo"]
    rows += [f"{k},{10 * k},1.0,success,1,10,0.1,1" for k in range(1, 4)]  # three scripted successes
    rows += [f"{k},{10 * k},-1.0,collision,1,10,0.1,0" for k in range(4, 6)]
    (tmp_path / "progress.csv").write_text("\n".join(rows) + "\n")
    p = read_progress(tmp_path)
    assert p["success"].tolist() == [0.0, 0.0] and p["episode"].tolist() == [4, 5]
    assert read_progress(tmp_path, include_demos=True)["success"].sum() == 3


def _progress(path, lengths, outcome):
    path.mkdir()
    rows, step = ["episode,step,return,outcome,region,length,wall_s,demo"], 0
    for k, n in enumerate(lengths, 1):
        step += n
        rows.append(f"{k},{step},1.0,{outcome(k)},1,{n},0.1,0")
    (path / "progress.csv").write_text("\n".join(rows) + "\n")
    return path


def test_curves_against_steps_compare_runs_at_the_same_experience(tmp_path):
    from hotstick.learn.curves import mean_curve

    # Two runs that both succeed from step 1000 on, one in 10-step episodes and one in 50-step ones.
    short = _progress(tmp_path / "short", [10] * 300, lambda k: "success" if k > 100 else "collision")
    long = _progress(tmp_path / "long", [50] * 60, lambda k: "success" if k > 20 else "collision")
    x, mean, std = mean_curve([short, long], "success", window=1, against="step")
    assert x[0] == 50 and x[-1] == 3000  # inside both runs' spans
    np.testing.assert_allclose(mean[x >= 1050], 1.0)
    np.testing.assert_allclose(std[x >= 1050], 0.0)
    np.testing.assert_allclose(mean[x <= 950], 0.0)
    # Against episodes the same two runs disagree: episode 50 is step 500 of one and 2500 of the other.
    xe, mean_e, std_e = mean_curve([short, long], "success", window=1, against="episode")
    assert len(xe) == 60 and mean_e[49] == 0.5 and std_e[49] == 0.5
