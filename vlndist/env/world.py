"""Every scan an environment uses, concatenated into one global graph of padded arrays.

A global viewpoint index is ``offset[s] + local index`` for scan ``s``. Neighbour tables are padded to the
largest degree (-1 pads) so a whole batch of envs, each in its own scan, is served by one fancy index;
distances and next hops stay per-scan dense matrices, stored flat with per-scan offsets, so a batched
look-up ``dist(i, j)`` is one gather. Built once per (data dir, scan set) and shared by every env.
"""

from __future__ import annotations

import numpy as np

from ..data import DataDir, Scan


class World:
    def __init__(self, scans: list[Scan]):
        if not scans:
            raise ValueError("a World needs at least one scan")
        self.scans = scans
        self.scan_index = {s.name: k for k, s in enumerate(scans)}
        sizes = np.array([s.num_viewpoints for s in scans], dtype=np.int64)
        self.offset = np.concatenate([[0], np.cumsum(sizes)])
        self.sizes = sizes
        g = int(self.offset[-1])
        self.num_viewpoints = g
        self.vp_scan = np.repeat(np.arange(len(scans)), sizes)
        self.vp_local = np.concatenate([np.arange(n) for n in sizes])
        self.positions = np.concatenate([s.positions for s in scans])
        self.max_degree = max(1, max(int(s.degree().max(initial=0)) for s in scans))
        d = self.max_degree
        self.nbr = np.full((g, d), -1, dtype=np.int64)        # nearest_view order
        self.nbr_avast = np.full((g, d), -1, dtype=np.int64)  # AVAST order
        self.nbr_heading = np.zeros((g, d))
        self.nbr_elevation = np.zeros((g, d))
        self.nbr_len = np.zeros((g, d))
        self.nbr_view = np.zeros((g, d), dtype=np.int64)
        self.degree = np.zeros(g, dtype=np.int64)
        # the AVAST table's slot k holds the nearest_view slot of its neighbour (to reuse the other arrays)
        self.avast_slot = np.full((g, d), -1, dtype=np.int64)
        for k, s in enumerate(scans):
            off = self.offset[k]
            for i in range(s.num_viewpoints):
                lo, hi = s.nbr_ptr[i], s.nbr_ptr[i + 1]
                n = hi - lo
                gi = off + i
                self.degree[gi] = n
                self.nbr[gi, :n] = off + s.nbr_idx[lo:hi]
                self.nbr_heading[gi, :n] = s.nbr_heading[lo:hi]
                self.nbr_elevation[gi, :n] = s.nbr_elevation[lo:hi]
                self.nbr_len[gi, :n] = s.nbr_len[lo:hi]
                self.nbr_view[gi, :n] = s.nbr_view[lo:hi]
                order = np.empty(n, dtype=np.int64)
                order[s.avast_rank[lo:hi]] = np.arange(n)
                self.avast_slot[gi, :n] = order
                self.nbr_avast[gi, :n] = self.nbr[gi, order]
        self.dist_offset = np.concatenate([[0], np.cumsum(sizes * sizes)])
        self.dist_flat = np.concatenate([s.distances.ravel() for s in scans])
        self.next_flat = np.concatenate([(s.next_hop.astype(np.int64) + np.where(s.next_hop >= 0, self.offset[k], 0)).ravel()
                                         for k, s in enumerate(scans)])
        self.ids = np.concatenate([s.viewpoint_ids for s in scans])

    @classmethod
    def from_data(cls, data: DataDir, scan_names) -> "World":
        return cls([data.scan(n) for n in sorted(set(scan_names))])

    def _flat(self, i, j) -> np.ndarray:
        i, j = np.asarray(i), np.asarray(j)
        s = self.vp_scan[i]
        return self.dist_offset[s] + self.vp_local[i] * self.sizes[s] + self.vp_local[j]

    def dist(self, i, j) -> np.ndarray:
        """Shortest-path distance between global viewpoints of the same scan (broadcasts)."""
        return self.dist_flat[self._flat(i, j)]

    def next_hop(self, i, j) -> np.ndarray:
        """Global index of the next viewpoint from i on a shortest path to j (-1 if unreachable)."""
        return self.next_flat[self._flat(i, j)]

    def global_index(self, scan: str, viewpoint: str) -> int:
        s = self.scan_index[scan]
        return int(self.offset[s] + self.scans[s].vp_index(viewpoint))

    def scan_of(self, g: int) -> Scan:
        return self.scans[int(self.vp_scan[g])]

    def local(self, g) -> np.ndarray:
        return self.vp_local[np.asarray(g)]

    def edge_length(self, i: int, j: int) -> float:
        row = self.nbr[i]
        k = np.flatnonzero(row == j)
        if not len(k):
            raise ValueError(f"viewpoints {self.ids[i]} and {self.ids[j]} are not joined by an edge")
        return float(self.nbr_len[i, k[0]])
