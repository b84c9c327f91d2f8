"""A SumTree: priorities at the leaves, every inner node the sum of its two children.

Stored flat: node 0 is the root, node i has children 2i+1 and 2i+2, leaf j is node (C - 1) + j
for a capacity C rounded up to a power of two (so every leaf sits at the same depth and a batch
descends level by level in lockstep). Batch operations are vectorized over the batch, looping only
over the log2(C) levels:

- `sample_stratified(B)`: one uniform draw in each of B equal slices of the total mass, all B
  descending together: sample i lands on leaf j with probability p_j / total.
- `update(leaves, priorities)`: writes the leaves, then recomputes each touched ancestor from its
  children, level by level (duplicates in a batch are harmless: the last write of a leaf wins, and
  a parent is always recomputed from its children, never incremented).

The maximum priority is kept exactly (a second tree of maxima with the same layout) because new
transitions enter at the maximum.

The two loops also exist in C (`sumtree_kernel.c`, compiled once per machine through
`core.compiled`): numpy pays ~1 us per operation per level, C walks the levels per element. The
numpy path stays as the fallback without a C compiler (HOTSTICK_JIT=0 forces it) and as the
reference the tests hold the kernel to.
"""

from __future__ import annotations

import ctypes
from functools import lru_cache
from pathlib import Path

import numpy as np

_KERNEL_SOURCE = Path(__file__).with_name("sumtree_kernel.c")


@lru_cache(maxsize=1)
def _kernel() -> ctypes.CDLL | None:
    from hotstick.core.compiled import c_library

    lib = c_library(_KERNEL_SOURCE)
    if lib is None:
        return None
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.st_update.argtypes = [p, p, i64, i64, p, p, i64]
    lib.st_find.argtypes = [p, i64, i64, i64, p, p, i64]
    lib.st_update.restype = lib.st_find.restype = None
    return lib


class SumTree:
    """Sum (and max) tree over `capacity` leaves of non-negative float64 priorities."""

    def __init__(self, capacity: int, use_kernel: bool = True) -> None:
        if capacity < 1:
            raise ValueError(f"capacity = {capacity}: must be at least 1")
        self.capacity = int(capacity)
        self.depth = max(1, int(np.ceil(np.log2(self.capacity))))
        self.n_leaves = 1 << self.depth
        self.first_leaf = self.n_leaves - 1
        self._sum = np.zeros(2 * self.n_leaves - 1)
        self._max = np.zeros(2 * self.n_leaves - 1)
        self._lib = _kernel() if use_kernel else None
        self._sum_ptr, self._max_ptr = self._sum.ctypes.data, self._max.ctypes.data  # never reallocated

    @property
    def uses_kernel(self) -> bool:
        """True when the compiled C loops run, False on the numpy path."""
        return self._lib is not None

    @property
    def total(self) -> float:
        """Sum of all priorities."""
        return float(self._sum[0])

    @property
    def max(self) -> float:
        """Largest priority (0 when empty)."""
        return float(self._max[0])

    @property
    def leaves(self) -> np.ndarray:
        """All priorities, in leaf order (a copy)."""
        return self._sum[self.first_leaf : self.first_leaf + self.capacity].copy()

    def get(self, leaves: np.ndarray) -> np.ndarray:
        """Priorities of the given leaves."""
        return self._sum[self.first_leaf + np.asarray(leaves, dtype=np.int64)]

    def update(self, leaves: np.ndarray, priorities: np.ndarray) -> None:
        """Set priorities of leaves (indices in [0, capacity)); non-finite or negative is refused."""
        leaves = np.asarray(leaves, dtype=np.int64).ravel()
        priorities = np.asarray(priorities, dtype=np.float64).ravel()
        if leaves.shape != priorities.shape:
            raise ValueError(f"{leaves.size} leaves but {priorities.size} priorities")
        if leaves.size == 0:
            return
        if leaves.min() < 0 or leaves.max() >= self.capacity:
            raise IndexError(f"leaf index outside [0, {self.capacity})")
        if not np.all(np.isfinite(priorities)) or priorities.min() < 0:
            raise ValueError("priorities must be finite and non-negative")
        if self._lib is not None:
            leaves = np.ascontiguousarray(leaves)
            priorities = np.ascontiguousarray(priorities)
            self._lib.st_update(
                self._sum.ctypes.data,
                self._max.ctypes.data,
                self.first_leaf,
                self.depth,
                leaves.ctypes.data,
                priorities.ctypes.data,
                leaves.size,
            )
            return
        node = self.first_leaf + leaves
        self._sum[node] = priorities
        self._max[node] = priorities
        s, m = self._sum, self._max
        for _ in range(self.depth):
            node = (node - 1) >> 1
            left = 2 * node + 1
            s[node] = s[left] + s[left + 1]
            m[node] = np.maximum(m[left], m[left + 1])

    def find(self, mass: np.ndarray) -> np.ndarray:
        """For each value in [0, total), the leaf whose cumulative-sum interval contains it."""
        u = np.array(mass, dtype=np.float64, ndmin=1)
        if self._lib is not None:
            out = np.empty(u.shape, dtype=np.int64)
            self._lib.st_find(
                self._sum.ctypes.data,
                self.first_leaf,
                self.depth,
                self.capacity,
                u.ctypes.data,
                out.ctypes.data,
                u.size,
            )
            return out
        node = np.zeros(u.shape, dtype=np.int64)
        left = np.empty_like(node)
        left_sum = np.empty_like(u)
        right = np.empty(u.shape, dtype=bool)
        s = self._sum
        for _ in range(self.depth):  # in place: this loop is the hot path of every training update
            np.multiply(node, 2, out=left)
            left += 1
            np.take(s, left, out=left_sum)
            np.greater_equal(u, left_sum, out=right)
            np.subtract(u, left_sum, out=u, where=right)
            np.add(left, right, out=node)
        leaves = node - self.first_leaf
        # Rounding can step past the last non-empty leaf; clamp into the filled range.
        return np.minimum(leaves, self.capacity - 1, out=leaves)

    def sample_stratified(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """B leaves, one from each of B equal slices of the total mass (lower variance than i.i.d.)."""
        total = self.total
        if total <= 0:
            raise ValueError("cannot sample from an empty tree")
        edges = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
        leaves = self.find(np.minimum(edges, np.nextafter(total, 0)))
        # A zero-priority leaf can only be hit through rounding at a slice edge: draw those again.
        for _ in range(8):
            bad = self._sum[self.first_leaf + leaves] <= 0
            if not bad.any():
                break
            leaves[bad] = self.find(rng.random(int(bad.sum())) * total)
        return leaves

    def state(self) -> dict[str, np.ndarray]:
        """Arrays to checkpoint (the leaves; inner nodes are rebuilt on load)."""
        return {"leaves": self._sum[self.first_leaf : self.first_leaf + self.capacity].copy()}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        leaves = np.asarray(state["leaves"], dtype=np.float64)
        if leaves.shape != (self.capacity,):
            raise ValueError(f"checkpointed tree holds {leaves.shape[0]} leaves, this one {self.capacity}")
        self._sum[:] = 0.0
        self._max[:] = 0.0
        self._sum[self.first_leaf : self.first_leaf + self.capacity] = leaves
        self._max[self.first_leaf : self.first_leaf + self.capacity] = leaves
        # Rebuild level by level from the bottom.
        for level in range(self.depth - 1, -1, -1):
            lo, hi = (1 << level) - 1, (1 << (level + 1)) - 1
            idx = np.arange(lo, hi)
            self._sum[idx] = self._sum[2 * idx + 1] + self._sum[2 * idx + 2]
            self._max[idx] = np.maximum(self._max[2 * idx + 1], self._max[2 * idx + 2])
