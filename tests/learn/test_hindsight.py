"""Hindsight relabelling against the task itself: a relabelled episode is the episode the task would
have run with that target."""

import dataclasses

import numpy as np

from hotstick.core.observation import SLICES
from hotstick.core.scenario import Episode
from hotstick.learn.hindsight import EpisodeTrace, relabel, retarget, with_target
from hotstick.sim.episodes import FixedEpisode, default_scenario
from hotstick.sim.scripted import ScriptedReach
from hotstick.sim.task import NO_RANDOMIZATION, Outcome, TaskConfig, make_env

CONFIG = TaskConfig(sim2real=NO_RANDOMIZATION)  # the same actions give the same motion
TIP, TO_TARGET = SLICES["tip_xyz_m"], SLICES["tip_to_target_m"]
TERMS = (10.0, 10.0, 0.05)  # the task's progress weight, success bonus and tolerance


def _run(episode: Episode, actions=None, steps: int = 60) -> EpisodeTrace:
    """An episode of the paper family's default scene, recorded as the training loop records it."""
    scenario = dataclasses.replace(default_scenario("paper"), episodes=(episode,))
    env = make_env(FixedEpisode(scenario, 0), CONFIG, seed=0)
    ts = env.reset()
    reach = ScriptedReach(scenario, episode, seed=0)
    trace = EpisodeTrace()
    for i in range(steps if actions is None else len(actions)):
        obs = ts.observation["observation"]
        a = 0.6 * reach(obs) if actions is None else actions[i]
        tip_before = env.task.clearances.tip_xyz_m.copy()
        ts = env.step(a)
        outcome = Outcome(int(ts.observation["outcome"]))
        ended = outcome in (Outcome.SUCCESS, Outcome.COLLISION, Outcome.CLEARANCE)
        trace.add(
            obs,
            a,
            ts.reward,
            ts.observation["observation"],
            ended,
            outcome == Outcome.SUCCESS,
            tip_before,
            env.task.clearances.tip_xyz_m.copy(),
        )
        if ts.last():
            break
    return trace


def test_a_retargeted_episode_is_the_episode_the_task_runs_with_that_target():
    own = default_scenario("paper").episodes[0]
    trace = _run(own)
    assert len(trace) > 20 and trace.success[-1]
    # The observation holds the target only as target - measured tip.
    np.testing.assert_allclose(with_target(np.array(trace.obs), own.target_xyz), trace.obs, atol=1e-5)
    for f in (len(trace) // 3, 2 * len(trace) // 3):
        goal = np.array(trace.tip_after[f])  # where the tip was after step f
        mine = retarget(trace, np.arange(len(trace)), np.repeat(goal[None], len(trace), 0), *TERMS, own.target_xyz)
        task = _run(dataclasses.replace(own, target_xyz=goal), list(trace.action))
        n = len(task)
        assert n <= f + 1 and task.success[-1]  # the task ends on reaching it, at step f or before
        np.testing.assert_allclose(np.array(task.obs), mine.obs[:n], atol=1e-4)
        np.testing.assert_allclose(np.array(task.next_obs), mine.next_obs[:n], atol=1e-4)
        np.testing.assert_allclose(task.reward[: n - 1], mine.reward[: n - 1], atol=1e-4)
        assert not mine.done[: n - 1].any()
        if mine.done[n - 1]:  # (unless the tip passed through the tolerance between control steps)
            assert abs(task.reward[n - 1] - mine.reward[n - 1]) < 1e-4


def test_hindsight_targets_come_from_the_same_episode_and_pay_the_bonus_on_arrival():
    own = default_scenario("paper").episodes[0]
    trace = _run(own)
    out = relabel(trace, 8, np.random.default_rng(1), *TERMS, own.target_xyz)
    n = len(trace)
    assert out.obs.shape == (8 * n, len(trace.obs[0])) and out.reward.shape == (8 * n,)
    goals = out.obs[:, TO_TARGET] + out.obs[:, TIP]
    t = np.repeat(np.arange(n), 8)
    # Every target is where the tip was after the same or a later step.
    tips = np.array(trace.tip_after)
    later = [np.min(np.linalg.norm(tips[i:] - g, axis=1)) for i, g in zip(t, goals)]
    assert max(later) < 1e-5
    reached = np.linalg.norm(tips[t] - goals, axis=1) <= 0.05
    assert reached.any() and (~reached).any()
    assert np.all(out.done[reached] == 1.0) and np.all(out.done[~reached] == 0.0)
    assert out.reward[reached].min() > 5.0 and out.reward[~reached].max() < 5.0


def test_a_collision_stays_a_collision_whatever_the_target():
    trace = EpisodeTrace()
    rng = np.random.default_rng(0)
    for i in range(5):
        o = rng.normal(size=90).astype(np.float32)
        last = i == 4
        trace.add(o, np.zeros(6), -10.0 if last else -0.01, o, last, False, np.zeros(3), np.zeros(3))
    out = relabel(trace, 3, rng, *TERMS, np.ones(3))
    # The tip never moved and every target is where it is: each copy reaches it, but the last step
    # collided, and keeps its penalty.
    assert np.all(out.done == 1.0)
    assert np.all(out.reward[-3:] < -9.0) and np.all(out.reward[:-3] > 9.0)
