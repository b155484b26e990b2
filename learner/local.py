"""Local single-process mode: the rollout worker, the replay and the evaluators as plain objects in this
process, behind the training loop's interfaces (:mod:`learner.core`). ``train(config, out)`` runs
:func:`learner.loop.run_training` with them."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from actors.rollout import RolloutWorker
from vlndist.eval.runner import evaluate_split
from vlndist.replay import RecurrentReplay

from .config import TrainConfig
from .core import COUNTERS, Transport
from .loop import run_training
from .setup import RunSetup, prepare_run


class LocalSource:
    """The run's one RolloutWorker as the loop's episode source and weight publisher."""

    def __init__(self, worker: RolloutWorker, seed: int):
        self.worker, self.seed = worker, seed
        self.mode, self.beta = "teacher", 1.0
        self.rollout_s = self.rollout_steps = 0.0
        self.episodes_done = 0  # episodes the worker finished (a resumed run starts from its checkpoint's)

    def start(self, mode: str, beta: float, tag: int) -> None:
        self.mode, self.beta = mode, beta

    def take(self, n: int, version: int) -> list:
        t = time.time()
        episodes = self.run(n, self.mode, self.beta)[:n]
        self.rollout_s += time.time() - t
        self.rollout_steps += sum(e.record.steps for e in episodes)
        return episodes

    def demonstrations(self, n: int) -> list:
        return [e.record for e in self.run(n, "teacher", 1.0)]

    def run(self, n: int, mode: str, beta: float) -> list:
        episodes = self.worker.run(n, mode, beta=beta)
        self.episodes_done += len(episodes)
        return episodes

    def publish(self, version: int, weights: dict) -> None:
        self.worker.set_weights(weights, version)

    def restart(self, step: int) -> None:
        """The rollout stream restarts from a seed of (seed, step), in the uninterrupted run and in a resumed
        one alike: what follows a checkpoint depends only on what the checkpoint holds, which is what makes
        ``--resume`` exact. Episodes in flight at the boundary are dropped (in both runs)."""
        w = self.worker
        seed = int(np.random.SeedSequence([self.seed, step]).generate_state(1)[0])
        w.rng = np.random.default_rng([self.seed, step, 1])
        w.torch_rng.manual_seed(seed)
        torch.manual_seed(seed)
        w.reset(seed=seed % (2 ** 31))

    def counters(self) -> dict:
        steps_per_s = self.rollout_steps / max(1e-9, self.rollout_s)
        self.rollout_s = self.rollout_steps = 0.0
        return {**{c: 0 for c in COUNTERS}, "rollout/steps_per_s": steps_per_s,
                "rollout/episodes": self.episodes_done,
                "env/candidates_dropped": self.worker.env.dropped_candidates}


class LocalEvaluators:
    """One greedy RolloutWorker per split, made on first use."""

    def __init__(self, setup: RunSetup):
        self.spec, self.workers = setup.worker_spec, {}

    def evaluate(self, split: str, version: int, weights: dict, limit: int = 0) -> tuple[dict, dict]:
        if split not in self.workers:
            with torch.random.fork_rng(devices=[]):  # its initial weights are overwritten: training's draws stay
                self.workers[split] = RolloutWorker(self.spec.evaluator(split))
        self.workers[split].set_weights(weights, version)
        return evaluate_split(self.workers[split], limit)


class LocalTransport(Transport):
    def __init__(self, config: TrainConfig, setup: RunSetup):
        self.source = self.publisher = LocalSource(RolloutWorker(setup.worker_spec), config.seed)
        self.evaluator = LocalEvaluators(setup)

    def replay(self, options: dict, snapshot=None):
        return snapshot if snapshot is not None else RecurrentReplay(**options)

    def describe(self) -> str:
        return "(one process)"


def train(config: TrainConfig, out: Path | None = None, tracking_uri: str | None = None, quiet: bool = False,
          resume: bool = False) -> dict:
    """Train as the config says in this process; returns {split: summary} of the final evaluation. With
    ``resume``, continue the run in ``out`` from its newest good checkpoint. A config that sets Ray-mode
    keys (``workers``, ``worker_cpus``, ...) is refused before anything is written: this mode has one worker
    in this process, so they would be silently ignored."""
    ray_only = config.ray_options_set()
    if ray_only:
        raise ValueError(f"config {', '.join(ray_only)}: Ray-mode options, which local mode (one rollout worker in "
                         "this process) cannot honour; train on Ray with --address (auto, ray://HOST:PORT, or "
                         "local for a Ray on this machine), or leave them at their defaults")
    setup = prepare_run(config, out)
    return run_training(config, setup, LocalTransport(config, setup), tracking_uri, resume=resume, quiet=quiet)
