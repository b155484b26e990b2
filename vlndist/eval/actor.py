"""The evaluator actor: greedy evaluation of one split (:func:`vlndist.eval.runner.evaluate_split`) in a Ray
actor, with weights published by the learner. Ray mode's training makes one per evaluated split, and replaces
it (retrying the evaluation) when it dies or runs past its evaluation timeout."""

from __future__ import annotations

import ray

from actors.remote import build_worker
from actors.rollout import WorkerSpec

from .runner import evaluate_split


class EvaluatorActor:
    """Greedy evaluation of one split (:func:`evaluate_split`) with published weights."""

    def __init__(self, spec: WorkerSpec, threads: int = 1, data: tuple | None = None):
        self.worker = build_worker(spec, threads, data)

    def ready(self) -> int:
        """Answers once the actor is placed and built (the driver bounds how long it waits for that): the
        number of instructions of its split (what an evaluation's timeout is derived from)."""
        return len({e.instr_id for e in self.worker.env.episodes})

    def evaluate(self, version: int, weights: list, limit: int = 0) -> tuple[dict, dict]:
        """(summary, instr_id -> trajectory) of the first ``limit`` instructions (0: all); ``weights`` is
        ``[ObjectRef]`` of a state dict."""
        self.worker.set_weights(ray.get(weights[0]), version)
        return evaluate_split(self.worker, limit)


def make_evaluator_actor(spec: WorkerSpec, *, cpus: float, threads: int, data: tuple | None = None,
                         name: str | None = None):
    cls = ray.remote(EvaluatorActor)
    # no restarts by Ray: the driver sees a death at once, replaces the actor and retries the evaluation (it is
    # idempotent), counting it (learner/distributed.py RayEvaluators)
    return cls.options(num_cpus=cpus, max_restarts=0, max_task_retries=0, name=name).remote(spec, threads, data)
