"""Ray mode: rollout workers, a replay server and evaluators as Ray actors (actors/remote.py), the learner in
this process (the driver), behind the training loop's interfaces (:mod:`learner.core`). The loop, the
phases, the checkpoints and the MLflow metric names are :func:`learner.loop.run_training`'s, as in local mode.

Each rollout worker keeps one ``collect`` call in flight (actors/pool.py); an update takes ``batch_episodes``
episodes from the fragments that came back and publishes the new weights with one ``ray.put``, which the
workers fetch by reference when they next start a fragment. Fragments more than ``max_policy_lag`` versions
behind are dropped; a worker that dies, raises or hangs past ``sample_timeout_s`` is restarted (past
``max_worker_failures`` failures the run stops); the replay server snapshots at every checkpoint and restores
its snapshot when Ray restarts it; an evaluator that dies or runs past ``eval_timeout_s`` is replaced and its
evaluation retried. Actors whose CPUs the config leaves unset are fitted to the cluster's free CPUs, and a run
whose actors cannot all be placed stops before it trains (:func:`fit_cpus`).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

from actors.pool import STALL_S, Collector, RolloutPool, WorkerFailures, actor_errors, describe_error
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


MIN_ACTOR_CPUS = 0.1  # the fewest CPUs a fitted rollout worker or evaluator gets
FIT_WAIT_S = 15.0  # how long a run whose actors do not fit waits for CPUs to free (actors of a run just ended)
STEP_S = 1.0  # seconds allowed per batched env step in the derived sample and evaluation timeouts
MIN_SAMPLE_TIMEOUT_S = 120.0
MIN_EVAL_TIMEOUT_S = 600.0
EVAL_TRIES = 3  # evaluator actors one evaluation is tried on before the run stops


class ClusterTooSmall(ValueError):
    """The config's actors do not fit the CPUs the cluster has free."""


class EvaluatorFailures(RuntimeError):
    """An evaluation failed on :data:`EVAL_TRIES` evaluator actors in a row."""


def evaluated_splits(config: TrainConfig) -> list[str]:
    """The splits a run evaluates, one evaluator actor each: the selection split and ``eval_splits``."""
    return list(dict.fromkeys([config.select_split, *config.eval_splits]))


def fit_cpus(config: TrainConfig, free: float, total: float | None = None) -> tuple[float, float]:
    """(CPUs per rollout worker, CPUs per evaluator) for a cluster with ``free`` CPUs free (``total`` in all).
    ``worker_cpus`` / ``evaluator_cpus`` that the config sets are kept; those it leaves unset (null) share what
    the others leave, equally, at most ``worker_threads`` each (what one actor's torch threads use), in
    hundredths of a CPU. The replay server takes no CPU. ClusterTooSmall when the actors need more than
    ``free`` or a fitted one would get under :data:`MIN_ACTOR_CPUS`; its message names both numbers."""
    w, e = config.workers, len(evaluated_splits(config))
    wc, ec = config.worker_cpus, config.evaluator_cpus
    cap = float(config.worker_threads)

    def share(cpus: float, n: int) -> float:
        return min(cap, math.floor(max(0.0, cpus) / n * 100 + 1e-6) / 100)

    if wc is None and ec is None:
        wc = ec = share(free, w + e)
    elif wc is None:
        wc = share(free - e * ec, w)
    elif ec is None:
        ec = share(free - w * wc, e)
    fitted = [k for k in ("worker_cpus", "evaluator_cpus") if getattr(config, k) is None]
    least = (w * (config.worker_cpus or MIN_ACTOR_CPUS) + e * (config.evaluator_cpus or MIN_ACTOR_CPUS))
    if least > free + 1e-6 or any(getattr(config, k) is None and v < MIN_ACTOR_CPUS - 1e-9
                                  for k, v in (("worker_cpus", wc), ("evaluator_cpus", ec))):
        have = f"{free:g} CPUs free" + (f" ({total:g} in all)" if total is not None and total != free else "")
        asked = (f"{w} rollout workers x worker_cpus={_cpus(config.worker_cpus)} + {e} evaluator"
                 f"{'s' if e > 1 else ''} x evaluator_cpus={_cpus(config.evaluator_cpus)}")
        raise ClusterTooSmall(
            f"the run's actors do not fit the Ray cluster: {asked} need {least:g} CPUs"
            + (f" (at least {MIN_ACTOR_CPUS:g} for each fitted actor)" if fitted else "")
            + f", but the cluster has {have}; lower workers"
            + (", worker_cpus or evaluator_cpus, leave them unset (null) to fit them to the cluster,"
               if len(fitted) < 2 else "") + " or add CPUs (ray start --num-cpus, more nodes)")
    return float(wc), float(ec)


def _fits(config: TrainConfig, cpus: float) -> bool:
    try:
        fit_cpus(config, cpus)
        return True
    except ClusterTooSmall:
        return False


def _cpus(value) -> str:
    return "fitted" if value is None else f"{value:g}"


def sample_timeout(config: TrainConfig, fragment_episodes: int) -> float:
    """Seconds one ``collect`` call may run: ``sample_timeout_s``, else :data:`STEP_S` per batched env step of a
    fragment (``ceil(fragment_episodes / envs)`` episodes per env, each up to ``env.max_steps`` steps), at least
    :data:`MIN_SAMPLE_TIMEOUT_S`."""
    if config.sample_timeout_s is not None:
        return float(config.sample_timeout_s)
    steps = math.ceil(fragment_episodes / config.envs) * config.env_config.max_steps
    return max(MIN_SAMPLE_TIMEOUT_S, steps * STEP_S)


def eval_timeout(config: TrainConfig, instructions: int, batch: int) -> float:
    """Seconds one evaluation of ``instructions`` instructions by an evaluator of ``batch`` envs may run:
    ``eval_timeout_s``, else :data:`STEP_S` per batched env step, at least :data:`MIN_EVAL_TIMEOUT_S`."""
    if config.eval_timeout_s is not None:
        return float(config.eval_timeout_s)
    steps = (math.ceil(instructions / max(1, batch)) + 1) * config.env_config.max_steps
    return max(MIN_EVAL_TIMEOUT_S, steps * STEP_S)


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

        ref = self.pool.actors[0].collect.remote(n, "teacher", 0.0, -2, -1, [])
        try:
            return ray.get(ref, timeout=STALL_S).records
        except ray.exceptions.GetTimeoutError:
            raise TimeoutError(f"no demonstrations ({n} teacher episodes) from rollout worker 0 in {STALL_S:.0f} s") \
                from None

    def restart(self, step: int) -> None:
        pass  # the actors' streams run on; a resumed Ray run continues from the checkpoint, not exactly

    def counters(self) -> dict:
        return {**{c: self.counts.get(c, 0) for c in COUNTERS}, "workers/restarts": self.pool.restarts,
                "rollout/steps_per_s": self.steps_per_s(), "rollout/episodes": self.episodes_done,
                "env/candidates_dropped": sum(self.pool.dropped_candidates)}


class RayEvaluators:
    """One evaluator actor per split, made on first use; weights go to it by one ``ray.put``. An evaluation
    that fails (the actor died, or raised) or runs past its timeout (``eval_timeout_s``) is logged, counted in
    ``evaluators/restarts`` and retried on a new actor, :data:`EVAL_TRIES` tries in all."""

    def __init__(self, setup: RunSetup, config: TrainConfig, data: tuple, cpus: float, say, counters: dict):
        self.spec, self.config, self.data, self.cpus = setup.worker_spec, config, data, cpus
        self.run, self.say, self.counters = setup.run, say, counters
        self.actors: dict = {}  # split -> (actor, seconds an evaluation of its split may take)
        self.made: dict = {}  # split -> evaluator actors made for it

    def _actor(self, split: str):
        import ray

        from actors.remote import evaluator_actor_name
        from vlndist.eval.actor import make_evaluator_actor

        if split not in self.actors:
            spec = self.spec.evaluator(split)
            n = self.made[split] = self.made.get(split, 0) + 1
            name = evaluator_actor_name(self.run, split) + (f".{n - 1}" if n > 1 else "")
            actor = make_evaluator_actor(spec, cpus=self.cpus, threads=self.config.worker_threads, data=self.data,
                                         name=name)
            self.actors[split] = (actor, None)
            try:
                instructions = ray.get(actor.ready.remote(), timeout=STALL_S)
            except ray.exceptions.GetTimeoutError:
                self._drop(split)
                raise TimeoutError(f"the evaluator of split {split!r} was not placed within {STALL_S:.0f} s: it needs "
                                   f"evaluator_cpus={self.cpus:g} CPUs free beside the rollout "
                                   "workers (config keys evaluator_cpus, workers, worker_cpus)") from None
            self.actors[split] = (actor, eval_timeout(self.config, instructions, spec.batch_size))
        return self.actors[split]

    def evaluate(self, split: str, version: int, weights: dict, limit: int = 0) -> tuple[dict, dict]:
        import ray

        boxed = [ray.put(weights)]
        for attempt in range(1, EVAL_TRIES + 1):
            try:
                actor, timeout = self._actor(split)
                return ray.get(actor.evaluate.remote(version, boxed, limit), timeout=timeout)
            except ray.exceptions.GetTimeoutError:
                why = f"no result within eval_timeout_s={timeout:g} s"
            except actor_errors() as e:
                why = describe_error(e)
            self._drop(split)
            self.counters["evaluators/restarts"] += 1
            again = (f"; replacing it and retrying the evaluation ({attempt + 1}/{EVAL_TRIES})"
                     if attempt < EVAL_TRIES else "")
            self.say(f"vlndist: evaluator of split {split!r} failed ({why}){again}")
        raise EvaluatorFailures(f"the evaluation of split {split!r} failed on {EVAL_TRIES} evaluator actors in a row; "
                                f"last: {why}")

    def _drop(self, split: str) -> None:
        import ray

        actor, _ = self.actors.pop(split, (None, None))
        try:
            ray.kill(actor, no_restart=True)
        except Exception:  # noqa: BLE001 - already gone
            pass

    def close(self) -> None:
        for split in list(self.actors):
            self._drop(split)


class RayTransport(Transport):
    def __init__(self, config: TrainConfig, setup: RunSetup, say):
        import ray

        from actors.remote import make_rollout_actor, rollout_actor_name

        self.config, self.run, self.say = config, setup.run, say
        self.data = (str(setup.data_dir), config.data_spec)
        self.worker_cpus, self.evaluator_cpus = self._fit(ray)
        self.counters_ = {c: 0 for c in COUNTERS}
        generation: dict = {}

        def make_worker(i: int, fresh: bool = False):
            generation[i] = generation.get(i, 0) + int(fresh)
            spec = setup.worker_spec.replace(seed=config.seed + 1000 * generation[i], worker_id=i)
            name = rollout_actor_name(self.run, i) + (f".{generation[i]}" if generation[i] else "")
            return make_rollout_actor(spec, cpus=self.worker_cpus, threads=config.worker_threads, data=self.data,
                                      name=name)

        per_worker = config.fragment_episodes or math.ceil(config.batch_episodes / config.workers)
        self.sample_timeout = sample_timeout(config, per_worker)
        self.pool = RolloutPool(make_worker, config.workers, config.max_worker_failures, say, self.sample_timeout)
        self.source = self.publisher = RaySource(self.pool, per_worker, config.max_policy_lag, self.counters_)
        self.evaluator = RayEvaluators(setup, config, self.data, self.evaluator_cpus, say, self.counters_)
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
        return (f"ray: {c.workers} rollout workers x {c.envs} envs, {self.worker_cpus:g} CPUs each, "
                f"evaluators {self.evaluator_cpus:g} CPUs each, {ray.cluster_resources().get('CPU', 0):g} CPUs in the "
                f"cluster, sample timeout {self.sample_timeout:g} s")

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

    def _fit(self, ray) -> tuple[float, float]:
        """The CPUs per rollout worker and per evaluator (:func:`fit_cpus`) for the CPUs the cluster has free.
        When they do not fit those but would fit the whole cluster, waits up to :data:`FIT_WAIT_S` for CPUs to
        free (the actors of a run that just ended); ClusterTooSmall after that, or at once."""
        c = self.config
        deadline = time.time() + FIT_WAIT_S
        while True:
            free = ray.available_resources().get("CPU", 0.0)
            total = ray.cluster_resources().get("CPU", 0.0)
            try:
                wc, ec = fit_cpus(c, free, total)
                break
            except ClusterTooSmall:
                if time.time() >= deadline or not _fits(c, total):
                    raise
                time.sleep(0.5)
        e = len(evaluated_splits(c))
        how = ("as the config sets" if c.worker_cpus is not None and c.evaluator_cpus is not None else
               f"fitted to the cluster's {free:g} free CPUs")
        self.say(f"vlndist: CPUs per actor ({how}): {c.workers} rollout workers x {wc:g} + {e} evaluator"
                 f"{'s' if e > 1 else ''} x {ec:g} = {c.workers * wc + e * ec:g} of {total:g}; replay server 0")
        return wc, ec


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


__all__ = ["train_distributed", "connect", "in_ray_job", "RayTransport", "WorkerFailures", "ClusterTooSmall",
           "EvaluatorFailures", "fit_cpus", "sample_timeout", "eval_timeout"]
