"""Gold routes: start-goal pairs whose shortest paths look like R2R's.

R2R paths have 4-7 viewpoints (mostly 5-7) and 5-25 m, usually cross a room boundary, and end somewhere a
person can describe. Every start-goal pair of a house whose shortest path fits the length limits and whose
goal has a stop landmark is a candidate; pairs are drawn without replacement with weights that even out the
viewpoint counts (as in R2R, where 5, 6 and 7 are about equally common and 4 is rare) and favour routes
that leave the start room.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .layout import House

_COUNT_WEIGHT = {4: 0.08, 5: 0.3, 6: 0.32, 7: 0.3}


@dataclass
class Route:
    ends: list[int]             # start, goal
    length: float
    stop_object: int | None
    viewpoints: int
    next_hop: np.ndarray = field(repr=False)

    @property
    def path(self) -> list[int]:
        """The shortest path start -> goal (built on demand: most candidates are never drawn)."""
        v, t = self.ends
        out = [v]
        while v != t:
            v = int(self.next_hop[v, t])
            out.append(v)
        return out


def all_pairs(house: House) -> tuple[np.ndarray, np.ndarray]:
    """Shortest distances (V, V) and next hops (Floyd-Warshall in numpy: V is ~100, so V^3 is cheap)."""
    n = len(house.positions)
    d = np.full((n, n), np.inf)
    nxt = np.tile(np.arange(n), (n, 1))
    np.fill_diagonal(d, 0.0)
    for i, j in house.edges:
        d[i, j] = d[j, i] = house.graph[i][j]["weight"]
    for k in range(n):
        via = d[:, k:k + 1] + d[k:k + 1, :]
        better = via < d - 1e-12
        d = np.where(better, via, d)
        nxt = np.where(better, nxt[:, k:k + 1], nxt)
    return d, nxt


def candidate_routes(house: House, stop_landmarks: list[int | None], cfg) -> list[Route]:
    """All pairs of the house that could be gold paths, in a fixed order."""
    d, nxt = all_pairs(house)
    n = len(d)
    # viewpoints on the shortest path from i to j (1 when i == j), by following next hops
    hops = np.ones((n, n), dtype=np.int64)
    cols = np.arange(n)
    for _ in range(n):
        new = 1 + hops[nxt, cols[None, :]]
        np.fill_diagonal(new, 1)
        if np.array_equal(new, hops):
            break
        hops = new
    ok = ((hops >= cfg.min_path_viewpoints) & (hops <= cfg.max_path_viewpoints)
          & (d >= cfg.min_path_m) & (d <= cfg.max_path_m))
    goal_ok = np.array([lm is not None and k != "stair" for lm, k in zip(stop_landmarks, house.vp_kind)])
    ok &= goal_ok[None, :]
    return [Route([int(s), int(t)], float(d[s, t]), stop_landmarks[t], int(hops[s, t]), nxt)
            for s, t in zip(*np.nonzero(ok))]


def route_weights(house: House, candidates: list[Route]) -> np.ndarray:
    """The sampler's (unnormalised) weight of each candidate route: viewpoint counts evened out (a count's
    share of ``_COUNT_WEIGHT``, other counts 0.15, split among its routes), routes that leave the start room
    favoured four to one."""
    counts: dict[int, int] = {}
    for r in candidates:
        counts[r.viewpoints] = counts.get(r.viewpoints, 0) + 1
    w = np.empty(len(candidates))
    for k, r in enumerate(candidates):
        leaves = house.vp_room[r.ends[0]] != house.vp_room[r.ends[1]]
        w[k] = _COUNT_WEIGHT.get(r.viewpoints, 0.15) / counts[r.viewpoints] * (1.0 if leaves else 0.25)
    return w


def sample_routes(rng, house: House, candidates: list[Route], n: int) -> list[Route]:
    """``n`` distinct routes (fewer if the house has fewer candidates), drawn by :func:`route_weights`."""
    if not candidates or n <= 0:
        return []
    w = route_weights(house, candidates)
    n = min(n, len(candidates))
    pick = rng.choice(len(candidates), size=n, replace=False, p=w / w.sum())
    return [candidates[int(i)] for i in pick]
