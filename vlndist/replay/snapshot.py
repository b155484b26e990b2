"""Replay snapshots: the whole replay as one checksummed msgpack message, written atomically.

Layout (``codec.seal`` envelope, kind ``"snapshot"``): the body holds ``config``, ``counters``, ``next_id``,
``rng`` (the PCG64 state) and per store (``agent``, ``demo``) its ring geometry and *columns* in FIFO order,
not one message per record: per decision the five step columns (12 bytes), per episode id, episode,
length, final viewpoint, policy version, priority and the instruction id, so a stored decision costs
about 12 bytes plus a tenth of the ~45 bytes of its episode. The ring geometry (size, head) is kept so
that a restored prioritized replay has the same sum tree and draws the same samples.

Recovery (DESIGN principle 5, "lose nothing"): :func:`save` writes a temp file, fsyncs it and
``os.replace``-s it over the target, so a crash leaves the old snapshot or the new one, never half of one.
:func:`restore_latest` takes the newest ``replay-<added steps>.msgpack`` in a directory; a corrupt one is
an error naming the file, unless the caller allows falling back to an older one, and then the corrupt file
is kept aside (renamed ``*.corrupt``) and reported. Given the caller's own count of what it had added,
the report says how many steps and episodes were added after the snapshot and are lost.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .codec import pack_array, require, rng_from_state, rng_state, seal, unpack_array, unseal
from .record import LOGP_TOLERANCE, NO_ORACLE, STATE_DTYPE
from .store import EPISODE_COLUMNS, STEP_COLUMNS, EpisodeStore, _pow2, _ranges
from .sumtree import SumTree

SNAPSHOT_VERSION = 1
NAME = re.compile(r"^replay-(\d+)\.msgpack$")


# --- encoding -----------------------------------------------------------------------------------------
def encode(replay) -> bytes:
    body = {"config": dict(replay.config), "counters": dict(replay._count), "next_id": replay._next_id,
            "rng": rng_state(replay._rng), "agent": _store_state(replay._agent),
            "demo": None if replay._demo is None else _store_state(replay._demo)}
    return seal("snapshot", SNAPSHOT_VERSION, body)


def _store_state(store: EpisodeStore) -> dict:
    order = store.fifo_slots()
    lengths = store.ep["steps"][order].astype(np.int64)
    idx = _ranges(store.offset[order], lengths)
    cols = {k: pack_array(store.ep[k][order]) for k in EPISODE_COLUMNS}
    cols.update({k: pack_array(store.col[k][idx]) for k in STEP_COLUMNS})
    ids = store.ep["id"][order].tolist()
    pos = [i for i, rid in enumerate(ids) if rid in store.states]
    states = None
    if pos:
        strides = [store.states[ids[i]][0] for i in pos]
        states = {"index": pack_array(np.array(pos, dtype=np.int32)),
                  "stride": pack_array(np.array(strides, dtype=np.uint16)),
                  "data": pack_array(np.concatenate([store.states[ids[i]][1] for i in pos]))}
    return {"ring": store.ring, "head": store.head, "columns": cols,
            "instr_id": [store.instr[s] for s in order.tolist()], "states": states}


# --- decoding -----------------------------------------------------------------------------------------
def decode(cls, data: bytes, where: str = "replay snapshot: "):
    body = unseal(data, "snapshot", SNAPSHOT_VERSION, where)
    cfg = require(body, "config", dict, where)
    from .buffer import COUNTERS

    try:
        replay = cls(**cfg)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}field 'config': {e}") from None
    counters = require(body, "counters", dict, where)
    for k in COUNTERS:
        v = require(counters, k, int, where, f"counters.{k}")
        if v < 0:
            raise ValueError(f"{where}field 'counters.{k}': negative ({v})")
        replay._count[k] = v
    replay._next_id = next_id = require(body, "next_id", int, where)
    replay._rng = rng_from_state(require(body, "rng", dict, where), where)
    seen = []
    for name, store in (("agent", replay._agent), ("demo", replay._demo)):
        st = body.get(name)
        if store is None:
            if st is not None:
                raise ValueError(f"{where}field 'demo': a demo store but demo_capacity_steps is 0")
            continue
        if not isinstance(st, dict):
            raise ValueError(f"{where}field {name!r}: missing or not a map")
        seen.append(_load_store(store, st, next_id, where, name))
    if len(seen) == 2 and np.intersect1d(*seen).size:
        raise ValueError(f"{where}field 'demo.id': ids shared with the agent store")
    return replay


def _load_store(store: EpisodeStore, st: dict, next_id: int, where: str, name: str) -> np.ndarray:
    def fail(f, msg):
        raise ValueError(f"{where}field '{name}.{f}': {msg}")

    def arr(cols, k, dtype, ndim=1):
        return unpack_array(cols.get(k) if isinstance(cols, dict) else None, f"{name}.{k}", np.dtype(dtype).str,
                            ndim, where)

    cols = require(st, "columns", dict, where, f"{name}.columns")
    ep = {k: arr(cols, k, d) for k, d in EPISODE_COLUMNS.items()}
    n = len(ep["id"])
    for k, a in ep.items():
        if len(a) != n:
            fail(k, f"{len(a)} entries for {n} episodes")
    T = ep["steps"].astype(np.int64)
    total = int(T.sum())
    step = {k: arr(cols, k, d) for k, d in STEP_COLUMNS.items()}
    for k, a in step.items():
        if len(a) != total:
            fail(k, f"{len(a)} entries for {total} steps (the sum of 'steps')")
    if n and T.min() < 1:
        fail("steps", "an episode with no decisions")
    if total > store.capacity:
        fail("steps", f"{total} steps stored, above the capacity {store.capacity}")
    ids = ep["id"]
    if n and (ids.min() < 0 or ids.max() >= next_id or (np.diff(ids) <= 0).any()):
        fail("id", f"ids must increase (FIFO order) within [0, next_id={next_id})")
    if n and ep["episode"].min() < 0:
        fail("episode", "negative episode index")
    if (step["viewpoints"] < 0).any():
        fail("viewpoints", "negative viewpoint index")
    if (ep["final_viewpoint"] < 0).any():
        fail("final_viewpoint", "negative viewpoint index")
    if (step["actions"] == NO_ORACLE).any():
        fail("actions", f"{NO_ORACLE} is reserved")
    if not np.isfinite(step["behaviour_logp"]).all() or (step["behaviour_logp"] > LOGP_TOLERANCE).any():
        fail("behaviour_logp", "log-probabilities must be finite and <= 0")
    if not np.isfinite(step["rewards"]).all():
        fail("rewards", "not finite")
    if not np.isfinite(ep["priority"]).all() or (ep["priority"] < 0).any():
        fail("priority", "priorities must be finite and >= 0")
    instr = require(st, "instr_id", list, where, f"{name}.instr_id")
    if len(instr) != n or not all(isinstance(s, str) and s for s in instr):
        fail("instr_id", f"expected {n} non-empty strings")
    ring = require(st, "ring", int, where, f"{name}.ring")
    head = require(st, "head", int, where, f"{name}.head")
    if ring < max(n, 1) or ring != _pow2(ring):
        fail("ring", f"{ring} is not a power of two >= {n}")
    if not 0 <= head < ring:
        fail("head", f"{head} outside the ring of {ring}")
    states = _load_states(st.get("states"), T, ids, where, name)

    # lay the store out as it was: same ring geometry, so the same sum tree and the same samples
    store._alloc_slots(ring)
    slots = (head + np.arange(n)) % ring
    for k in EPISODE_COLUMNS:
        store.ep[k][slots] = ep[k]
    store._alloc_arena(min(store.max_arena, max(4096, total + total // 3 + 1)))
    for k in STEP_COLUMNS:
        store.col[k][:total] = step[k]
    store.offset[slots] = np.cumsum(T) - T
    for s, iid in zip(slots.tolist(), instr):
        store.instr[s] = sys.intern(iid)
    store.states = states
    store.head, store.n, store.steps, store.wpos = head, n, total, total
    if store.tree is not None:
        leaves = np.zeros(ring)
        leaves[slots] = store.leaf_value(ep["priority"])
        store.tree = SumTree.from_leaves(leaves)
    return ids


def _load_states(st, T: np.ndarray, ids: np.ndarray, where: str, name: str) -> dict:
    if st is None:
        return {}
    if not isinstance(st, dict):
        raise ValueError(f"{where}field '{name}.states': expected a map or nil")
    index = unpack_array(st.get("index"), f"{name}.states.index", "<i4", 1, where).astype(np.int64)
    stride = unpack_array(st.get("stride"), f"{name}.states.stride", "<u2", 1, where).astype(np.int64)
    data = unpack_array(st.get("data"), f"{name}.states.data", STATE_DTYPE, 2, where)
    if len(stride) != len(index) or (index.size and (index.min() < 0 or index.max() >= len(T)
                                                     or (np.diff(index) <= 0).any())):
        raise ValueError(f"{where}field '{name}.states.index': not increasing episode positions, one per "
                         "'states.stride' entry")
    if (stride < 1).any():
        raise ValueError(f"{where}field '{name}.states.stride': strides must be >= 1")
    rows = -(-T[index] // stride)
    if rows.sum() != len(data) or not np.isfinite(data).all():
        raise ValueError(f"{where}field '{name}.states.data': {len(data)} rows, expected {int(rows.sum())} finite rows")
    ends = np.cumsum(rows)
    return {int(ids[i]): (int(s), data[e - r:e].copy()) for i, s, r, e in zip(index, stride, rows, ends)}


# --- files --------------------------------------------------------------------------------------------
def save(replay, path) -> Path:
    """Write the snapshot atomically: temp file in the same directory, fsync, os.replace, fsync the dir."""
    path = Path(path)
    data = replay.snapshot_bytes()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:  # some filesystems cannot fsync a directory; the rename itself is still atomic
        pass
    return path


def snapshot_files(directory) -> list[tuple[int, Path]]:
    """``(added steps, path)`` of each ``replay-<n>.msgpack`` in ``directory``, newest first."""
    d = Path(directory)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := NAME.match(p.name)) and p.is_file()]
    return sorted(found, reverse=True)


def save_in(replay, directory, keep: int = 2) -> Path:
    """Save as ``directory/replay-<added steps>.msgpack`` and delete all but the ``keep`` newest."""
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    path = save(replay, Path(directory) / f"replay-{replay._count['added_steps']:012d}.msgpack")
    for _, old in snapshot_files(directory)[keep:]:
        old.unlink()
    return path


def load(cls, path):
    path = Path(path)
    data = path.read_bytes()
    return decode(cls, data, f"replay snapshot {path}: ")


@dataclass
class RestoreReport:
    """What :func:`restore_latest` did. ``path`` None: no snapshot, the replay starts empty.
    ``lost_*``: added (by the caller's count) after the snapshot, so not in the restored replay."""

    path: Path | None
    added_steps: int
    added_episodes: int
    lost_steps: int | None
    lost_episodes: int | None
    corrupt: list = field(default_factory=list)  # (path kept aside, error) of snapshots that failed
    incomplete: list = field(default_factory=list)  # temp files of interrupted saves (ignored)

    def __str__(self) -> str:
        src = f"restored {self.path}" if self.path else "no snapshot: starting empty"
        lost = "" if self.lost_steps is None else f", lost {self.lost_steps} steps"
        lost += "" if self.lost_episodes is None else f" / {self.lost_episodes} episodes"
        bad = f", {len(self.corrupt)} corrupt snapshot(s) set aside" if self.corrupt else ""
        return f"{src} ({self.added_steps} steps added before it{lost}{bad})"


def restore_latest(replay, directory, added_steps=None, added_episodes=None, allow_fallback=False) -> RestoreReport:
    directory = Path(directory)
    incomplete = sorted(p for p in directory.glob(".replay-*.tmp-*")) if directory.is_dir() else []
    corrupt = []
    chosen = None
    for _, path in snapshot_files(directory):
        try:
            restored = load(type(replay), path)
        except ValueError as e:
            if not allow_fallback:
                raise ValueError(f"{e} (restore_latest(allow_fallback=True) would restore an older snapshot "
                                 "and count what is lost)") from None
            aside = path.with_name(path.name + ".corrupt")
            os.replace(path, aside)
            corrupt.append((aside, str(e)))
            continue
        chosen = path
        replay.__dict__.update(restored.__dict__)
        break
    c = replay._count
    snap_steps, snap_eps = (c["added_steps"], c["added"]) if chosen else (0, 0)
    lost_steps = lost_eps = None
    if added_steps is not None:
        lost_steps = int(added_steps) - snap_steps
        if lost_steps < 0:
            raise ValueError(f"the caller counts {added_steps} steps added but {chosen or directory} holds "
                             f"{snap_steps}: a snapshot from another run?")
    if added_episodes is not None:
        lost_eps = int(added_episodes) - snap_eps
        if lost_eps < 0:
            raise ValueError(f"the caller counts {added_episodes} episodes added but {chosen or directory} "
                             f"holds {snap_eps}: a snapshot from another run?")
    return RestoreReport(chosen, snap_steps, snap_eps, lost_steps, lost_eps, corrupt, incomplete)
