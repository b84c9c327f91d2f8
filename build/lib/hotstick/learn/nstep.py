"""n-step returns (Sutton 1988; as in Rainbow, Hessel et al. 2018, and D4PG, Barth-Maron et al. 2018).

A transition of `m` steps holds the discounted sum of its `m` rewards and the observation `m` steps
on; the critic's target bootstraps from there with gamma^m:

    y = r_t + gamma r_t+1 + ... + gamma^(m-1) r_t+m-1 + gamma^m (1 - done) Q'(s_t+m, mu'(s_t+m))

On this task a command reaches the joints through the jerk-limited path over ~3 control steps, and a
wrist that will hit a post has often been committed to it several steps before the contact: with
n > 1 the collision penalty reaches the states that lead to it without n - 1 rounds of bootstrapping
through a critic that has not yet learnt them. `m` is `n` except near an episode's end (fewer steps
remain); an episode that terminates inside the window is not bootstrapped past its end.
"""

from __future__ import annotations

from collections import deque

import numpy as np

Row = tuple[np.ndarray, np.ndarray, float, np.ndarray, float, int]
"""(obs, action, return, next_obs, done, steps) as `replay.add` takes it."""


class NStepWindow:
    """Turns an episode's one-step transitions, as they come, into n-step ones.

        window = NStepWindow(3, 0.98)
        for row in window.push(obs, action, reward, next_obs, terminated):
            replay.add(*row)
        ...
        for row in window.flush():   # at the episode's end (time limit)
            replay.add(*row)

    With n = 1 every push returns its own transition unchanged (steps 1)."""

    def __init__(self, n: int, gamma: float) -> None:
        if n < 1:
            raise ValueError(f"n = {n}: must be at least 1")
        self.n, self.gamma = int(n), float(gamma)
        self._window: deque[tuple[np.ndarray, np.ndarray, float, np.ndarray, bool]] = deque()

    def __len__(self) -> int:
        return len(self._window)

    def push(self, obs, action, reward: float, next_obs, terminated: bool) -> list[Row]:
        """Add one step; the n-step transitions it completes (all that remain when it terminates)."""
        self._window.append((obs, action, float(reward), next_obs, bool(terminated)))
        if terminated:
            return self.flush()
        if len(self._window) == self.n:
            return [self._emit_oldest()]
        return []

    def flush(self) -> list[Row]:
        """Every transition still waiting, each with the steps left to the end of the episode."""
        out = []
        while self._window:
            out.append(self._emit_oldest())
        return out

    def _emit_oldest(self) -> Row:
        ret = 0.0
        for j, (_, _, r, _, _) in enumerate(self._window):
            ret += self.gamma**j * r
        obs, action = self._window[0][0], self._window[0][1]
        _, _, _, next_obs, terminated = self._window[-1]
        steps = len(self._window)
        self._window.popleft()
        return obs, action, ret, next_obs, float(terminated), steps
