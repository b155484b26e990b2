"""The greedy runner: a policy acting greedily on every instruction of a split once, pooled into the table.

Training's selection and final tables, the evaluator actor and ``vlndist eval`` all score through
:func:`evaluate_split`, so every number a run reports comes from the same code.
"""

from __future__ import annotations

from .. import metrics


def evaluate_split(worker, limit: int = 0) -> tuple[dict, dict[str, list[str]]]:
    """(pooled summary, instr_id -> trajectory) of the worker's split, acting greedily. ``worker`` is a
    rollout worker (``actors.rollout.RolloutWorker``: ``env.episodes``, ``reset(seed)``, ``run(n, mode)``)
    whose env was made with ``full_metrics=True`` (the analyses need whole trajectories) and no shuffling
    (``WorkerSpec.evaluator``). ``limit`` > 0: only the first ``limit`` instructions of the split's order
    (the same ones every time)."""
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
