"""A navigation graph (one Matterport3D scan) as dense and CSR arrays.

Parsed from ``{scan}_connectivity.json``: an edge (i, j) exists when both viewpoints are ``included`` and
``unobstructed[j]`` is true for i; its length is the 3-D distance between the camera positions
(``pose[3], pose[7], pose[11]``). All-pairs shortest distances and next hops are computed once and cached on
disk, keyed by the content hash of the source file (the data directory itself is never written).

Neighbour lists are stored in CSR form, each row already in the ``nearest_view`` order (by the index of the
view nearest the neighbour's direction, then by the angular offset from that view's centre, as R2R-EnvDrop
builds its candidate lists); ``avast_rank`` gives the AVAST order (neighbours sorted by the absolute value of
their absolute heading wrapped to [-pi, pi], ties kept in ``nearest_view`` order).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from . import geometry
from .errors import DataError, is_finite_number
from .paths import atomic_write_bytes, bytes_digest, cache_dir

CACHE_VERSION = 3  # 3: scans parsed before the field type checks are parsed again
_ARRAYS = (
    "viewpoint_ids", "included", "positions", "heights", "nbr_ptr", "nbr_idx", "nbr_len",
    "nbr_heading", "nbr_elevation", "nbr_view", "avast_rank", "distances", "next_hop",
)


@dataclass(eq=False)
class Scan:
    """One navigation graph. Viewpoints are addressed by index (``index[viewpoint_id]``).

    Arrays: ``positions`` (V, 3); ``nbr_ptr`` (V + 1) / ``nbr_idx`` / ``nbr_len`` (E) CSR neighbours with
    edge lengths; per edge ``nbr_heading`` (absolute, [0, 2pi)), ``nbr_elevation``, ``nbr_view`` (nearest of
    the 36 views) and ``avast_rank`` (position of the edge in its row's AVAST order); ``distances`` (V, V)
    shortest-path metres (``inf`` across components); ``next_hop`` (V, V) the first viewpoint after i on a
    shortest path to j (``j`` itself when adjacent, ``i`` when i == j, -1 when unreachable).
    """

    name: str
    viewpoint_ids: np.ndarray
    included: np.ndarray
    positions: np.ndarray
    heights: np.ndarray
    nbr_ptr: np.ndarray
    nbr_idx: np.ndarray
    nbr_len: np.ndarray
    nbr_heading: np.ndarray
    nbr_elevation: np.ndarray
    nbr_view: np.ndarray
    avast_rank: np.ndarray
    distances: np.ndarray
    next_hop: np.ndarray
    source: str = ""
    index: dict[str, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.index = {vp: i for i, vp in enumerate(self.viewpoint_ids.tolist())}

    # --- look-ups -------------------------------------------------------------------------------------
    @property
    def num_viewpoints(self) -> int:
        return len(self.viewpoint_ids)

    @property
    def num_edges(self) -> int:
        return len(self.nbr_idx)

    def vp_index(self, viewpoint: str) -> int:
        """Index of a viewpoint id; a KeyError naming the scan and the id when unknown."""
        try:
            return self.index[viewpoint]
        except KeyError:
            raise KeyError(f"unknown viewpoint {viewpoint!r} in scan {self.name}") from None

    def neighbours(self, i: int) -> np.ndarray:
        """Neighbour indices of viewpoint i, in ``nearest_view`` order."""
        return self.nbr_idx[self.nbr_ptr[i]:self.nbr_ptr[i + 1]]

    def degree(self) -> np.ndarray:
        return np.diff(self.nbr_ptr)

    def edge_slot(self, i: int, j: int) -> int:
        """Position of neighbour j in i's ``nearest_view`` list, -1 when (i, j) is not an edge."""
        row = self.neighbours(i)
        hit = np.flatnonzero(row == j)
        return int(hit[0]) if len(hit) else -1

    def avast_order(self, i: int) -> np.ndarray:
        """Neighbour indices of viewpoint i in the AVAST order (STOP, which comes first there, excluded)."""
        lo, hi = self.nbr_ptr[i], self.nbr_ptr[i + 1]
        order = np.empty(hi - lo, dtype=np.int64)
        order[self.avast_rank[lo:hi]] = np.arange(hi - lo)
        return self.nbr_idx[lo:hi][order]

    def shortest_path(self, i: int, j: int) -> list[int]:
        """Viewpoint indices of a shortest path from i to j (both included); [] when unreachable."""
        if self.next_hop[i, j] < 0:
            return []
        path = [i]
        while path[-1] != j:
            path.append(int(self.next_hop[path[-1], j]))
        return path

    def relative_heading(self, i: int, agent_heading: float) -> np.ndarray:
        """Headings of i's neighbours relative to the agent's heading, wrapped to [-pi, pi)."""
        lo, hi = self.nbr_ptr[i], self.nbr_ptr[i + 1]
        return geometry.wrap_angle(self.nbr_heading[lo:hi] - agent_heading)

    def candidate_angle_features(self, i: int, agent_heading: float, size: int = 128) -> np.ndarray:
        """(degree, size) angle features of i's neighbours, relative to the agent's heading."""
        lo, hi = self.nbr_ptr[i], self.nbr_ptr[i + 1]
        return geometry.angle_feature(self.nbr_heading[lo:hi] - agent_heading, self.nbr_elevation[lo:hi], size)

    # --- construction ---------------------------------------------------------------------------------
    @classmethod
    def from_connectivity(cls, path: Path, name: str | None = None) -> "Scan":
        """Parse a connectivity file and compute every derived array (no cache)."""
        path = Path(path)
        name = name or path.name.removesuffix("_connectivity.json")
        return cls._build(name, _parse_connectivity(path.read_bytes(), path), str(path))

    @classmethod
    def load(cls, path: Path, name: str | None = None, use_cache: bool = True) -> "Scan":
        """Load a scan, from the on-disk cache when the source file's content hash has been seen."""
        path = Path(path)
        name = name or path.name.removesuffix("_connectivity.json")
        if not path.is_file():
            raise DataError(path, "connectivity file not found")
        if not use_cache:
            return cls.from_connectivity(path, name)
        raw = path.read_bytes()
        key = f"{name}-{bytes_digest(raw)}-v{CACHE_VERSION}.npz"
        cached = cache_dir("scans") / key
        if cached.is_file():
            try:
                with np.load(cached, allow_pickle=False) as z:
                    return cls(name=name, source=str(path), **{k: z[k] for k in _ARRAYS})
            except (OSError, ValueError, KeyError):
                cached.unlink(missing_ok=True)  # a damaged cache entry is rebuilt, never trusted
        scan = cls._build(name, _parse_connectivity(raw, path), str(path))
        buf = io.BytesIO()
        np.savez(buf, **{k: getattr(scan, k) for k in _ARRAYS})
        atomic_write_bytes(cached, buf.getvalue())
        return scan

    @classmethod
    def _build(cls, name: str, parsed: dict, source: str) -> "Scan":
        ids, included, pos, heights, src, dst = (parsed[k] for k in ("ids", "included", "pos", "heights", "src", "dst"))
        n = len(ids)
        heading, elevation = geometry.heading_elevation(pos[src], pos[dst])
        length = np.linalg.norm(pos[dst] - pos[src], axis=1)
        view = geometry.nearest_view(heading, elevation)
        offset = geometry.view_offset(heading, elevation, view)
        # CSR rows sorted by (source, nearest view, offset): each row is in nearest_view order.
        order = np.lexsort((offset, view, src))
        src, dst, heading, elevation, length, view = (a[order] for a in (src, dst, heading, elevation, length, view))
        ptr = np.zeros(n + 1, dtype=np.int64)
        np.add.at(ptr, src + 1, 1)
        ptr = np.cumsum(ptr)
        absolute = np.abs(geometry.wrap_angle(heading))
        rank = np.empty(len(src), dtype=np.int16)
        for i in range(n):
            lo, hi = ptr[i], ptr[i + 1]
            rank[lo + np.argsort(absolute[lo:hi], kind="stable")] = np.arange(hi - lo, dtype=np.int16)
        dist, nxt = _all_pairs(n, src, dst, length)
        return cls(
            name=name, viewpoint_ids=np.asarray(ids), included=included, positions=pos, heights=heights,
            nbr_ptr=ptr, nbr_idx=dst.astype(np.int32), nbr_len=length, nbr_heading=heading,
            nbr_elevation=elevation, nbr_view=view.astype(np.int8), avast_rank=rank,
            distances=dist, next_hop=nxt, source=source,
        )


def _all_pairs(n: int, src: np.ndarray, dst: np.ndarray, length: np.ndarray):
    """Dense shortest distances and next hops. Dijkstra from every target on the reversed graph gives
    predecessors toward that target, which are exactly the next hops from every source."""
    if n == 0:
        return np.zeros((0, 0)), np.zeros((0, 0), dtype=np.int32)
    # Tiny positive floor: coincident viewpoints (length 0) must still count as edges for csgraph.
    w = np.maximum(length, 1e-9)
    graph_t = csr_matrix((w, (dst, src)), shape=(n, n))
    dist_t, pred_t = shortest_path(graph_t, method="D", directed=True, return_predecessors=True)
    # dist_t[j, i] = d(i -> j) in the original graph; pred_t[j, i] = the node after i toward j.
    dist = np.ascontiguousarray(dist_t.T)
    nxt = np.ascontiguousarray(pred_t.T).astype(np.int32)
    nxt[nxt == -9999] = -1
    np.fill_diagonal(nxt, np.arange(n, dtype=np.int32))
    dist[np.arange(n), np.arange(n)] = 0.0
    return dist, nxt


def _parse_connectivity(raw: bytes, path: Path) -> dict:
    """Validate and parse a connectivity file; DataError naming the file, the record and the value."""
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(path, f"not valid JSON: {e}") from None
    if not isinstance(data, list) or not data:
        raise DataError(path, f"expected a non-empty JSON array of viewpoints, got {type(data).__name__}")
    n = len(data)
    ids, included, pos, heights = [], np.zeros(n, dtype=bool), np.zeros((n, 3)), np.zeros(n)
    unob = np.zeros((n, n), dtype=bool)
    for i, rec in enumerate(data):
        where = f"record {i}"
        if not isinstance(rec, dict):
            raise DataError(path, f"expected an object, got {type(rec).__name__}", where)
        for key in ("image_id", "pose", "included", "unobstructed"):
            if key not in rec:
                raise DataError(path, f"missing field {key!r}", where)
        vp = rec["image_id"]
        if not isinstance(vp, str) or not vp:
            raise DataError(path, f"image_id must be a non-empty string, got {vp!r}", where)
        where = f"record {i} ({vp})"
        pose = rec["pose"]
        if not isinstance(pose, list) or len(pose) != 16 or not all(is_finite_number(x) for x in pose):
            raise DataError(path, f"field 'pose' must be 16 finite numbers, got {str(pose)[:60]}", where)
        inc = rec["included"]
        if not isinstance(inc, bool):
            raise DataError(path, f"field 'included' must be true or false, got {inc!r:.40}", where)
        for key in ("unobstructed", "visible"):
            u = rec.get(key, [])
            if (key in rec or key == "unobstructed") and (
                    not isinstance(u, list) or len(u) != n or not all(isinstance(x, bool) for x in u)):
                got = f"{len(u)} values" if isinstance(u, list) and len(u) != n else f"{str(u)[:60]}"
                raise DataError(path, f"field {key!r} must list {n} booleans (true or false), got {got}", where)
        height = rec.get("height", pose[11])
        if not is_finite_number(height):
            raise DataError(path, f"field 'height' must be a finite number, got {height!r:.40}", where)
        ids.append(vp)
        included[i] = inc
        pos[i] = (pose[3], pose[7], pose[11])
        heights[i] = float(height)
        unob[i] = np.asarray(rec["unobstructed"], dtype=bool)
    if len(set(ids)) != n:
        dup = next(v for v in ids if ids.count(v) > 1)
        raise DataError(path, f"duplicate image_id {dup!r}")
    if not np.isfinite(pos).all():
        bad = int(np.flatnonzero(~np.isfinite(pos).all(axis=1))[0])
        raise DataError(path, "field 'pose' holds a non-finite position", f"record {bad} ({ids[bad]})")
    np.fill_diagonal(unob, False)
    unob &= included[:, None] & included[None, :]
    src, dst = np.nonzero(unob)
    return {"ids": ids, "included": included, "pos": pos, "heights": heights, "src": src, "dst": dst}
