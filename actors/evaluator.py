"""Greedy evaluation of a policy on a split: every instruction once, the standard table and results."""

from __future__ import annotations

from vlndist import metrics

from .rollout import RolloutWorker


def evaluate_split(worker: RolloutWorker) -> tuple[dict, dict[str, list[str]]]:
    """(pooled summary, instr_id -> trajectory) of the worker's split, acting greedily. The worker's env
    should be made with ``full_metrics=True`` (the analyses need whole trajectories) and no shuffling."""
    n = len({e.instr_id for e in worker.env.episodes})
    seen = {}
    worker.reset(seed=0)
    while len(seen) < n:
        for ep in worker.run(min_episodes=1, mode="greedy"):
            seen.setdefault(ep.instr_id, ep)
    summary = metrics.pool([e.metrics for e in seen.values()])
    return summary, {i: e.trajectory for i, e in seen.items()}
