"""Hindsight goal relabelling (Andrychowicz et al. 2017, the "future" strategy) for the reach task.

An episode that ends 6 cm from its target taught the critic nothing about the last 6 cm. Replayed
with a point the tip did reach later in the same episode as the target, the same motion is a
success: the critic sees, in every part of the workspace, what entering the tolerance is worth.

The target enters the observation only as `tip_to_target_m` (target minus the measured tip, which the
observation also holds as `tip_xyz_m`), and the reward only through the progress term and the success
bonus; contacts, clearance, the shaping band and the time penalty do not depend on it. So a transition
is relabelled from what it already holds plus the true tip positions before and after the step (the
task's reward uses those, not the noisy measured ones): the target-free part of its reward is kept and
the target terms are recomputed. In `liveline` the conductor the tool may touch stays the episode's
own; a relabelled target off that conductor keeps that allowance (the tool's contacts are judged as in
the episode that happened, and so is the line-contact penalty, charged in the steps before the
episode's own success).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hotstick.core.observation import SLICES

_TIP, _TO_TARGET = SLICES["tip_xyz_m"], SLICES["tip_to_target_m"]


@dataclass
class EpisodeTrace:
    """One episode's transitions as the replay got them, with the true tip positions around each."""

    obs: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    next_obs: list[np.ndarray] = field(default_factory=list)
    terminated: list[bool] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    tip_before: list[np.ndarray] = field(default_factory=list)
    tip_after: list[np.ndarray] = field(default_factory=list)

    def add(self, obs, action, reward, next_obs, terminated, success, tip_before, tip_after) -> None:
        for name, value in zip(
            ("obs", "action", "reward", "next_obs", "terminated", "success", "tip_before", "tip_after"),
            (obs, action, reward, next_obs, terminated, success, tip_before, tip_after),
        ):
            getattr(self, name).append(value)

    def __len__(self) -> int:
        return len(self.reward)


@dataclass(frozen=True)
class Relabelled:
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    steps: np.ndarray
    """Steps each transition spans (1 unless relabelled with `n_step` > 1)."""


def with_target(obs: np.ndarray, target_xyz: np.ndarray) -> np.ndarray:
    """Observations (..., size) as they would read with `target_xyz` as the target."""
    out = np.array(obs, dtype=np.float32, copy=True)
    out[..., _TO_TARGET] = np.asarray(target_xyz, np.float32) - out[..., _TIP]
    return out


def progress_terms(tip_before: np.ndarray, tip_after: np.ndarray, target_xyz: np.ndarray, progress: float):
    """The progress reward toward a target and the tip's distance from it after each step, for true
    tip positions (n, 3) before and after each step and targets (3,) or (n, 3)."""
    d0 = np.linalg.norm(tip_before - target_xyz, axis=-1)
    d1 = np.linalg.norm(tip_after - target_xyz, axis=-1)
    return progress * (d0 - d1), d1


def relabel(
    trace: EpisodeTrace,
    k: int,
    rng: np.random.Generator,
    progress: float,
    success_bonus: float,
    tolerance_m: float,
    target_xyz: np.ndarray,
    n_step: int = 1,
    gamma: float = 1.0,
) -> Relabelled:
    """`k` relabelled copies of every transition of `trace`, each with a target the tip reached at
    the end of the same or a later step (uniformly). `target_xyz` is the episode's own target,
    `progress`, `success_bonus` and `tolerance_m` the task's reward terms and success tolerance.
    With `n_step` > 1 each copy is an n-step transition under its own target (`learn.nstep`),
    discounted with `gamma`: it ends early where that target is reached or the episode ends."""
    n = len(trace)
    t = np.repeat(np.arange(n), k)
    future = t + (rng.random(t.size) * (n - t)).astype(int)  # uniform over steps t..n-1
    goals = np.asarray(trace.tip_after, float).reshape(-1, 3)[future]
    if n_step == 1:
        return retarget(trace, t, goals, progress, success_bonus, tolerance_m, target_xyz)
    return _n_step(trace, t, goals, n_step, gamma, progress, success_bonus, tolerance_m, target_xyz)


def _n_step(trace, t, goals, n_step, gamma, progress, success_bonus, tolerance_m, target_xyz) -> Relabelled:
    """n-step transitions from steps `t` under `goals`: the one-step relabelled rewards of steps
    t..t+n-1 summed with gamma^j, up to the first that ends the episode under that goal."""
    if len(trace) == 0 or len(t) == 0:
        return retarget(trace, t, goals, progress, success_bonus, tolerance_m, target_xyz)
    c, j = len(t), np.arange(n_step)
    at = t[:, None] + j[None, :]  # (c, n): the steps each copy spans, if the episode lasts
    inside = at < len(trace)
    one = retarget(
        trace, np.minimum(at, len(trace) - 1).ravel(), np.repeat(goals, n_step, axis=0),
        progress, success_bonus, tolerance_m, target_xyz,
    )  # fmt: skip
    reward, done = one.reward.reshape(c, n_step), one.done.reshape(c, n_step) > 0
    ended_before = (np.cumsum(done, axis=1) - done) > 0  # an earlier step of this copy ended it
    kept = inside & ~ended_before
    m = kept.sum(axis=1)  # >= 1: step t itself is always inside and nothing ends before it
    last = np.arange(c) * n_step + m - 1  # the copy's last step, in `one`'s rows
    return Relabelled(
        obs=one.obs[np.arange(c) * n_step],
        action=one.action[np.arange(c) * n_step],
        reward=(kept * reward * gamma ** j[None, :]).sum(axis=1).astype(np.float32),
        next_obs=one.next_obs[last],
        done=one.done[last],
        steps=m.astype(np.float32),
    )


def retarget(
    trace: EpisodeTrace,
    steps: np.ndarray,
    goals: np.ndarray,
    progress: float,
    success_bonus: float,
    tolerance_m: float,
    target_xyz: np.ndarray,
) -> Relabelled:
    """Transitions `steps` of `trace` with targets `goals` (one row each) instead of `target_xyz`."""
    if len(trace) == 0 or len(steps) == 0:
        empty = np.zeros((0,), np.float32)
        return Relabelled(empty, empty, empty, empty, empty, empty)
    t = np.asarray(steps, int)
    obs, next_obs = np.asarray(trace.obs, np.float32), np.asarray(trace.next_obs, np.float32)
    tip0, tip1 = np.asarray(trace.tip_before, float), np.asarray(trace.tip_after, float)
    reward, terminated = np.asarray(trace.reward, float), np.asarray(trace.terminated, bool)
    success = np.asarray(trace.success, bool)
    collided = terminated & ~success  # contacts and clearance end the episode whatever the target
    # The part of each reward the target does not set (the bonus is the outcome's: a tip that passed
    # through the tolerance between control steps succeeded with the tip outside it at the end).
    free = reward - progress_terms(tip0, tip1, target_xyz, progress)[0] - success_bonus * success
    moved, distance = progress_terms(tip0[t], tip1[t], goals, progress)
    reached = (distance <= tolerance_m) & ~collided[t]  # a contact or the clearance ends the step first
    return Relabelled(
        obs=with_target(obs[t], goals),
        action=np.asarray(trace.action, np.float32)[t],
        reward=(free[t] + moved + success_bonus * reached).astype(np.float32),
        next_obs=with_target(next_obs[t], goals),
        done=(reached | collided[t]).astype(np.float32),
        steps=np.ones(len(t), np.float32),
    )
