"""RecurrentReplay: whole-episode recurrent experience replay with burn-in windows and a demonstration store.

- Recurrent replay (R2D2, Kapturowski et al. 2019): the unit stored is a whole episode, sampled either whole
  (:meth:`RecurrentReplay.sample_episodes`) or as fixed-length windows preceded by a burn-in stretch that
  only warms the recurrent state up (:meth:`RecurrentReplay.sample_sequences`, R2D2 section 3). With a
  stored recurrent state in the record, the burn-in starts at the latest stored state at or before
  ``start - burn_in``; without one it starts at ``max(start - burn_in, 0)`` from the policy's initial state
  (R2D2's zero-state strategy, exact when it reaches the episode start: with VLN's 6-15-step episodes a
  burn-in of the window length usually does). VLN is partially observable, which is why AVAST
  ("AVAST: Attentive Variational State Tracker in a Reinforced Navigator", section 4.1) replaces the
  transition replay with a recurrent one.
- Demonstrations (R2D3, Paine et al. 2019; AVAST's RECED baseline, its section 5.2, which also reports
  that expert demonstrations did not help on unseen scans: the ratio is a knob, 0 by default): a separate
  store of expert episodes, FIFO on its own capacity, from which a ``demo_ratio`` share of every batch is drawn.
  R2D3 draws each element from the demo buffer with probability rho; here the demo count of a batch of n
  is n * rho rounded stochastically (floor, plus one with probability of the fraction), the same
  expectation with less variance between batches.
- Priorities (Schaul et al. 2016, as in R2D2): optional; P(i) proportional to (p_i + 1e-6)^alpha within each
  store, importance weights (N P(i))^-beta normalised by the store's largest weight.

Capacity is counted in decisions (steps): adding an episode evicts the oldest episodes (FIFO) until it
fits, and the evictions are counted. Every random draw comes from one seeded PCG64 generator, so the same
seed and the same calls give the same samples, and the replay's state (:meth:`RecurrentReplay.state_dict`,
which a snapshot file of :mod:`vlndist.replay.snapshot` holds) includes that generator's state: a restored
replay draws what the original would have.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import snapshot
from .codec import require, rng_from_state, rng_state
from .record import EpisodeRecord
from .store import EpisodeStore


class ReplaySize(NamedTuple):
    steps: int  # decisions stored, both stores
    episodes: int
    demo_steps: int  # the demonstration store's share of the above
    demo_episodes: int


class EpisodeBatch(NamedTuple):
    records: list  # EpisodeRecord copies: agent samples first, then demonstrations
    ids: np.ndarray  # int64 replay ids, for update_priorities
    weights: np.ndarray  # float64 importance weights (1.0 when uniform)
    is_demo: np.ndarray  # bool

    @property
    def windows(self) -> None:
        """Whole episodes (see :attr:`SequenceBatch.windows`)."""
        return None


class SequenceSlice(NamedTuple):
    """Decisions ``[start, end)`` of ``record`` are trained on; ``[burn_in_start, start)`` only warm up the
    recurrent state (R2D2 burn-in). ``0 <= burn_in_start <= start < end <= record.steps``."""

    record: EpisodeRecord
    start: int
    end: int
    burn_in_start: int


class SequenceBatch(NamedTuple):
    slices: list  # SequenceSlice
    ids: np.ndarray
    weights: np.ndarray
    is_demo: np.ndarray
    state_index: np.ndarray  # row of record.recurrent_state to start the burn-in from; -1: initial state

    @property
    def records(self) -> list:
        return [s.record for s in self.slices]

    @property
    def windows(self) -> np.ndarray:
        """(n, 4) int64: each slice's ``start, end, burn_in_start, state_index`` (what the learner takes)."""
        cols = [(s.start, s.end, s.burn_in_start) for s in self.slices]
        return np.column_stack([np.array(cols, dtype=np.int64).reshape(-1, 3), self.state_index])


def whole_windows(steps) -> np.ndarray:
    """The windows of whole episodes of ``steps`` decisions each: ``(0, T, 0, -1)`` rows."""
    T = np.asarray(steps, dtype=np.int64)
    zero = np.zeros_like(T)
    return np.column_stack([zero, T, zero, zero - 1])


COUNTERS = ("added", "added_steps", "demo_added", "demo_added_steps", "evicted", "evicted_steps",
            "sampled", "sampled_demo", "priority_updates", "stale_priority_updates")


class RecurrentReplay:
    def __init__(self, capacity_steps: int, demo_capacity_steps: int = 0, demo_ratio: float = 0.0,
                 prioritized: bool = False, alpha: float = 0.6, seed: int = 0):
        def bad(name, expected):
            raise ValueError(f"RecurrentReplay option {name}={locals_[name]!r} is invalid: expected {expected}")

        locals_ = dict(capacity_steps=capacity_steps, demo_capacity_steps=demo_capacity_steps,
                       demo_ratio=demo_ratio, prioritized=prioritized, alpha=alpha, seed=seed)
        if not _is_int(capacity_steps) or capacity_steps < 1:
            bad("capacity_steps", "an int >= 1")
        if not _is_int(demo_capacity_steps) or demo_capacity_steps < 0:
            bad("demo_capacity_steps", "an int >= 0")
        if not isinstance(demo_ratio, (int, float)) or isinstance(demo_ratio, bool) or not 0.0 <= demo_ratio <= 1.0:
            bad("demo_ratio", "a float in [0, 1]")
        if demo_ratio > 0 and demo_capacity_steps == 0:
            bad("demo_ratio", "0 when demo_capacity_steps is 0 (there is no demonstration store)")
        if not isinstance(prioritized, bool):
            bad("prioritized", "a bool")
        if not isinstance(alpha, (int, float)) or isinstance(alpha, bool) or not math.isfinite(alpha) or alpha < 0:
            bad("alpha", "a float >= 0")
        if not _is_int(seed) or seed < 0:
            bad("seed", "an int >= 0")
        self.config = dict(capacity_steps=int(capacity_steps), demo_capacity_steps=int(demo_capacity_steps),
                           demo_ratio=float(demo_ratio), prioritized=prioritized, alpha=float(alpha), seed=int(seed))
        self.demo_ratio = float(demo_ratio)
        self._agent = EpisodeStore(capacity_steps, False, prioritized, float(alpha))
        self._demo = EpisodeStore(demo_capacity_steps, True, prioritized, float(alpha)) if demo_capacity_steps else None
        self._rng = np.random.Generator(np.random.PCG64(int(seed)))
        self._next_id = 0
        self._count = dict.fromkeys(COUNTERS, 0)

    # --- adding ---------------------------------------------------------------------------------------
    def add(self, record: EpisodeRecord) -> int:
        """Store one episode (in the demo store when ``record.is_demo``); returns its replay id."""
        if not isinstance(record, EpisodeRecord):
            raise TypeError(f"RecurrentReplay.add takes an EpisodeRecord, got {type(record).__name__}")
        record.validate()  # cheap, and catches arrays edited after construction
        store = self._store_for(record.is_demo)
        rid = self._next_id
        ev_n, ev_steps = store.add(record, rid)
        self._next_id += 1
        c = self._count
        prefix = "demo_" if record.is_demo else ""
        c[prefix + "added"] += 1
        c[prefix + "added_steps"] += record.steps
        if prefix:
            c["added"] += 1
            c["added_steps"] += record.steps
        c["evicted"] += ev_n
        c["evicted_steps"] += ev_steps
        return rid

    def extend(self, records) -> list[int]:
        return [self.add(r) for r in records]

    def _store_for(self, is_demo: bool) -> EpisodeStore:
        if not is_demo:
            return self._agent
        if self._demo is None:
            raise ValueError("a demonstration (is_demo=True) needs a demo store: demo_capacity_steps is 0")
        return self._demo

    def _stores(self):
        return (self._agent,) if self._demo is None else (self._agent, self._demo)

    # --- sampling -------------------------------------------------------------------------------------
    def _demo_count(self, n: int) -> int:
        agent_n = self._agent.n
        demo_n = 0 if self._demo is None else self._demo.n
        if agent_n == 0 and demo_n == 0:
            raise ValueError("cannot sample from an empty replay")
        if demo_n == 0:
            return 0
        if agent_n == 0:
            return n
        x = n * self.demo_ratio
        k = math.floor(x)
        if x > k and self._rng.random() < x - k:
            k += 1
        return k

    def _draw(self, n: int, beta: float) -> list[tuple[EpisodeStore, np.ndarray, np.ndarray]]:
        if not _is_int(n) or n < 0:
            raise ValueError(f"the number of samples must be an int >= 0, got {n!r}")
        if not isinstance(beta, (int, float)) or not 0 <= beta <= 1:
            raise ValueError(f"beta must be in [0, 1], got {beta!r}")
        k_demo = self._demo_count(n)
        out = []
        for store, k in ((self._agent, n - k_demo), (self._demo, k_demo)):
            if k:
                slots, w = store.sample(self._rng, k, beta)
                out.append((store, slots, w))
        self._count["sampled"] += n
        self._count["sampled_demo"] += k_demo
        return out

    def sample_episodes(self, n: int, beta: float = 0.4) -> EpisodeBatch:
        """n whole episodes, with replacement (``demo_ratio`` of them, in expectation, demonstrations)."""
        recs, ids, ws, demo = [], [], [], []
        for store, slots, w in self._draw(n, beta):
            recs += [store.record(s) for s in slots.tolist()]
            ids.append(store.ep["id"][slots])
            ws.append(w)
            demo.append(np.full(len(slots), store.is_demo))
        return EpisodeBatch(recs, _cat(ids, np.int64), _cat(ws, np.float64), _cat(demo, bool))

    def sample_sequences(self, n: int, length: int, burn_in: int = 0, beta: float = 0.4) -> SequenceBatch:
        """n windows of ``length`` decisions (the whole episode when it is shorter) with up to ``burn_in``
        decisions of burn-in before each: an episode is drawn as in :meth:`sample_episodes`, then its window
        start uniformly among the full windows that fit. With a stored recurrent state the burn-in starts at
        the latest stored state at or before ``start - burn_in`` (so it may be up to ``state_stride - 1``
        decisions longer); ``state_index`` says which row."""
        if not _is_int(length) or length < 1:
            raise ValueError(f"sequence length must be an int >= 1, got {length!r}")
        if not _is_int(burn_in) or burn_in < 0:
            raise ValueError(f"burn_in must be an int >= 0, got {burn_in!r}")
        slices, ids, ws, demo, state_rows = [], [], [], [], []
        for store, slots, w in self._draw(n, beta):
            T = store.ep["steps"][slots].astype(np.int64)
            starts = self._rng.integers(0, np.maximum(T - length, 0) + 1)
            for s, t, start in zip(slots.tolist(), T.tolist(), starts.tolist()):
                rec = store.record(s)
                b0 = max(start - burn_in, 0)
                row = -1
                if rec.recurrent_state is not None:
                    row = b0 // rec.state_stride
                    b0 = row * rec.state_stride
                slices.append(SequenceSlice(rec, start, min(start + length, t), b0))
                state_rows.append(row)
            ids.append(store.ep["id"][slots])
            ws.append(w)
            demo.append(np.full(len(slots), store.is_demo))
        return SequenceBatch(slices, _cat(ids, np.int64), _cat(ws, np.float64), _cat(demo, bool),
                             np.array(state_rows, dtype=np.int64))

    def update_priorities(self, ids, priorities) -> int:
        """Set the priorities of sampled episodes (an id evicted meanwhile is skipped and counted as
        stale; for a repeated id the last value wins). Returns how many ids were found."""
        ids = np.asarray(ids, dtype=np.int64).ravel()
        p = np.asarray(priorities, dtype=np.float64).ravel()
        if ids.shape != p.shape:
            raise ValueError(f"update_priorities: {len(ids)} ids but {len(p)} priorities")
        if not np.isfinite(p).all() or (p < 0).any():
            raise ValueError("update_priorities: priorities must be finite and >= 0")
        found = np.zeros(len(ids), dtype=bool)
        for store in self._stores():
            slots = store.slots_of(ids)
            hit = slots >= 0
            if hit.any():
                store.set_priorities(slots[hit], p[hit])
            found |= hit
        n = int(found.sum())
        self._count["priority_updates"] += n
        self._count["stale_priority_updates"] += len(ids) - n
        return n

    # --- sizes and statistics -------------------------------------------------------------------------
    @property
    def size(self) -> ReplaySize:
        d = self._demo
        ds, de = (d.steps, d.n) if d is not None else (0, 0)
        return ReplaySize(self._agent.steps + ds, self._agent.n + de, ds, de)

    def __len__(self) -> int:
        return self.size.episodes

    @property
    def stats(self) -> dict:
        """Counters since creation (carried through snapshots) and the current sizes. ``sampled`` counts
        episodes and windows drawn; ``demo_fraction`` is the share of them that were demonstrations."""
        c = dict(self._count)
        c["demo_fraction"] = c["sampled_demo"] / c["sampled"] if c["sampled"] else 0.0
        s = self.size
        c.update(steps=s.steps, episodes=s.episodes, demo_steps=s.demo_steps, demo_episodes=s.demo_episodes)
        return c

    def records(self, demo: bool = False):
        """The stored records, oldest first (of the demo store when ``demo``)."""
        store = self._demo if demo else self._agent
        return iter(()) if store is None else store.records()

    def nbytes(self) -> int:
        """Bytes of the stores' arrays and lists (the replay's own memory, measured from the arrays)."""
        return sum(s.nbytes() for s in self._stores())

    # --- state ----------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The whole replay as plain msgpack-able values: ``config``, ``counters``, ``next_id``, ``rng``
        (the PCG64 state) and per store (``agent``, ``demo``: None without one) its
        :meth:`EpisodeStore.state_dict` (columns in FIFO order, not one message per record: a stored decision
        costs about 12 bytes plus a tenth of the ~45 bytes of its episode)."""
        return {"config": dict(self.config), "counters": dict(self._count), "next_id": self._next_id,
                "rng": rng_state(self._rng), "agent": self._agent.state_dict(),
                "demo": None if self._demo is None else self._demo.state_dict()}

    @classmethod
    def from_state_dict(cls, state: dict, where: str = "replay state: ") -> "RecurrentReplay":
        """A replay built from :meth:`state_dict`'s ``state``; a bad value raises a ValueError naming
        ``where`` and the field."""
        cfg = require(state, "config", dict, where)
        try:
            replay = cls(**cfg)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}field 'config': {e}") from None
        counters = require(state, "counters", dict, where)
        for k in COUNTERS:
            v = require(counters, k, int, where, f"counters.{k}")
            if v < 0:
                raise ValueError(f"{where}field 'counters.{k}': negative ({v})")
            replay._count[k] = v
        replay._next_id = next_id = require(state, "next_id", int, where)
        replay._rng = rng_from_state(require(state, "rng", dict, where), where)
        for name, store in (("agent", replay._agent), ("demo", replay._demo)):
            st = state.get(name)
            if store is None:
                if st is not None:
                    raise ValueError(f"{where}field 'demo': a demo store but demo_capacity_steps is 0")
                continue
            store.load_state_dict(st, where, name, next_id)
        if replay._demo is not None and np.intersect1d(replay._agent.ids(), replay._demo.ids()).size:
            raise ValueError(f"{where}field 'demo.id': ids shared with the agent store")
        return replay

    def load_state_dict(self, state: dict, where: str = "replay state: ") -> None:
        """Become the replay ``state`` describes: its configuration, records, counters and RNG state. On a
        ValueError this replay is unchanged (the state is loaded into a new one first)."""
        self.__dict__.update(self.from_state_dict(state, where).__dict__)

    # --- snapshots (vlndist.replay.snapshot: the state dict in a checksummed file envelope) -----------
    def snapshot_bytes(self) -> bytes:
        return snapshot.encode(self.state_dict())

    @classmethod
    def from_snapshot(cls, data: bytes, where: str = "replay snapshot: ") -> "RecurrentReplay":
        return snapshot.load_state(cls.from_state_dict, snapshot.decode(data, where), where)

    def restore(self, data: bytes) -> None:
        """Become the snapshotted replay: its configuration, records, counters and RNG state."""
        snapshot.load_state(self.load_state_dict, snapshot.decode(data), "replay snapshot: ")

    def save_snapshot(self, path) -> Path:
        return snapshot.save(self, path)

    def save_snapshot_in(self, directory, keep: int = 2) -> Path:
        """Save as ``directory/replay-<added steps>.msgpack``, keeping the ``keep`` newest."""
        return snapshot.save_in(self, directory, self._count["added_steps"], keep)

    def load_snapshot(self, path) -> None:
        snapshot.load(self, path)

    def restore_latest(self, directory, added_steps: int | None = None, added_episodes: int | None = None,
                       allow_fallback: bool = False):
        """Become the newest readable snapshot in ``directory``; a :class:`~vlndist.replay.snapshot.RestoreReport`
        (see :func:`vlndist.replay.snapshot.restore_latest`)."""
        return snapshot.restore_latest(self, directory, added_steps, added_episodes, allow_fallback,
                                       counts=_added)


def _added(replay: RecurrentReplay) -> tuple[int, int]:
    return replay._count["added_steps"], replay._count["added"]


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _cat(parts: list, dtype) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype=dtype)
