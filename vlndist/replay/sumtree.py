"""A sum tree over a fixed number of leaves (prioritized replay, Schaul et al. 2016), vectorised with numpy.

Every internal node is recomputed as ``left + right`` after a leaf changes, never updated by adding a delta:
the tree is then a pure function of its leaves, so a replay rebuilt from a snapshot draws exactly the
samples the original would have (floating-point drift from incremental updates would shift the sampling
boundaries by an ulp, and with it, now and then, a sample).
"""

from __future__ import annotations

import numpy as np


class SumTree:
    def __init__(self, size: int):
        if size < 1 or size & (size - 1):
            raise ValueError(f"SumTree size must be a power of two, got {size}")
        self.size = size
        self.depth = size.bit_length() - 1
        self.tree = np.zeros(2 * size)

    @classmethod
    def from_leaves(cls, leaves: np.ndarray) -> "SumTree":
        t = cls(len(leaves))
        t.tree[t.size:] = leaves
        lo = t.size
        while lo > 1:
            hi, lo = lo, lo // 2
            t.tree[lo:hi] = t.tree[2 * lo:2 * hi:2] + t.tree[2 * lo + 1:2 * hi:2]
        return t

    @property
    def leaves(self) -> np.ndarray:
        return self.tree[self.size:]

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def set(self, index, value) -> None:
        idx = np.asarray(index, dtype=np.int64) + self.size
        if idx.size == 1:  # one leaf (an add, an eviction): a scalar walk up, no np.unique per level
            t = self.tree
            i = int(idx.ravel()[0])
            t[i] = float(np.asarray(value).ravel()[0])
            i //= 2
            while i:
                t[i] = t[2 * i] + t[2 * i + 1]
                i //= 2
            return
        self.tree[idx] = value
        idx = np.unique(idx // 2)
        while idx.size and idx[0] >= 1:
            self.tree[idx] = self.tree[2 * idx] + self.tree[2 * idx + 1]
            if idx[0] == 1:
                break
            idx = np.unique(idx // 2)

    def find(self, u: np.ndarray) -> np.ndarray:
        """Leaf index for each ``u`` in [0, total): the leaf whose prefix-sum interval holds u. Never
        returns an empty (zero) leaf while the total is positive."""
        u = np.array(u, dtype=np.float64)
        idx = np.ones(len(u), dtype=np.int64)
        for _ in range(self.depth):
            left = self.tree[2 * idx]
            right = self.tree[2 * idx + 1]
            go = (u >= left) & (right > 0) | (left <= 0)
            u = np.where(go, u - left, u)
            idx = 2 * idx + go
        return idx - self.size
