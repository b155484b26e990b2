"""Bytes per stored decision and the memory of a one-million-step replay (vlndist.replay).

    python -m benchmarks.replay_size [--steps 1000000] [--data DIR] [--split train] [--space tree]
    python -m benchmarks.replay_size --quick      (20,000 steps of 200 episodes on the tiny synthetic world)

Episodes: rollouts of a stand-in behaviour policy (the teacher's action with probability 0.8, else a random
move; no STOP before decision 6 while a move is valid; ``max_steps`` 15: T mostly 6-15, mean ~10) in
BatchEnv on the default synthetic world (cached under ``VLNDIST_CACHE``) unless ``--data`` names an R2R-layout
directory, recorded as :class:`EpisodeRecord` ids. The replay is filled with them cycled (each copy gets a
fresh priority and policy version) to ``--steps`` decisions.

Printed (markdown):
- bytes per stored step = len(snapshot_bytes()) / stored steps, everything included (config, counters,
  RNG state, ids, instruction ids, priorities; target <= 64), uniform and prioritized, and the per-record
  msgpack message (the actor -> replay form) for comparison;
- the memory of the filled replay, measured two ways: the RSS growth of this process while filling, and
  the bytes tracemalloc sees allocated by a second fill (numpy reports its buffers to tracemalloc), beside
  the replay's own count of its arrays (``RecurrentReplay.nbytes``);
- what a stored recurrent state (R2D2) would cost, and why behaviour log-probabilities stay float32: the
  error float16 would put into the importance ratios exp(logp_new - logp_behaviour).
"""

from __future__ import annotations

import gc
import os
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

from vlndist.data import DataDir
from vlndist.env.batch import BatchEnv
from vlndist.env.config import EnvConfig
from vlndist.replay import EpisodeRecord, RecurrentReplay, record_rollouts

if __package__:
    from . import harness
else:  # python benchmarks/replay_size.py: this folder, not the repository root, is on sys.path
    import harness


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def fill(replay: RecurrentReplay, source: list[EpisodeRecord], steps: int, seed: int = 0) -> float:
    """Add copies of ``source`` until the next would evict; returns seconds per add."""
    rng = np.random.default_rng(seed)
    prios = rng.random(len(source) * 4)
    t0, k = time.perf_counter(), 0
    while True:
        r = source[k % len(source)]
        if replay.size.steps + r.steps > steps:
            break
        r.priority, r.policy_version = float(prios[k % len(prios)]), k // 1000
        replay.add(r)
        k += 1
    return (time.perf_counter() - t0) / max(k, 1)


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--data", type=Path, default=None, help="R2R-layout data dir (default: a synthetic world)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--space", default="tree", choices=["tree", "panoramic"])
    ap.add_argument("--episodes", type=int, default=3000, help="distinct rollouts recorded")
    ap.add_argument("--teacher-prob", type=float, default=0.8)
    args = harness.parse(ap, argv, quick={"steps": 20_000, "episodes": 200})
    if args.data is None:
        args.data = harness.world(quick=args.quick)
    env = BatchEnv(DataDir(args.data), args.split, 64, EnvConfig(action_space=args.space, max_steps=15))
    source = record_rollouts(env, args.episodes, np.random.default_rng(0), teacher_prob=args.teacher_prob,
                             min_steps=6)
    T = np.array([r.steps for r in source])
    del env
    gc.collect()

    rows = [("episodes recorded", f"{len(source)} ({args.space} space, split {args.split}), T mean {T.mean():.2f}, "
                                  f"5-95 % {np.percentile(T, 5):.0f}-{np.percentile(T, 95):.0f}, "
                                  f"min {T.min()}, max {T.max()}")]

    # memory: RSS growth of the first fill, tracemalloc of a second one
    base = rss_bytes()
    replay = RecurrentReplay(capacity_steps=args.steps, prioritized=True)
    per_add = fill(replay, source, args.steps)
    gc.collect()
    rss = rss_bytes() - base
    n_steps, n_eps = replay.size.steps, replay.size.episodes
    own = replay.nbytes()
    t0 = time.perf_counter()
    snap = replay.snapshot_bytes()
    t_snap = time.perf_counter() - t0
    t0 = time.perf_counter()
    RecurrentReplay.from_snapshot(snap)
    t_restore = time.perf_counter() - t0
    del replay
    gc.collect()
    tracemalloc.start()
    replay = RecurrentReplay(capacity_steps=args.steps, prioritized=True)
    fill(replay, source, args.steps)
    traced, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del replay
    gc.collect()

    uni = RecurrentReplay(capacity_steps=args.steps)
    fill(uni, source, args.steps)
    snap_uni = len(uni.snapshot_bytes()) / uni.size.steps
    del uni
    msg = np.mean([len(r.to_msgpack()) for r in source[:500]]) / T[:500].mean()

    # R2D2's stored state: an LSTM's h and c of 256 each, every 8 decisions, on a 20k-step replay
    cap = min(20_000, args.steps)
    small = RecurrentReplay(capacity_steps=cap)
    srng = np.random.default_rng(1)
    for r in source:
        if small.size.steps + r.steps > cap:
            break
        k = -(-r.steps // 8)
        small.add(EpisodeRecord(**{**{f: getattr(r, f) for f in r.__dataclass_fields__},
                                   "recurrent_state": srng.normal(size=(k, 512)).astype(np.float16),
                                   "state_stride": 8}))
    with_state = len(small.snapshot_bytes()) / small.size.steps

    # float16 behaviour log-probabilities: the error in exp(logp) ratios, per step and per episode
    lp = np.concatenate([r.behaviour_logp for r in source]).astype(np.float64)
    step_err = np.abs(np.expm1(lp.astype(np.float16).astype(np.float64) - lp))
    ep_err = [abs(np.expm1(float((r.behaviour_logp.astype(np.float16).astype(np.float64)
                                  - r.behaviour_logp.astype(np.float64)).sum()))) for r in source]

    mb = 1 / 2**20
    rows += [
        ("stored steps / episodes", f"{n_steps:,} / {n_eps:,}"),
        ("**snapshot bytes / step, uniform**", f"**{snap_uni:.2f}**"),
        ("**snapshot bytes / step, prioritized**", f"**{len(snap) / n_steps:.2f}** ({len(snap) * mb:.1f} MiB)"),
        ("per-record msgpack (actor -> replay) bytes / step", f"{msg:.1f}"),
        ("snapshot bytes / step with R2D2 stored state (H=512 fp16, every 8 steps)", f"{with_state:.1f}"),
        (f"**memory, RSS growth while filling {n_steps:,} steps**",
         f"**{rss * mb:.1f} MiB = {rss / n_steps:.1f} B/step**"),
        ("memory, tracemalloc (current / peak) of the same fill", f"{traced * mb:.1f} / {peak * mb:.1f} MiB "
                                                                   f"= {traced / n_steps:.1f} B/step"),
        ("memory, the replay's arrays (RecurrentReplay.nbytes)", f"{own * mb:.1f} MiB = {own / n_steps:.1f} B/step"),
        ("add (prioritized), per episode", f"{per_add * 1e6:.1f} us"),
        ("snapshot_bytes / from_snapshot", f"{t_snap:.2f} s / {t_restore:.2f} s"),
        ("float16 logp: ratio error per step (median / max)", f"{np.median(step_err):.2e} / {step_err.max():.2e}"),
        ("float16 logp: ratio error over an episode (median / max)", f"{np.median(ep_err):.2e} / {max(ep_err):.2e}"),
    ]
    w = max(len(a) for a, _ in rows)
    print(f"| {'quantity':<{w}} | value |\n|{'-' * (w + 2)}|-------|")
    for a, b in rows:
        print(f"| {a:<{w}} | {b} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
