"""Greedy evaluation of a policy on a split: every instruction once, the standard table and results."""

from __future__ import annotations

from vlndist import metrics

from .rollout import RolloutWorker


def evaluate_split(worker: RolloutWorker, limit: int = 0) -> tuple[dict, dict[str, list[str]]]:
    """(pooled summary, instr_id -> trajectory) of the worker's split, acting greedily. The worker's env
    should be made with ``full_metrics=True`` (the analyses need whole trajectories) and no shuffling.
    ``limit`` > 0: only the first ``limit`` instructions of the split's order (the same ones every time)."""
    wanted = list(dict.fromkeys(e.instr_id for e in worker.env.episodes))
    wanted = set(wanted[:limit] if limit else wanted)
    seen = {}
    worker.reset(seed=0)
    while len(seen) < len(wanted):
        for ep in worker.run(min_episodes=1, mode="greedy"):
            if ep.instr_id in wanted:
                seen.setdefault(ep.instr_id, ep)
    summary = metrics.pool([e.metrics for e in seen.values()])
    return summary, {i: e.trajectory for i, e in seen.items()}
