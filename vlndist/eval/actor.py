"""The evaluator actor: greedy evaluation of one split (:func:`vlndist.eval.runner.evaluate_split`) in a Ray
actor, with weights published by the learner. Ray mode's training makes one per evaluated split."""

from __future__ import annotations

import ray

from actors.remote import build_worker
from actors.rollout import WorkerSpec

from .runner import evaluate_split


class EvaluatorActor:
    """Greedy evaluation of one split (:func:`evaluate_split`) with published weights."""

    def __init__(self, spec: WorkerSpec, threads: int = 1, data: tuple | None = None):
        self.worker = build_worker(spec, threads, data)

    def ready(self) -> bool:
        """Answers once the actor is placed and built (the driver bounds how long it waits for that)."""
        return True

    def evaluate(self, version: int, weights: list, limit: int = 0) -> tuple[dict, dict]:
        """(summary, instr_id -> trajectory) of the first ``limit`` instructions (0: all); ``weights`` is
        ``[ObjectRef]`` of a state dict."""
        self.worker.set_weights(ray.get(weights[0]), version)
        return evaluate_split(self.worker, limit)


def make_evaluator_actor(spec: WorkerSpec, *, cpus: float, threads: int, data: tuple | None = None,
                         name: str | None = None):
    cls = ray.remote(EvaluatorActor)
    # an evaluation is idempotent: Ray re-runs it on a restarted actor
    return cls.options(num_cpus=cpus, max_restarts=-1, max_task_retries=2, name=name).remote(spec, threads, data)
