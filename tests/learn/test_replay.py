import numpy as np
import pytest
from scipy import stats

from hotstick.learn.replay import PrioritizedReplay, UniformReplay
from hotstick.learn.sumtree import SumTree


@pytest.fixture(params=[True, False], ids=["C-kernel", "numpy"])
def use_kernel(request):
    if request.param and not SumTree(2).uses_kernel:
        pytest.fail("no C compiler: the kernel path cannot be tested here")
    return request.param


def test_a_million_samples_follow_the_priorities(use_kernel):
    rng = np.random.default_rng(0)
    n = 100
    tree = SumTree(n, use_kernel=use_kernel)
    p = rng.uniform(0.05, 2.0, n) ** 0.6
    tree.update(np.arange(n), p)
    counts = np.zeros(n)
    for _ in range(1_000_000 // 1000):
        counts += np.bincount(tree.sample_stratified(1000, rng), minlength=n)
    expected = p / p.sum() * counts.sum()
    chi2, pvalue = stats.chisquare(counts, expected)
    assert pvalue > 0.001, (chi2, pvalue)
    # Stratification makes it tighter than i.i.d. draws: far below the chi-square of random noise.
    assert chi2 < 2 * n


def test_total_and_max_stay_exact_through_random_updates(use_kernel):
    rng = np.random.default_rng(1)
    n = 1000
    tree = SumTree(n, use_kernel=use_kernel)
    ref = np.zeros(n)
    for _ in range(300):
        idx = rng.integers(0, n, rng.integers(1, 70))
        pr = rng.uniform(0, 5, idx.size)
        tree.update(idx, pr)
        # With duplicates the last write wins, as a sequential loop would do.
        for i, v in zip(idx, pr):
            ref[i] = v
        assert abs(tree.total - ref.sum()) < 1e-9 * max(1.0, ref.sum())
        assert tree.max == ref.max()
    np.testing.assert_array_equal(tree.leaves, ref)


def test_find_agrees_with_a_cumulative_sum(use_kernel):
    rng = np.random.default_rng(2)
    n = 37  # not a power of two
    tree = SumTree(n, use_kernel=use_kernel)
    p = rng.uniform(0, 1, n)
    p[[3, 10, 11]] = 0.0
    tree.update(np.arange(n), p)
    mass = rng.uniform(0, tree.total, 5000)
    expected = np.searchsorted(np.cumsum(p), mass, side="right")
    np.testing.assert_array_equal(tree.find(mass), expected)
    assert not np.isin(tree.sample_stratified(4000, rng), [3, 10, 11]).any()


def test_kernel_and_numpy_paths_agree_exactly():
    rng = np.random.default_rng(5)
    a, b = SumTree(5000, use_kernel=True), SumTree(5000, use_kernel=False)
    for _ in range(50):
        idx, pr = rng.integers(0, 5000, 200), rng.random(200)
        a.update(idx, pr)
        b.update(idx, pr)
        mass = rng.random(300) * a.total
        np.testing.assert_array_equal(a.find(mass), b.find(mass))
    assert a.total == b.total and a.max == b.max


def test_refuses_bad_priorities_and_indices():
    tree = SumTree(8)
    with pytest.raises(ValueError):
        tree.update([0], [np.nan])
    with pytest.raises(ValueError):
        tree.update([0], [-1.0])
    with pytest.raises(IndexError):
        tree.update([8], [1.0])
    with pytest.raises(ValueError):
        tree.sample_stratified(4, np.random.default_rng(0))


def _fill(buf, n, obs_size=3):
    for i in range(n):
        buf.add(np.full(obs_size, i, np.float32), np.zeros(2), float(i), np.full(obs_size, i + 1), 0.0)


def test_wrap_around_keeps_the_newest_and_their_priorities():
    buf = PrioritizedReplay(capacity=5, obs_size=3, action_size=2, alpha=1.0, eps=1e-6)
    _fill(buf, 5)
    buf.update_priorities(np.arange(5), np.array([1.0, 2.0, 3.0, 4.0, 5.0]))
    _fill(buf, 2)  # overwrites slots 0 and 1 with rewards 0, 1 again at max priority
    assert len(buf) == 5
    assert buf.storage.cursor == 2
    np.testing.assert_allclose(buf.tree.leaves, [5.0, 5.0, 3.0, 4.0, 5.0], rtol=1e-5)


def test_importance_weights_match_brute_force():
    rng = np.random.default_rng(3)
    buf = PrioritizedReplay(capacity=50, obs_size=3, action_size=2, alpha=0.6, beta0=0.4)
    _fill(buf, 50)
    td = rng.normal(size=50)
    buf.update_priorities(np.arange(50), td)
    buf.advance(0.5)
    assert buf.beta == pytest.approx(0.7)
    batch = buf.sample(16, rng)
    pa = (np.abs(td) + buf.eps) ** 0.6
    probs = pa / pa.sum()
    w = (50 * probs[batch.indices]) ** (-0.7)
    np.testing.assert_allclose(batch.weights, w / w.max(), rtol=1e-5)
    np.testing.assert_array_equal(batch.reward, batch.indices.astype(np.float32))
    buf.advance(2.0)
    assert buf.beta == 1.0


def test_nan_td_error_does_not_poison_the_tree():
    buf = PrioritizedReplay(capacity=4, obs_size=3, action_size=2)
    _fill(buf, 4)
    buf.update_priorities(np.arange(4), np.array([np.nan, np.inf, 1.0, 0.5]))
    assert np.isfinite(buf.tree.total) and buf.tree.total > 0


def test_state_round_trip():
    rng = np.random.default_rng(4)
    for cls in (UniformReplay, PrioritizedReplay):
        a = cls(capacity=10, obs_size=3, action_size=2)
        _fill(a, 13)
        a.update_priorities(np.arange(10), rng.normal(size=10))
        b = cls(capacity=10, obs_size=3, action_size=2)
        b.load_state(a.state())
        r1, r2 = np.random.default_rng(9), np.random.default_rng(9)
        x, y = a.sample(6, r1), b.sample(6, r2)
        np.testing.assert_array_equal(x.indices, y.indices)
        np.testing.assert_array_equal(x.obs, y.obs)
        np.testing.assert_allclose(x.weights, y.weights)
