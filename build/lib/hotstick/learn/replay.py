"""Replay buffers behind one interface: uniform, and prioritized through a SumTree.

Split after TorchRL, without its size: `TransitionStorage` holds the data (a ring of numpy arrays),
a sampler picks indices (uniform, or by priority), and the buffer returns a `Batch` with the indices
and importance-sampling weights, so the agent never knows which buffer it has:

    batch = replay.sample(64, rng)
    ...loss = (batch.weights * td_error**2).mean()...
    replay.update_priorities(batch.indices, td_error)   # a no-op for uniform replay

Prioritized replay after Schaul et al. 2016, proportional variant: P(i) = p_i^alpha / sum_k p_k^alpha,
p_i = |delta_i| + eps, new transitions at the maximum priority, IS weights w_i = (N P(i))^-beta
normalized by the largest weight in the batch, beta annealed linearly to 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hotstick.learn.sumtree import SumTree

FIELDS = ("obs", "action", "reward", "next_obs", "done", "steps")


@dataclass(frozen=True)
class Batch:
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    """1.0 where the episode terminated (success, collision): no bootstrap. Time limits are not done."""
    steps: np.ndarray
    """Steps the transition spans (`learn.nstep`): `reward` is their discounted sum and the target
    bootstraps with gamma^steps. 1 for one-step transitions."""
    indices: np.ndarray
    weights: np.ndarray
    """Importance-sampling weights (all ones for uniform replay)."""


class TransitionStorage:
    """A ring buffer of transitions in preallocated float32 arrays."""

    def __init__(self, capacity: int, obs_size: int, action_size: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity = {capacity}: must be at least 1")
        self.capacity = int(capacity)
        self.data = {
            "obs": np.zeros((capacity, obs_size), np.float32),
            "action": np.zeros((capacity, action_size), np.float32),
            "reward": np.zeros(capacity, np.float32),
            "next_obs": np.zeros((capacity, obs_size), np.float32),
            "done": np.zeros(capacity, np.float32),
            "steps": np.ones(capacity, np.float32),
        }
        self.cursor = 0
        self.size = 0

    def add(self, obs, action, reward, next_obs, done, steps: int = 1) -> int:
        """Store one transition, overwriting the oldest when full; returns its index."""
        i = self.cursor
        d = self.data
        d["obs"][i] = obs
        d["action"][i] = action
        d["reward"][i] = reward
        d["next_obs"][i] = next_obs
        d["done"][i] = done
        d["steps"][i] = steps
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return i

    def get(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        return {k: v[indices] for k, v in self.data.items()}

    def state(self) -> dict[str, np.ndarray]:
        """Views of the filled part of the live arrays, not copies (a full buffer is ~770 MB):
        write them out before the buffer changes."""
        n = self.size
        return {
            **{f"data/{k}": v[:n] for k, v in self.data.items()},
            "cursor": np.array(self.cursor),
            "size": np.array(self.size),
        }

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        n = int(state["size"])
        if n > self.capacity:
            raise ValueError(f"checkpointed buffer holds {n} transitions, capacity is {self.capacity}")
        for k, v in self.data.items():
            if k == "steps" and "data/steps" not in state:
                v[:n] = 1.0  # a buffer saved before n-step returns holds one-step transitions
                continue
            src = np.asarray(state[f"data/{k}"])
            if src.shape[1:] != v.shape[1:]:
                raise ValueError(f"checkpointed {k} has shape {src.shape[1:]}, expected {v.shape[1:]}")
            v[: len(src)] = src
        self.size, self.cursor = n, int(state["cursor"])


class UniformReplay:
    """Uniform sampling with replacement; weights are ones, priorities are ignored."""

    prioritized = False

    def __init__(self, capacity: int, obs_size: int, action_size: int) -> None:
        self.storage = TransitionStorage(capacity, obs_size, action_size)

    def __len__(self) -> int:
        return self.storage.size

    def add(self, obs, action, reward, next_obs, done, steps: int = 1) -> None:
        self.storage.add(obs, action, reward, next_obs, done, steps)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        idx = rng.integers(0, self.storage.size, size=batch_size)
        return Batch(**self.storage.get(idx), indices=idx, weights=np.ones(batch_size, np.float32))

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        return None

    def advance(self, fraction_done: float) -> None:
        return None

    def state(self) -> dict[str, np.ndarray]:
        return {f"storage/{k}": v for k, v in self.storage.state().items()}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        self.storage.load_state({k.removeprefix("storage/"): v for k, v in state.items() if k.startswith("storage/")})


class PrioritizedReplay(UniformReplay):
    """Proportional prioritized replay; the SumTree holds p_i^alpha."""

    prioritized = True

    def __init__(
        self,
        capacity: int,
        obs_size: int,
        action_size: int,
        alpha: float = 0.6,
        beta0: float = 0.4,
        eps: float = 1e-3,
    ) -> None:
        super().__init__(capacity, obs_size, action_size)
        if not 0.0 <= alpha <= 1.0 or not 0.0 <= beta0 <= 1.0 or eps <= 0:
            raise ValueError(f"alpha = {alpha}, beta0 = {beta0}, eps = {eps}: need 0<=alpha,beta0<=1, eps>0")
        self.alpha, self.beta0, self.eps = alpha, beta0, eps
        self.beta = beta0
        self.tree = SumTree(capacity)

    def add(self, obs, action, reward, next_obs, done, steps: int = 1) -> None:
        i = self.storage.add(obs, action, reward, next_obs, done, steps)
        top = self.tree.max
        # New transitions enter at the maximum (1 before any update) so each is replayed soon.
        self.tree.update(np.array([i]), np.array([top if top > 0 else 1.0]))

    def advance(self, fraction_done: float) -> None:
        """Anneal beta linearly from beta0 (start of training) to 1 (end)."""
        self.beta = self.beta0 + (1.0 - self.beta0) * min(1.0, max(0.0, fraction_done))

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        idx = self.tree.sample_stratified(batch_size, rng)
        probs = self.tree.get(idx) / self.tree.total
        weights = (self.storage.size * probs) ** (-self.beta)
        weights /= weights.max()
        return Batch(**self.storage.get(idx), indices=idx, weights=weights.astype(np.float32))

    def priorities_from_td(self, td_errors: np.ndarray) -> np.ndarray:
        """p^alpha for TD errors; a non-finite error gets the current maximum, never NaN."""
        td = np.abs(np.asarray(td_errors, dtype=np.float64))
        td = np.where(np.isfinite(td), td, 0.0)
        return (td + self.eps) ** self.alpha

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        self.tree.update(indices, self.priorities_from_td(td_errors))

    def state(self) -> dict[str, np.ndarray]:
        return {**super().state(), "tree/leaves": self.tree.state()["leaves"], "beta": np.array(self.beta)}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        super().load_state(state)
        self.tree.load_state({"leaves": state["tree/leaves"]})
        self.beta = float(state["beta"])


def make_replay(kind: str, capacity: int, obs_size: int, action_size: int, **kw) -> UniformReplay:
    """`uniform` or `prioritized`."""
    if kind == "prioritized":
        return PrioritizedReplay(capacity, obs_size, action_size, **kw)
    if kind == "uniform":
        return UniformReplay(capacity, obs_size, action_size)
    raise ValueError(f"replay = {kind!r}: must be 'uniform' or 'prioritized'")
