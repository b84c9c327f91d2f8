"""n-step transitions: the window against brute-force sums, the agents' targets, the hindsight copies."""

import numpy as np
import pytest
import torch

from hotstick.core.observation import SLICES
from hotstick.learn.hindsight import EpisodeTrace, relabel, retarget
from hotstick.learn.nstep import NStepWindow
from hotstick.learn.replay import PrioritizedReplay, UniformReplay
from tests.learn.plain_agents import plain_ddpg, plain_dqn

GAMMA = 0.9
TIP, TO_TARGET = SLICES["tip_xyz_m"], SLICES["tip_to_target_m"]


def _steps(n, seed=0):
    rng = np.random.default_rng(seed)
    return [(rng.normal(size=4), rng.normal(size=2), float(rng.normal()), rng.normal(size=4)) for _ in range(n)]


def _drive(window, steps, terminate_last):
    rows = []
    for i, (o, a, r, o2) in enumerate(steps):
        rows += window.push(o, a, r, o2, terminate_last and i == len(steps) - 1)
    return rows + window.flush()


def test_one_step_windows_pass_each_transition_through_unchanged():
    steps = _steps(5)
    w = NStepWindow(1, GAMMA)
    for o, a, r, o2 in steps:
        (row,) = w.push(o, a, r, o2, False)
        assert row[0] is o and row[1] is a and row[2] == r and row[3] is o2 and row[4:] == (0.0, 1)
    assert w.flush() == []


@pytest.mark.parametrize("terminate", [False, True])
def test_n_step_returns_are_the_discounted_sums_up_to_the_episode_end(terminate):
    steps = _steps(7)
    rows = _drive(NStepWindow(3, GAMMA), steps, terminate)
    assert len(rows) == 7  # one per step, in order
    for t, (obs, act, ret, nxt, done, m) in enumerate(rows):
        assert m == min(3, 7 - t)
        assert obs is steps[t][0] and act is steps[t][1] and nxt is steps[t + m - 1][3]
        assert ret == pytest.approx(sum(GAMMA**j * steps[t + j][2] for j in range(m)))
        # Only a window that reaches the terminating step is done; a time limit bootstraps.
        assert done == float(terminate and t + m == 7)


def test_a_window_is_empty_after_its_episode_and_refuses_n_below_one():
    w = NStepWindow(4, GAMMA)
    _drive(w, _steps(2), False)
    assert len(w) == 0
    with pytest.raises(ValueError, match="n = 0"):
        NStepWindow(0, GAMMA)


@pytest.mark.parametrize("kind", [UniformReplay, PrioritizedReplay])
def test_replay_keeps_the_steps_and_a_buffer_saved_without_them_reads_as_one_step(kind):
    buf = kind(10, 4, 2)
    for i, (o, a, r, o2) in enumerate(_steps(6)):
        buf.add(o, a, r, o2, 0.0, 1 + i % 3)
    np.testing.assert_array_equal(buf.storage.data["steps"][:6], [1, 2, 3, 1, 2, 3])
    old = {k: v for k, v in buf.state().items() if k != "storage/data/steps"}
    again = kind(10, 4, 2)
    again.load_state(old)
    assert len(again) == 6 and np.all(again.storage.data["steps"][:6] == 1.0)


def _batch_of(steps_value, done_value, obs=6, n=32, seed=0):
    buf = UniformReplay(n, obs, 6)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        o, a, r, o2 = rng.normal(size=obs), rng.uniform(-1, 1, 6), float(rng.normal()), rng.normal(size=obs)
        buf.add(o, a, r, o2, done_value, steps_value)
    return buf.sample(n, rng)


@pytest.mark.parametrize("m", [1, 3])
def test_the_ddpg_target_bootstraps_with_gamma_to_the_transitions_steps(m):
    torch.manual_seed(0)
    agent = plain_ddpg(6, (16,), 1e-3, 1e-3, GAMMA, 0.01, 0.1)  # one critic, no target noise
    b = _batch_of(m, 0.0)
    with torch.no_grad():
        nxt = torch.as_tensor(b.next_obs)
        y = torch.as_tensor(b.reward) + GAMMA**m * agent.critic_target(nxt, agent.actor_target.normalized(nxt))
        expected = (y - agent.critic(torch.as_tensor(b.obs), torch.as_tensor(b.action))).numpy()
    _, td = agent.update(b)
    np.testing.assert_allclose(td, expected, rtol=1e-5, atol=1e-5)


def test_the_dqn_target_bootstraps_with_gamma_to_the_transitions_steps():
    torch.manual_seed(0)
    agent = plain_dqn(6, (16,), 1e-3, GAMMA, 0.01, 0.0)
    b = _batch_of(2, 0.0)
    acts = agent.q.actions[np.random.default_rng(1).integers(agent.n_actions, size=len(b.reward))].numpy()
    b = type(b)(**{**b.__dict__, "action": acts})
    with torch.no_grad():
        nxt, obs = torch.as_tensor(b.next_obs), torch.as_tensor(b.obs)
        best = agent.q.q_values(nxt).argmax(dim=1, keepdim=True)
        y = torch.as_tensor(b.reward) + GAMMA**2 * agent.q_target.q_values(nxt).gather(1, best).squeeze(1)
        idx = agent._action_index(torch.as_tensor(acts))
        expected = (y - agent.q.q_values(obs).gather(1, idx[:, None]).squeeze(1)).numpy()
    _, td = agent.update(b)
    np.testing.assert_allclose(td, expected, rtol=1e-5, atol=1e-5)


def _walking_trace(n=12):
    """A tip walking 2 cm a step along x, the last step a collision."""
    trace = EpisodeTrace()
    rng = np.random.default_rng(3)
    tips = np.stack([np.array([0.02 * i, 0.0, 0.5]) for i in range(n + 1)])
    for i in range(n):
        o = rng.normal(size=90).astype(np.float32)
        last = i == n - 1
        trace.add(o, rng.normal(size=6), -10.0 if last else -0.01, o + 1, last, False, tips[i], tips[i + 1])
    return trace


def test_hindsight_n_step_copies_are_the_window_run_over_each_copys_own_one_step_relabelling():
    trace, terms, target = _walking_trace(), (10.0, 10.0, 0.05), np.array([1.0, 1.0, 1.0])
    out = relabel(trace, 4, np.random.default_rng(0), *terms, target, n_step=3, gamma=GAMMA)
    one = relabel(trace, 4, np.random.default_rng(0), *terms, target)  # the same goals
    n = len(trace)
    t = np.repeat(np.arange(n), 4)
    reached_any = False
    for i, ti in enumerate(t):
        # The copy's goal, read back from its one-step observation (tip + tip_to_target).
        g = (one.obs[i][TO_TARGET] + one.obs[i][TIP]).astype(float)
        rest = np.arange(ti, n)
        each = retarget(trace, rest, np.repeat(g[None], len(rest), 0), *terms, target)
        w, rows = NStepWindow(3, GAMMA), []
        for k in range(len(rest)):
            rows += w.push(each.obs[k], each.action[k], float(each.reward[k]), each.next_obs[k], bool(each.done[k]))
            if each.done[k]:
                break
        rows += w.flush()
        obs, act, ret, nxt, done, m = rows[0]
        np.testing.assert_allclose(out.action[i], act)
        assert out.steps[i] == m and out.done[i] == done
        assert out.reward[i] == pytest.approx(ret, abs=1e-5)
        np.testing.assert_allclose(out.next_obs[i], nxt, atol=1e-6)
        np.testing.assert_allclose(out.obs[i], obs, atol=1e-6)
        reached_any |= bool(done) and m < 3 and ti < n - 3
    assert reached_any  # some copies end early on reaching their own target
    assert np.all(out.done[t == n - 1] == 1.0)  # the collision ends every copy of the last step
