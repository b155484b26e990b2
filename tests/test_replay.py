"""vlndist.replay: records and their msgpack form, the recurrent replay (FIFO, uniform / prioritized episodes,
burn-in windows, the demonstration ratio), snapshots and their recovery, and re-simulation in BatchEnv."""

from __future__ import annotations

import ast
import collections
import os
from pathlib import Path

import msgpack
import numpy as np
import pytest

from vlndist.data import DataDir
from vlndist.env.batch import BatchEnv
from vlndist.env.config import EnvConfig
from vlndist.replay import (NO_ORACLE, EpisodeRecord, RecurrentReplay, record_rollouts, resimulate,
                            snapshot, snapshot_files)


def make_record(rng, T=None, episode=0, demo=False, priority=None, state_stride=0, hidden=8) -> EpisodeRecord:
    T = int(rng.integers(6, 16)) if T is None else T
    state = None
    if state_stride:
        state = rng.normal(size=(-(-T // state_stride), hidden)).astype(np.float16)
    return EpisodeRecord(
        episode=episode, instr_id=f"{1000 + episode}_{episode % 3}", viewpoints=rng.integers(0, 300, T + 1),
        actions=rng.integers(0, 12, T), behaviour_logp=-rng.exponential(1.0, T), rewards=rng.normal(size=T),
        oracle_actions=np.where(rng.random(T) < 0.2, NO_ORACLE, rng.integers(0, 12, T)),
        policy_version=int(rng.integers(0, 1000)), is_demo=demo,
        priority=float(rng.random()) if priority is None else priority,
        recurrent_state=state, state_stride=state_stride)


def filled(seed=0, n=60, **kw) -> RecurrentReplay:
    kw = {"capacity_steps": 400, "demo_capacity_steps": 120, "demo_ratio": 0.25, "prioritized": True, **kw}
    rp = RecurrentReplay(seed=seed, **kw)
    rng = np.random.default_rng(123)
    for i in range(n):
        rp.add(make_record(rng, episode=i, demo=i % 5 == 0 and kw["demo_capacity_steps"] > 0,
                           state_stride=4 if i % 7 == 0 else 0))
    return rp


# --- EpisodeRecord ------------------------------------------------------------------------------------
def test_record_msgpack_round_trip_and_dtypes():
    rng = np.random.default_rng(0)
    for stride in (0, 3):
        r = make_record(rng, T=9, episode=5, state_stride=stride)
        assert r.viewpoints.dtype == np.int16 and r.actions.dtype == np.uint8
        assert r.behaviour_logp.dtype == np.float32 and r.rewards.dtype == np.float32
        back = EpisodeRecord.from_msgpack(r.to_msgpack())
        assert back == r and back.steps == 9 and len(back.viewpoints) == 10
        assert back.behaviour_logp.tobytes() == r.behaviour_logp.tobytes()  # bit-exact
        if stride:
            assert back.recurrent_state.dtype == np.float16 and back.recurrent_state.shape == (3, 8)
            assert np.array_equal(back.state_at(6), r.recurrent_state[2])
    assert r != make_record(rng, T=9)


@pytest.mark.parametrize("field,value,needle", [
    ("viewpoints", np.zeros(5), "viewpoints"),  # T + 1 = 9 expected
    ("viewpoints", -np.ones(9), "viewpoints"),
    ("actions", np.full(8, 255), "actions"),
    ("actions", np.full(8, 300), "actions"),
    ("behaviour_logp", np.full(8, 0.5), "behaviour_logp"),
    ("rewards", np.full(8, np.nan), "rewards"),
    ("oracle_actions", np.zeros(7), "oracle_actions"),
    ("priority", -1.0, "priority"),
    ("instr_id", "", "instr_id"),
    ("state_stride", 2, "state_stride"),
])
def test_record_validation_names_the_field(field, value, needle):
    rng = np.random.default_rng(1)
    good = make_record(rng, T=8)
    kw = {k: getattr(good, k) for k in good.__dataclass_fields__}
    kw[field] = value
    with pytest.raises(ValueError, match=needle):
        EpisodeRecord(**kw)


def test_corrupt_record_bytes_name_the_field():
    rng = np.random.default_rng(2)
    data = make_record(rng, T=8).to_msgpack()
    m = msgpack.unpackb(data)

    def with_(**changes):
        return msgpack.packb({**m, **changes}, use_bin_type=True)

    cases = [
        (with_(actions=["|u1", [9], m["actions"][2]]), "actions"),  # shape vs bytes
        (with_(rewards=["<f8", m["rewards"][1], m["rewards"][2]]), "rewards"),  # dtype
        (with_(behaviour_logp=["<f4", [8], m["behaviour_logp"][2][:-1]]), "behaviour_logp"),
        (with_(episode="seven"), "episode"),
        (with_(is_demo=1), "is_demo"),
        (with_(oracle_actions=["|u1", [7], m["oracle_actions"][2][:7]]), "oracle_actions"),  # length vs T
        (msgpack.packb({k: v for k, v in m.items() if k != "viewpoints"}), "viewpoints"),
        (with_(bogus=1), "bogus"),
        (data[:-5], "msgpack"),
        (b"\x92\x01\x02", "map"),
    ]
    for bad, needle in cases:
        with pytest.raises(ValueError, match=needle):
            EpisodeRecord.from_msgpack(bad)


def test_random_corruption_of_a_record_is_a_value_error_or_a_valid_record():
    rng = np.random.default_rng(3)
    data = bytearray(make_record(rng, T=10).to_msgpack())
    for _ in range(400):
        bad = bytearray(data)
        for i in rng.integers(0, len(bad), size=int(rng.integers(1, 4))):
            bad[i] = int(rng.integers(0, 256))
        try:
            rec = EpisodeRecord.from_msgpack(bytes(bad))
        except ValueError:
            continue
        rec.validate()  # what decodes is a consistent record (a flipped value can be a legal value)


# --- FIFO, sizes, counters ----------------------------------------------------------------------------
def test_fifo_eviction_order_and_counts():
    rng = np.random.default_rng(4)
    rp = RecurrentReplay(capacity_steps=30)
    lengths = [10, 8, 7, 5, 9, 10, 3]
    recs = [make_record(rng, T=T, episode=i) for i, T in enumerate(lengths)]
    for r in recs:
        rp.add(r)
    # 10+8+7+5 = 30 fits; +9 evicts the 10 (20 + 9 = 29); +10 evicts the 8 and the 7 (14 + 10 = 24); +3 = 27
    kept = list(rp.records())
    assert [r.episode for r in kept] == [3, 4, 5, 6]
    assert kept == recs[3:]
    s = rp.stats
    assert (s["added"], s["added_steps"]) == (7, sum(lengths))
    assert (s["evicted"], s["evicted_steps"]) == (3, 25)
    assert rp.size.steps == 27 == s["steps"] and rp.size.episodes == 4 == len(rp)
    with pytest.raises(ValueError, match="capacity_steps=30"):
        rp.add(make_record(rng, T=31))
    with pytest.raises(ValueError, match="demo_capacity_steps is 0"):
        rp.add(make_record(rng, T=5, demo=True))


@pytest.mark.parametrize("cap", [997, 20_011])
def test_store_matches_a_reference_fifo_through_growth_and_compaction(cap):
    """Many adds through ring growth, arena growth and compaction: the stored records are always the
    newest episodes that fit, byte for byte, and priority updates find their ids."""
    rng = np.random.default_rng(5)
    rp = RecurrentReplay(capacity_steps=cap, prioritized=True)
    ref = collections.deque()
    for i in range(3000):
        r = make_record(rng, T=int(rng.integers(1, 16)), episode=i, state_stride=5 if i % 11 == 0 else 0)
        rid = rp.add(r)
        ref.append((rid, r))
        while sum(x.steps for _, x in ref) > cap:
            ref.popleft()
        if i % 97 == 0:
            assert list(rp.records()) == [x for _, x in ref]
            ids = [rid for rid, _ in ref][::3]
            assert rp.update_priorities(ids + [-5, 10**9], np.ones(len(ids) + 2)) == len(ids)
            for rid2, x in ref:
                if rid2 in ids:
                    x.priority = 1.0
    assert rp.size.steps == sum(x.steps for _, x in ref)
    assert rp.stats["stale_priority_updates"] == 2 * len(range(0, 3000, 97))


# --- sampling -----------------------------------------------------------------------------------------
def test_uniform_and_prioritized_sampling_frequencies():
    rng = np.random.default_rng(6)
    N, draws = 10, 60_000
    prios = np.arange(1, N + 1, dtype=float)
    for prioritized in (False, True):
        rp = RecurrentReplay(capacity_steps=1000, prioritized=prioritized, alpha=0.6, seed=11)
        ids = [rp.add(make_record(rng, T=8, episode=i, priority=float(p))) for i, p in enumerate(prios)]
        counts = collections.Counter()
        for _ in range(draws // 500):
            counts.update(rp.sample_episodes(500).ids.tolist())
        freq = np.array([counts[i] for i in ids]) / draws
        expected = np.full(N, 1 / N) if not prioritized else (prios + 1e-6) ** 0.6 / ((prios + 1e-6) ** 0.6).sum()
        sigma = np.sqrt(expected * (1 - expected) / draws)
        assert np.all(np.abs(freq - expected) < 5 * sigma), (prioritized, freq, expected)
    # the weights: (N P(i))^-beta normalised by the largest (the lowest-priority episode's)
    b = rp.sample_episodes(2000, beta=1.0)
    p = ((prios + 1e-6) ** 0.6)[b.ids] / ((prios + 1e-6) ** 0.6).sum()
    assert np.allclose(b.weights, p.min() / p)
    assert np.isclose(b.weights[b.ids == 0], 1.0).all() and (b.weights <= 1.0 + 1e-12).all()


def test_priority_updates_change_sampling():
    rng = np.random.default_rng(7)
    rp = RecurrentReplay(capacity_steps=1000, prioritized=True, alpha=1.0)
    ids = [rp.add(make_record(rng, T=5, episode=i, priority=1.0)) for i in range(4)]
    rp.update_priorities([ids[2]], [97.0])
    counts = collections.Counter(rp.sample_episodes(5000).ids.tolist())
    assert 0.95 < counts[ids[2]] / 5000 < 0.99  # 97 / 100 expected
    assert next(r for r in rp.records() if r.episode == 2).priority == 97.0
    with pytest.raises(ValueError, match="finite"):
        rp.update_priorities([ids[0]], [np.nan])


def test_sequences_with_burn_in_stay_inside_the_episode():
    rng = np.random.default_rng(8)
    rp = RecurrentReplay(capacity_steps=2000, seed=3)
    for i in range(40):
        rp.add(make_record(rng, T=int(rng.integers(1, 16)), episode=i, state_stride=4 if i % 2 else 0))
    length, burn_in = 5, 3
    starts = collections.defaultdict(set)
    for _ in range(100):
        b = rp.sample_sequences(32, length, burn_in)
        assert len(b.slices) == 32 == len(b.ids) == len(b.state_index)
        for (rec, start, end, b0), row in zip(b.slices, b.state_index.tolist()):
            T = rec.steps
            assert 0 <= b0 <= start < end <= T
            assert end - start == min(length, T)
            if rec.recurrent_state is None:
                assert row == -1 and b0 == max(start - burn_in, 0)
            else:  # the latest stored state at or before start - burn_in
                assert b0 % rec.state_stride == 0 and row == b0 // rec.state_stride
                assert max(start - burn_in, 0) - rec.state_stride < b0 <= max(start - burn_in, 0)
                assert rec.state_at(b0) is not None
            starts[(rec.episode, T)].add(start)
    for (_, T), seen in starts.items():  # every full window's start comes up
        assert seen == set(range(max(T - length, 0) + 1))


def test_demo_ratio_within_tolerance():
    rng = np.random.default_rng(9)
    rp = RecurrentReplay(capacity_steps=500, demo_capacity_steps=200, demo_ratio=0.25, seed=5)
    for i in range(30):
        rp.add(make_record(rng, episode=i, demo=i % 3 == 0))
    per_batch = []
    for _ in range(2000):
        b = rp.sample_episodes(10)
        assert all(r.is_demo == d for r, d in zip(b.records, b.is_demo))
        per_batch.append(int(b.is_demo.sum()))
    assert set(per_batch) <= {2, 3}  # 10 * 0.25 = 2.5, rounded stochastically
    assert abs(np.mean(per_batch) / 10 - 0.25) < 0.01
    assert abs(rp.stats["demo_fraction"] - 0.25) < 0.01
    seq = rp.sample_sequences(40, 4, 2)
    assert int(seq.is_demo.sum()) == 10 and all(s.record.is_demo for s, d in zip(seq.slices, seq.is_demo) if d)
    # one store empty: the batch comes from the other
    only_agent = RecurrentReplay(capacity_steps=100, demo_capacity_steps=100, demo_ratio=0.5)
    only_agent.add(make_record(rng))
    assert not only_agent.sample_episodes(8).is_demo.any()
    only_demo = RecurrentReplay(capacity_steps=100, demo_capacity_steps=100, demo_ratio=0.5)
    only_demo.add(make_record(rng, demo=True))
    assert only_demo.sample_episodes(8).is_demo.all()
    with pytest.raises(ValueError, match="empty"):
        RecurrentReplay(capacity_steps=10).sample_episodes(1)
    with pytest.raises(ValueError, match="demo_ratio"):
        RecurrentReplay(capacity_steps=10, demo_ratio=0.3)


def _draws(rp, rounds=5):
    out = []
    for _ in range(rounds):
        e = rp.sample_episodes(16)
        s = rp.sample_sequences(16, 5, 2)
        out.append((e.ids.tolist(), e.weights.tolist(), [(x.start, x.end, x.burn_in_start) for x in s.slices],
                    s.ids.tolist(), [r.to_msgpack() for r in e.records]))
        rp.update_priorities(e.ids, np.linspace(0.1, 3.0, len(e.ids)))
    return out


def test_same_seed_same_samples():
    for prioritized in (False, True):
        a, b = filled(seed=4, prioritized=prioritized), filled(seed=4, prioritized=prioritized)
        assert _draws(a) == _draws(b)
        assert _draws(filled(seed=5, prioritized=prioritized)) != _draws(filled(seed=4, prioritized=prioritized))


# --- snapshots ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("prioritized", [False, True])
def test_snapshot_round_trip_continues_with_the_same_samples(prioritized):
    rp = filled(seed=2, n=200, prioritized=prioritized)  # well past capacity: evictions, a wrapped ring
    _draws(rp, 2)
    data = rp.snapshot_bytes()
    back = RecurrentReplay(capacity_steps=1)
    back.restore(data)
    assert back.config == rp.config and back.stats == rp.stats and back.size == rp.size
    assert list(back.records()) == list(rp.records())
    assert list(back.records(demo=True)) == list(rp.records(demo=True))
    assert back.snapshot_bytes() == data
    assert _draws(back) == _draws(rp)  # the RNG state and the sum tree came back exactly
    rng = np.random.default_rng(0)
    new = make_record(rng)
    assert back.add(new) == rp.add(new)  # ids continue
    assert _draws(back) == _draws(rp)


def test_snapshot_files_are_atomic_and_corruption_names_the_file(tmp_path):
    rp = filled()
    path = rp.save_snapshot(tmp_path / "snap" / "replay.msgpack")
    assert path.exists() and [p.name for p in path.parent.iterdir()] == ["replay.msgpack"]  # no temp left
    other = RecurrentReplay(capacity_steps=5)
    other.load_snapshot(path)
    assert list(other.records()) == list(rp.records())
    data = path.read_bytes()
    rng = np.random.default_rng(10)
    for i in list(rng.integers(0, len(data), size=150)) + [len(data) - 1]:
        bad = bytearray(data)
        bad[i] ^= 1 << int(rng.integers(0, 8))
        path.write_bytes(bytes(bad))
        with pytest.raises(ValueError, match=str(path)):
            other.load_snapshot(path)
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="replay.msgpack"):
        other.load_snapshot(path)


def test_snapshot_field_errors_are_named():
    from vlndist.replay.codec import seal, unseal

    rp = filled()
    body = unseal(rp.snapshot_bytes(), "snapshot", 1)
    bad = dict(body, agent=dict(body["agent"], columns=dict(body["agent"]["columns"])))
    a = bad["agent"]["columns"]["actions"]
    bad["agent"]["columns"]["actions"] = [a[0], [a[1][0] - 1], a[2][:-1]]
    with pytest.raises(ValueError, match="agent.actions"):
        RecurrentReplay.from_snapshot(seal("snapshot", 1, bad))
    bad = dict(body, counters={k: v for k, v in body["counters"].items() if k != "evicted"})
    with pytest.raises(ValueError, match="counters.evicted"):
        RecurrentReplay.from_snapshot(seal("snapshot", 1, bad))
    bad = dict(body, rng={"bit_generator": "MT19937"})
    with pytest.raises(ValueError, match="rng"):
        RecurrentReplay.from_snapshot(seal("snapshot", 1, bad))


def test_restore_latest_counts_what_was_lost(tmp_path):
    rng = np.random.default_rng(11)
    rp = RecurrentReplay(capacity_steps=300, seed=1)
    added = 0
    for i in range(10):
        rp.add(make_record(rng, T=7, episode=i))
        added += 7
    first = rp.save_snapshot_in(tmp_path)
    for i in range(5):
        rp.add(make_record(rng, T=6, episode=10 + i))
        added += 6
    second = rp.save_snapshot_in(tmp_path)
    expect = list(rp.records())
    for i in range(3):  # added after the last snapshot, then the process dies
        rp.add(make_record(rng, T=9, episode=20 + i))
        added += 9
    (tmp_path / ".replay-000000999999.msgpack.tmp-4242").write_bytes(b"half a snap")  # an interrupted save
    assert [p for _, p in snapshot_files(tmp_path)] == [second, first]

    fresh = RecurrentReplay(capacity_steps=300, seed=1)
    report = fresh.restore_latest(tmp_path, added_steps=added, added_episodes=18)
    assert report.path == second and report.lost_steps == 27 and report.lost_episodes == 3
    assert report.added_steps == 100 and len(report.incomplete) == 1 and not report.corrupt
    assert list(fresh.records()) == expect and "lost 27 steps" in str(report)

    # the newest snapshot corrupt: an error naming it, unless falling back (then it is kept aside)
    blob = bytearray(second.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    second.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match=second.name):
        RecurrentReplay(capacity_steps=300).restore_latest(tmp_path, added_steps=added)
    fresh = RecurrentReplay(capacity_steps=300)
    report = fresh.restore_latest(tmp_path, added_steps=added, allow_fallback=True)
    assert report.path == first and report.lost_steps == added - 70 and len(fresh) == 10
    assert report.corrupt[0][0].name == second.name + ".corrupt" and report.corrupt[0][0].exists()
    assert not second.exists()

    empty = RecurrentReplay(capacity_steps=300).restore_latest(tmp_path / "none", added_steps=added)
    assert empty.path is None and empty.lost_steps == added
    with pytest.raises(ValueError, match="another run"):
        RecurrentReplay(capacity_steps=300).restore_latest(tmp_path, added_steps=5)


def test_save_snapshot_in_keeps_the_newest(tmp_path):
    rng = np.random.default_rng(12)
    rp = RecurrentReplay(capacity_steps=100)
    for i in range(4):
        rp.add(make_record(rng, T=5, episode=i))
        rp.save_snapshot_in(tmp_path, keep=2)
    assert sorted(os.listdir(tmp_path)) == ["replay-000000000015.msgpack", "replay-000000000020.msgpack"]


@pytest.mark.parametrize("prioritized", [False, True])
def test_state_dict_round_trip(prioritized):
    """A replay's state is plain msgpack; loaded into a fresh replay it gives the same records (priorities
    included), sizes, counters and samples. A bad state names the field and leaves the replay as it was."""
    rp = filled(seed=6, n=150, prioritized=prioritized)
    _draws(rp, 2)
    state = rp.state_dict()
    state = msgpack.unpackb(msgpack.packb(state, use_bin_type=True), raw=False)  # nothing but msgpack types
    fresh = RecurrentReplay(capacity_steps=7, seed=99)
    fresh.load_state_dict(state)
    assert fresh.config == rp.config and fresh.size == rp.size and fresh.stats == rp.stats
    for demo in (False, True):
        assert list(fresh.records(demo)) == list(rp.records(demo))
        assert [r.priority for r in fresh.records(demo)] == [r.priority for r in rp.records(demo)]
    assert fresh.state_dict() == rp.state_dict()
    assert _draws(fresh) == _draws(rp)

    bad = dict(state, agent=dict(state["agent"], columns=dict(state["agent"]["columns"])))
    p = bad["agent"]["columns"]["priority"]
    bad["agent"]["columns"]["priority"] = [p[0], p[1], np.full(p[1], -1.0).tobytes()]
    before = fresh.state_dict()
    with pytest.raises(ValueError, match="agent.priority"):
        fresh.load_state_dict(bad)
    assert fresh.state_dict() == before


def test_snapshot_module_is_only_the_envelope(tmp_path):
    """snapshot.py imports nothing of the replay (it works on any state_dict / load_state_dict object),
    and the replay package has no import cycle."""
    imports = {}
    for path in Path(snapshot.__file__).parent.glob("*.py"):
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                found |= {node.module.split(".")[0]} if node.module else {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("vlndist.replay."):
                found.add(node.module.split(".")[2])
            elif isinstance(node, ast.Import):
                found |= {a.name.split(".")[2] for a in node.names if a.name.startswith("vlndist.replay.")}
        imports[path.stem] = found - {path.stem}
    assert "buffer" not in imports["snapshot"] and imports["snapshot"] <= {"codec"}

    def reaches(a, b, seen=frozenset()):
        return any(c == b or (c not in seen and c in imports and reaches(c, b, seen | {a})) for c in imports[a])

    assert not [m for m in imports if reaches(m, m)]

    class Counter:  # the envelope round-trips any object with a state dict
        def __init__(self, n=0):
            self.n = n

        def state_dict(self):
            return {"n": self.n}

        def load_state_dict(self, state, where=""):
            self.n = state["n"]

    snapshot.save_in(Counter(3), tmp_path, number=3)
    snapshot.save_in(Counter(5), tmp_path, number=5)
    c = Counter()
    report = snapshot.restore_latest(c, tmp_path, added_steps=6, counts=lambda t: (t.n, 0))
    assert c.n == 5 and report.lost_steps == 1 and report.path.name == "replay-000000000005.msgpack"

# --- re-simulation in BatchEnv ------------------------------------------------------------------------
@pytest.mark.parametrize("space", ["tree", "panoramic"])
def test_records_re_simulate_exactly(default_world, space):
    """Rollouts stored as ids, through msgpack and a replay snapshot, rebuild the same episodes in a fresh
    env: same viewpoints at each decision, same rewards, same ends. A tampered record is caught."""
    root, _ = default_world
    data = DataDir(root)
    cfg = EnvConfig(action_space=space, max_steps=15)
    recs = record_rollouts(BatchEnv(data, "val_seen", 8, cfg), 40, np.random.default_rng(13), min_steps=4)
    assert 6 <= np.mean([r.steps for r in recs]) <= 15
    rp = RecurrentReplay(capacity_steps=10_000)
    for r in recs:
        rp.add(EpisodeRecord.from_msgpack(r.to_msgpack()))
    stored = list(RecurrentReplay.from_snapshot(rp.snapshot_bytes()).records())
    assert stored == recs
    env = BatchEnv(data, "val_seen", 8, cfg)
    for i in range(0, len(stored), 8):
        obs, valid = resimulate(env, stored[i:i + 8])
        assert valid.sum() == sum(r.steps for r in stored[i:i + 8])
        assert obs[0]["candidates"].shape[0] == 8
    bad = stored[3]
    bad.viewpoints[2] = (int(bad.viewpoints[2]) + 1) % 60
    with pytest.raises(ValueError, match=f"{bad.instr_id} step 2"):
        resimulate(env, [bad])
