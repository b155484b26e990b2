"""EpisodeStore: the columnar FIFO storage under :class:`vlndist.replay.RecurrentReplay`.

A replay of a million decisions held as one Python object (and five numpy arrays) per episode would spend
most of its memory on object headers. Here a store keeps:

- per decision, five flat columns (viewpoint, action, behaviour log-probability, reward, oracle label:
  12 bytes), an append-only arena compacted in place when it runs out (amortised O(1) per step: the
  arena has a quarter of the capacity as slack, so a compaction copies the live steps once per
  capacity / 4 steps added);
- per episode, a ring of slots with numpy columns (id, episode, offset, length, final viewpoint, policy
  version, priority) plus the instruction id (interned: many episodes share one), and the recurrent states
  of the few records that carry them. FIFO order is ring order from ``head``; a sum tree over the slots
  serves prioritized sampling.

Records are materialised (copies, so later evictions cannot change them) only when sampled.

:meth:`EpisodeStore.state_dict` holds the columns in FIFO order plus the ring geometry (size, head), so that
:meth:`EpisodeStore.load_state_dict` lays the slots out as they were: the sum tree, rebuilt from the
priorities (it is a pure function of its leaves), is then the same and so are the samples.
"""

from __future__ import annotations

import sys

import numpy as np

from .codec import pack_array, require, unpack_array
from .record import LOGP_TOLERANCE, NO_ORACLE, STATE_DTYPE, EpisodeRecord
from .sumtree import SumTree

STEP_COLUMNS = {"viewpoints": np.int16, "actions": np.uint8, "behaviour_logp": np.float32,
                "rewards": np.float32, "oracle_actions": np.uint8}
EPISODE_COLUMNS = {"id": np.int64, "episode": np.int32, "steps": np.uint16, "final_viewpoint": np.int16,
                   "policy_version": np.int64, "priority": np.float64}
PRIORITY_EPS = 1e-6  # added to every priority: an episode with zero error stays sampleable


class EpisodeStore:
    def __init__(self, capacity_steps: int, is_demo: bool, prioritized: bool, alpha: float, slots: int = 64):
        self.capacity = int(capacity_steps)
        self.is_demo = is_demo
        self.prioritized = prioritized
        self.alpha = alpha
        self.max_arena = self.capacity + max(self.capacity // 4, 1)
        self._alloc_slots(_pow2(slots))
        self._alloc_arena(min(self.max_arena, 4096))
        self.head = self.n = self.steps = 0
        self.wpos = 0

    # --- allocation -----------------------------------------------------------------------------------
    def _alloc_slots(self, size: int) -> None:
        self.ring = size
        self.ep = {k: np.zeros(size, dtype=d) for k, d in EPISODE_COLUMNS.items()}
        self.offset = np.zeros(size, dtype=np.int64)
        self.instr: list[str | None] = [None] * size
        self.states: dict[int, tuple[int, np.ndarray]] = {}  # id -> (stride, (K, H) float16)
        self.tree = SumTree(size) if self.prioritized else None

    def _alloc_arena(self, size: int) -> None:
        self.arena_size = size
        self.col = {k: np.zeros(size, dtype=d) for k, d in STEP_COLUMNS.items()}

    def fifo_slots(self) -> np.ndarray:
        return (self.head + np.arange(self.n)) % self.ring

    def _grow_slots(self) -> None:
        """Double the ring, laying the episodes out again from slot 0 in FIFO order."""
        order = self.fifo_slots()
        ep, off, instr, states = self.ep, self.offset, self.instr, self.states
        leaves = self.tree.leaves[order] if self.tree is not None else None
        self._alloc_slots(self.ring * 2)
        for k in ep:
            self.ep[k][:self.n] = ep[k][order]
        self.offset[:self.n] = off[order]
        self.instr[:self.n] = [instr[s] for s in order.tolist()]
        self.states = states
        if self.tree is not None:
            full = np.zeros(self.ring)
            full[:self.n] = leaves
            self.tree = SumTree.from_leaves(full)
        self.head = 0

    def _take_steps(self, T: int) -> int:
        """Arena offset for T new steps: append, else compact the live steps to the front (growing the
        arena, up to capacity + slack, when that is still too small)."""
        if self.wpos + T <= self.arena_size:
            off = self.wpos
            self.wpos += T
            return off
        size = self.arena_size
        # grow (doubling) while the live steps would fill more than 3/4 of it: compactions stay rare
        while size < self.max_arena and self.steps + T > size * 3 // 4:
            size = min(size * 2, self.max_arena)
        order = self.fifo_slots()
        lengths = self.ep["steps"][order].astype(np.int64)
        idx = _ranges(self.offset[order], lengths)
        old = self.col
        if size != self.arena_size:
            self._alloc_arena(size)
        for k, a in old.items():
            self.col[k][:len(idx)] = a[idx]  # a[idx] is a copy: in place is safe
        self.offset[order] = np.cumsum(lengths) - lengths
        self.wpos = self.steps + T
        return self.steps

    # --- FIFO -----------------------------------------------------------------------------------------
    def add(self, rec: EpisodeRecord, rid: int) -> tuple[int, int]:
        """Store ``rec`` under id ``rid``; returns (episodes, steps) evicted to make room."""
        T = rec.steps
        if T > self.capacity:
            kind = "demo_capacity_steps" if self.is_demo else "capacity_steps"
            raise ValueError(f"an episode of {T} steps does not fit the replay ({kind}={self.capacity})")
        ev_n = ev_steps = 0
        while self.steps + T > self.capacity:
            ev_steps += self.evict_oldest()
            ev_n += 1
        if self.n == self.ring:
            self._grow_slots()
        off = self._take_steps(T)
        self.col["viewpoints"][off:off + T] = rec.viewpoints[:T]
        for k in ("actions", "behaviour_logp", "rewards", "oracle_actions"):
            self.col[k][off:off + T] = getattr(rec, k)
        s = (self.head + self.n) % self.ring
        e = self.ep
        e["id"][s], e["episode"][s], e["steps"][s] = rid, rec.episode, T
        e["final_viewpoint"][s] = rec.viewpoints[T]
        e["policy_version"][s], e["priority"][s] = rec.policy_version, rec.priority
        self.offset[s] = off
        self.instr[s] = sys.intern(rec.instr_id)
        if rec.recurrent_state is not None:
            self.states[rid] = (rec.state_stride, rec.recurrent_state.copy())
        if self.tree is not None:
            self.tree.set([s], self.leaf_value(rec.priority))
        self.n += 1
        self.steps += T
        return ev_n, ev_steps

    def evict_oldest(self) -> int:
        s = self.head
        T = int(self.ep["steps"][s])
        self.states.pop(int(self.ep["id"][s]), None)
        self.instr[s] = None
        if self.tree is not None:
            self.tree.set([s], 0.0)
        self.head = (self.head + 1) % self.ring
        self.n -= 1
        self.steps -= T
        if self.n == 0:
            self.wpos = 0
        return T

    def leaf_value(self, priority) -> np.ndarray:
        """(p + eps)^alpha, one C ``pow`` per value: numpy's vectorised power may round differently from
        its scalar path on some CPUs, and a restored tree must hold exactly the original's leaves."""
        a = self.alpha
        return np.array([(p + PRIORITY_EPS) ** a for p in np.asarray(priority, dtype=np.float64).ravel().tolist()])

    # --- lookup ---------------------------------------------------------------------------------------
    def slots_of(self, ids: np.ndarray) -> np.ndarray:
        """Slot of each id (-1 where not stored): ids grow in FIFO order, so a binary search of the ring's
        (at most two) sorted segments finds them without an index."""
        ids = np.asarray(ids, dtype=np.int64)
        out = np.full(len(ids), -1, dtype=np.int64)
        first = min(self.n, self.ring - self.head)
        for lo, count in ((self.head, first), (0, self.n - first)):
            if count <= 0:
                continue
            seg = self.ep["id"][lo:lo + count]
            pos = np.searchsorted(seg, ids)
            hit = (pos < count) & (seg[np.minimum(pos, count - 1)] == ids)
            out[hit] = lo + pos[hit]
        return out

    def set_priorities(self, slots: np.ndarray, priorities: np.ndarray) -> None:
        self.ep["priority"][slots] = priorities
        if self.tree is not None:
            self.tree.set(slots, self.leaf_value(priorities))

    # --- sampling -------------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, k: int, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """k slots (with replacement) and their importance weights: uniform, or P(i) = p_i^alpha / sum,
        with weights (N P(i))^-beta normalised by the largest possible weight (Schaul et al. 2016)."""
        if self.tree is None:
            return (self.head + rng.integers(0, self.n, size=k)) % self.ring, np.ones(k)
        total = self.tree.total
        u = rng.random(k) * total
        slots = self.tree.find(u)
        leaves = self.tree.leaves
        p = leaves[slots] / total
        pmin = leaves[self.fifo_slots()].min() / total
        return slots, (p / pmin) ** (-beta)

    def record(self, s: int) -> EpisodeRecord:
        e = self.ep
        T, off = int(e["steps"][s]), int(self.offset[s])
        c = self.col
        vp = np.empty(T + 1, dtype=np.int16)
        vp[:T] = c["viewpoints"][off:off + T]
        vp[T] = e["final_viewpoint"][s]
        rid = int(e["id"][s])
        stride, state = self.states.get(rid, (0, None))
        return EpisodeRecord._trusted(
            episode=int(e["episode"][s]), instr_id=self.instr[s], viewpoints=vp,
            actions=c["actions"][off:off + T].copy(), behaviour_logp=c["behaviour_logp"][off:off + T].copy(),
            rewards=c["rewards"][off:off + T].copy(), oracle_actions=c["oracle_actions"][off:off + T].copy(),
            policy_version=int(e["policy_version"][s]), is_demo=self.is_demo, priority=float(e["priority"][s]),
            recurrent_state=None if state is None else state.copy(), state_stride=stride)

    def records(self):
        """Every stored record, oldest first."""
        for s in self.fifo_slots().tolist():
            yield self.record(s)

    def ids(self) -> np.ndarray:
        """The stored replay ids, oldest first."""
        return self.ep["id"][self.fifo_slots()]

    def nbytes(self) -> int:
        """Bytes held by the arrays (arena, slot columns, tree, states): the measured part of the memory."""
        n = sum(a.nbytes for a in self.col.values()) + sum(a.nbytes for a in self.ep.values()) + self.offset.nbytes
        n += sys.getsizeof(self.instr) + sum(s.nbytes for _, s in self.states.values())
        return n + (self.tree.tree.nbytes if self.tree is not None else 0)

    # --- state ----------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The stored episodes as plain msgpack-able columns (arrays as :func:`codec.pack_array`), FIFO
        order: per decision the five step columns, per episode its columns and instruction id, the
        recurrent states of the records that carry them, and the ring's size and head."""
        order = self.fifo_slots()
        lengths = self.ep["steps"][order].astype(np.int64)
        idx = _ranges(self.offset[order], lengths)
        cols = {k: pack_array(self.ep[k][order]) for k in EPISODE_COLUMNS}
        cols.update({k: pack_array(self.col[k][idx]) for k in STEP_COLUMNS})
        ids = self.ep["id"][order].tolist()
        pos = [i for i, rid in enumerate(ids) if rid in self.states]
        states = None
        if pos:
            strides = [self.states[ids[i]][0] for i in pos]
            states = {"index": pack_array(np.array(pos, dtype=np.int32)),
                      "stride": pack_array(np.array(strides, dtype=np.uint16)),
                      "data": pack_array(np.concatenate([self.states[ids[i]][1] for i in pos]))}
        return {"ring": self.ring, "head": self.head, "columns": cols,
                "instr_id": [self.instr[s] for s in order.tolist()], "states": states}

    def load_state_dict(self, state: dict, where: str = "", name: str = "store", next_id: int | None = None) -> None:
        """Replace the stored episodes with those of :meth:`state_dict`'s ``state``. Everything is checked
        before the store changes; a bad value raises a ValueError naming ``where`` and the field
        (``<name>.<field>``). ``next_id``: the replay's next id, which every stored id must be below."""
        def fail(f, msg):
            raise ValueError(f"{where}field '{name}.{f}': {msg}")

        def arr(cols, k, dtype):
            return unpack_array(cols.get(k), f"{name}.{k}", np.dtype(dtype).str, 1, where)

        if not isinstance(state, dict):
            raise ValueError(f"{where}field {name!r}: missing or not a map")
        cols = require(state, "columns", dict, where, f"{name}.columns")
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
        if total > self.capacity:
            fail("steps", f"{total} steps stored, above the capacity {self.capacity}")
        ids = ep["id"]
        if n and (ids.min() < 0 or (np.diff(ids) <= 0).any() or (next_id is not None and ids.max() >= next_id)):
            bound = "..." if next_id is None else f"next_id={next_id}"
            fail("id", f"ids must increase (FIFO order) within [0, {bound})")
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
        instr = require(state, "instr_id", list, where, f"{name}.instr_id")
        if len(instr) != n or not all(isinstance(s, str) and s for s in instr):
            fail("instr_id", f"expected {n} non-empty strings")
        ring = require(state, "ring", int, where, f"{name}.ring")
        head = require(state, "head", int, where, f"{name}.head")
        if ring < max(n, 1) or ring != _pow2(ring) or ring > max(64, _pow2(self.capacity)):
            fail("ring", f"{ring} is not a power of two >= {n} (and at most the capacity's)")
        if not 0 <= head < ring:
            fail("head", f"{head} outside the ring of {ring}")
        states = _load_states(state.get("states"), T, ids, where, name)

        # lay the store out as it was: same ring geometry, so the same sum tree and the same samples
        self._alloc_slots(ring)
        slots = (head + np.arange(n)) % ring
        for k in EPISODE_COLUMNS:
            self.ep[k][slots] = ep[k]
        self._alloc_arena(min(self.max_arena, max(4096, total + total // 3 + 1)))
        for k in STEP_COLUMNS:
            self.col[k][:total] = step[k]
        self.offset[slots] = np.cumsum(T) - T
        for s, iid in zip(slots.tolist(), instr):
            self.instr[s] = sys.intern(iid)
        self.states = states
        self.head, self.n, self.steps, self.wpos = head, n, total, total
        if self.tree is not None:
            leaves = np.zeros(ring)
            leaves[slots] = self.leaf_value(ep["priority"])
            self.tree = SumTree.from_leaves(leaves)


def _load_states(st, T: np.ndarray, ids: np.ndarray, where: str, name: str) -> dict:
    """``state_dict``'s ``states`` (or None) back to ``{id: (stride, (K, H) float16)}``, checked."""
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


def _pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 0).bit_length()


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenated ``arange(s, s + l)`` for each pair, vectorised."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    ends = np.cumsum(lengths)
    idx = np.arange(total, dtype=np.int64)
    return idx + np.repeat(starts - (ends - lengths), lengths)
