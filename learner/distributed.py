"""Ray mode: rollout workers, a replay server and evaluators as Ray actors (actors/remote.py), the learner in
this process (the driver), behind the training loop's interfaces (:mod:`learner.core`). The loop, the
phases, the checkpoints and the MLflow metric names are :func:`learner.loop.run_training`'s, as in local mode.

Each rollout worker keeps one ``collect`` call in flight (actors/pool.py); an update takes ``batch_episodes``
episodes from the fragments that came back and publishes the new weights with one ``ray.put``, which the
workers fetch by reference when they next start a fragment. Fragments more than ``max_policy_lag`` versions
behind are dropped; a worker that dies is restarted (past ``max_worker_failures`` failures the run stops);
the replay server snapshots at every checkpoint and restores its snapshot when Ray restarts it.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from actors.pool import STALL_S, Collector, RolloutPool, WorkerFailures
from actors.rollout import Episode
from actors.replay_client import RemoteReplay

from .config import TrainConfig
from .core import COUNTERS, Transport
from .loop import run_training
from .setup import RunSetup, prepare_run


def connect(address: str | None) -> bool:
    """Connect to Ray (already connected: nothing to do); True when this call started the connection. In a
    Ray job the job's cluster is used (``RAY_ADDRESS``); ``ray://`` addresses ship this checkout as the
    working directory."""
    import ray

    if ray.is_initialized():
        return False
    passed = {k: v for k, v in os.environ.items() if k.startswith("VLNDIST_") or k == "MLFLOW_TRACKING_URI"}
    runtime_env = {"env_vars": passed} if passed else {}
    if address and address.startswith("ray://"):
        root = Path(__file__).resolve().parents[1]
        runtime_env.update(working_dir=str(root), excludes=[".venv", "runs", "data", ".git", "mlruns"])
    if in_ray_job():
        ray.init(address=address or None, log_to_driver=True)  # the job's runtime env applies
    else:
        ray.init(address=address or None, runtime_env=runtime_env or None, log_to_driver=True)
    return True


def in_ray_job() -> bool:
    """Whether this process is the driver of a submitted Ray job (``ray job submit``)."""
    return bool(os.environ.get("RAY_JOB_ID") or os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR"))


class RaySource(Collector):
    """The rollout actors' fragments (a :class:`Collector` over a :class:`RolloutPool`) as the loop's episode
    source and weight publisher."""

    def take(self, n: int, version: int) -> list:
        return [Episode(record, m) for _, record, m in self.gather(n, version)]

    def demonstrations(self, n: int) -> list:
        import ray

        return ray.get(self.pool.actors[0].collect.remote(n, "teacher", 0.0, -2, -1, [])).records

    def restart(self, step: int) -> None:
        pass  # the actors' streams run on; a resumed Ray run continues from the checkpoint, not exactly

    def counters(self) -> dict:
        return {**{c: self.counts.get(c, 0) for c in COUNTERS}, "workers/restarts": self.pool.restarts,
                "rollout/steps_per_s": self.steps_per_s(), "rollout/episodes": self.episodes_done,
                "env/candidates_dropped": sum(self.pool.dropped_candidates)}


class RayEvaluators:
    """One evaluator actor per split, made on first use; weights go to it by one ``ray.put``."""

    def __init__(self, setup: RunSetup, config: TrainConfig, data: tuple):
        self.spec, self.config, self.data, self.actors = setup.worker_spec, config, data, {}

    def evaluate(self, split: str, version: int, weights: dict, limit: int = 0) -> tuple[dict, dict]:
        import ray

        from vlndist.eval.actor import make_evaluator_actor

        if split not in self.actors:
            actor = make_evaluator_actor(self.spec.evaluator(split), cpus=self.config.evaluator_cpus,
                                         threads=self.config.worker_threads, data=self.data)
            try:
                ray.get(actor.ready.remote(), timeout=STALL_S)
            except ray.exceptions.GetTimeoutError:
                ray.kill(actor)
                raise TimeoutError(f"the evaluator of split {split!r} was not placed within {STALL_S:.0f} s: it needs "
                                   f"evaluator_cpus={self.config.evaluator_cpus:g} CPUs free beside the rollout "
                                   "workers (config keys evaluator_cpus, workers, worker_cpus)") from None
            self.actors[split] = actor
        return ray.get(self.actors[split].evaluate.remote(version, [ray.put(weights)], limit))

    def close(self) -> None:
        import ray

        for actor in self.actors.values():
            ray.kill(actor)


class RayTransport(Transport):
    def __init__(self, config: TrainConfig, setup: RunSetup, say):
        import ray

        from actors.remote import make_rollout_actor, rollout_actor_name

        self.config, self.run, self.say = config, setup.run, say
        self.data = (str(setup.data_dir), config.data_spec)
        self._check_resources(ray)
        self.counters_ = {c: 0 for c in COUNTERS}
        generation: dict = {}

        def make_worker(i: int, fresh: bool = False):
            generation[i] = generation.get(i, 0) + int(fresh)
            spec = setup.worker_spec.replace(seed=config.seed + 1000 * generation[i], worker_id=i)
            name = rollout_actor_name(self.run, i) + (f".{generation[i]}" if generation[i] else "")
            return make_rollout_actor(spec, cpus=config.worker_cpus, threads=config.worker_threads, data=self.data,
                                      name=name)

        self.pool = RolloutPool(make_worker, config.workers, config.max_worker_failures, say)
        per_worker = config.fragment_episodes or math.ceil(config.batch_episodes / config.workers)
        self.source = self.publisher = RaySource(self.pool, per_worker, config.max_policy_lag, self.counters_)
        self.evaluator = RayEvaluators(setup, config, self.data)
        self.remote_replay: RemoteReplay | None = None

    def replay(self, options: dict, snapshot=None):
        from actors.remote import make_replay_server, replay_actor_name

        run = self.run
        self.remote_replay = RemoteReplay(
            lambda: make_replay_server(options, str(run / "replay"), name=replay_actor_name(run)),
            self.config.max_worker_failures, self.say, self.counters_)
        if snapshot is not None:
            self.remote_replay.restore(snapshot.snapshot_bytes())
        return self.remote_replay

    def describe(self) -> str:
        import ray

        c = self.config
        return (f"ray: {c.workers} rollout workers x {c.envs} envs, "
                f"{ray.cluster_resources().get('CPU', 0):g} CPUs in the cluster")

    def before_checkpoint(self, step: int, replay) -> None:
        if self.remote_replay is not None:
            self.remote_replay.snapshot()  # what a restarted server comes back to

    def end_rollouts(self) -> None:
        self.pool.settle()  # a worker that died after its last fragment is counted too
        self.pool.shutdown()  # the final evaluation needs the CPUs more than the rollouts do

    def summary(self) -> str:
        return (f", {self.config.workers} rollout workers, {self.pool.restarts} restarts, "
                f"{self.counters_['lag/dropped_fragments']} fragments dropped for policy lag")

    def close(self) -> None:
        self.pool.shutdown()
        if self.remote_replay is not None:
            self.remote_replay.shutdown()
        self.evaluator.close()

    def _check_resources(self, ray) -> None:
        c = self.config
        need = c.workers * c.worker_cpus + c.evaluator_cpus
        have = ray.cluster_resources().get("CPU", 0.0)
        if need > have:
            self.say(f"vlndist: warning: {c.workers} rollout workers x worker_cpus={c.worker_cpus:g} + evaluator_cpus="
                     f"{c.evaluator_cpus:g} need {need:g} CPUs but the cluster has {have:g}: actors will wait for "
                     "CPUs (an autoscaling cluster adds nodes; otherwise lower workers or worker_cpus)")


def train_distributed(config: TrainConfig, out: Path | None = None, tracking_uri: str | None = None,
                      address: str | None = None, resume: bool = False, quiet: bool = False) -> dict:
    """Train as the config says on Ray (``address``: None starts or reuses a local Ray, ``auto`` the
    running cluster, ``ray://HOST:PORT`` a remote one); returns {split: summary} of the final evaluation,
    as :func:`learner.local.train` does. ``resume`` continues the run in ``out`` from its newest checkpoint."""
    import ray

    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    started = connect(address)
    try:
        setup = prepare_run(config, out)  # builds the feature cache before the actors start
        return run_training(config, setup, RayTransport(config, setup, say), tracking_uri, resume=resume, quiet=quiet)
    finally:
        if started:
            ray.shutdown()


__all__ = ["train_distributed", "connect", "in_ray_job", "RayTransport", "WorkerFailures"]
