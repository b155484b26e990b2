"""Distributed training on Ray: the learner in the driver, rollout workers, a replay server and evaluators
as actors (actors/remote.py), the same phases, algorithms, checkpoints and MLflow metric names as
:func:`learner.local.train`.

The loop keeps one ``collect`` call in flight per rollout worker. Each update takes ``batch_episodes``
episodes from the fragments that came back, then publishes the new weights with one ``ray.put``; the
workers fetch them by reference when they next start a fragment. What the metrics add to local mode:

- ``lag/dropped_fragments`` (``lag/dropped_episodes``): fragments (episodes) acted by a policy more than
  ``max_policy_lag`` versions behind the learner, dropped (behaviour cloning data, acted by the teacher,
  has no policy lag); ``lag/mean``: mean lag of the episodes trained on;
  ``rollout/dropped_phase_fragments``: fragments still in flight when a phase ended.
- ``workers/restarts``: rollout workers that died (killed, out of memory, an exception in ``collect``) and
  were restarted; the run stops with an error naming ``max_worker_failures`` past that many failures.
- ``replay/restarts``, ``replay/lost_steps``, ``replay/lost_episodes``: replay server restarts and what
  they lost since its last snapshot.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np

from vlndist import metrics
from vlndist.data.paths import atomic_write_bytes

from .config import TrainConfig
from .local import (MODE, REPLAYED, Tracker, _eval_metrics, default_run_dir, load_checkpoint, prepare_run,
                    record_evaluation, save_checkpoint)

STALL_S = float(os.environ.get("VLNDIST_STALL_S", "600"))  # no fragment for this long: the run stops


class WorkerFailures(RuntimeError):
    """More rollout worker / replay server failures than ``max_worker_failures`` allows."""


def _actor_errors():
    import ray.exceptions as rx

    return tuple(e for e in (rx.RayActorError, rx.RayTaskError, rx.ObjectLostError,
                             getattr(rx, "OutOfMemoryError", None), getattr(rx, "ActorUnavailableError", None))
                 if e is not None)


def _describe(error: BaseException) -> str:
    """One line naming what went wrong: the original exception of a task error, else Ray's first line."""
    cause = getattr(error, "cause", None)
    if isinstance(cause, BaseException) and not isinstance(cause, type(error)):
        return f"{type(cause).__name__} in the actor: {str(cause)[:300]}"
    text = str(error).strip()
    return f"{type(error).__name__}: {text.splitlines()[0][:300] if text else ''}"


class RolloutPool:
    """The rollout worker actors with one ``collect`` call in flight each. A failed call (the actor died
    or raised) is logged and counted, and the worker gets a new request: a process that died is restarted by
    Ray (``max_restarts=-1``), or, when Ray cannot, replaced by a new actor; a worker whose call raised is
    replaced by a new actor at once."""

    def __init__(self, make, n: int, max_failures: int, say):
        self.make, self.say, self.max_failures = make, say, max_failures
        self.actors = [make(i) for i in range(n)]
        self.inflight: dict = {}  # ObjectRef -> worker index
        self.incarnation: list = [None] * n
        self.consecutive = [0] * n  # deaths in a row with no fragment between
        self.restarting = [False] * n  # a failure was counted and the worker has not delivered since
        self.restarts = 0
        self.failures = 0
        self.dropped_candidates = [0] * n

    def submit(self, i: int, request: tuple) -> None:
        self.inflight[self.actors[i].collect.remote(*request)] = i

    def next(self, timeout: float):
        """(worker index, Fragment or None when the call failed); raises on a stall or too many failures."""
        import ray

        ready, _ = ray.wait(list(self.inflight), num_returns=1, timeout=timeout)
        if not ready:
            raise TimeoutError(f"no fragment from any of {len(self.actors)} rollout workers in {timeout:.0f} s: "
                               "does the cluster have workers x worker_cpus CPUs free (config keys workers, "
                               "worker_cpus, evaluator_cpus)?")
        i = self.inflight.pop(ready[0])
        try:
            frag = ray.get(ready[0])
        except _actor_errors() as e:
            self._failed(i, e)
            return i, None
        self.consecutive[i] = 0
        if self.incarnation[i] not in (None, frag.incarnation) and not self.restarting[i]:
            self._count(i, "restarted with no call failing (new incarnation)")
        self.restarting[i] = False
        self.incarnation[i] = frag.incarnation
        self.dropped_candidates[i] = frag.dropped_candidates
        return i, frag

    def settle(self, timeout: float = 2.0) -> None:
        """At the end of a run: count the workers whose call still in flight has failed, deaths that the
        training loop, which asks for no more fragments, would otherwise never see. Waits at most ``timeout``
        seconds for the calls of live workers, which are left alone."""
        import ray

        if not self.inflight:
            return
        ready, _ = ray.wait(list(self.inflight), num_returns=len(self.inflight), timeout=timeout)
        for ref in ready:
            i = self.inflight.pop(ref)
            try:
                ray.get(ref)
            except _actor_errors() as e:
                if not self.restarting[i]:  # the run is over: counted, but no longer a reason to stop it
                    self._count(i, f"at the end of the run: {_describe(e)}", enforce=False)
                    self.restarting[i] = True

    def _count(self, i: int, why: str, enforce: bool = True) -> None:
        """Count worker ``i``'s failure; with ``enforce``, raise once there are more than max_worker_failures."""
        self.failures += 1
        self.restarts += 1
        self.say(f"vlndist: rollout worker {i} failed ({why}); restarting it "
                 f"({self.failures}/{self.max_failures} failures allowed by max_worker_failures)")
        if enforce and self.failures > self.max_failures:
            raise WorkerFailures(f"rollout workers failed {self.failures} times, more than max_worker_failures="
                                 f"{self.max_failures}; last: worker {i}: {why}")

    def _failed(self, i: int, error: BaseException) -> None:
        import ray
        import ray.exceptions as rx

        if isinstance(error, rx.ActorUnavailableError) and self.restarting[i]:
            time.sleep(0.2)  # the restart already counted is still in progress: ask again shortly
            return
        self._count(i, _describe(error))
        self.restarting[i] = True
        if not isinstance(error, rx.RayActorError):
            # an exception inside collect: its env and policy state are suspect, so the worker is replaced by
            # a new actor (a new handle, so no later call can reach the old process while a kill is in
            # flight, which an in-place ``ray.kill(no_restart=False)`` allows)
            self._replace(i)
            return
        if isinstance(error, rx.ActorDiedError):
            self.consecutive[i] += 1
        if self.consecutive[i] >= 2:
            # its process died twice in a row with no fragment between: Ray is not bringing it back (killed
            # with no_restart, restarts exhausted, its node gone), so the pool makes a new actor
            self._replace(i)

    def _replace(self, i: int) -> None:
        import ray

        try:
            ray.kill(self.actors[i], no_restart=True)
        except Exception:  # noqa: BLE001 - already gone
            pass
        self.actors[i] = self.make(i, fresh=True)
        self.consecutive[i] = 0
        self.say(f"vlndist: rollout worker {i} replaced by a new actor")

    def shutdown(self) -> None:
        import ray

        for a in self.actors:
            try:
                ray.kill(a)
            except Exception:  # noqa: BLE001
                pass


class RemoteReplay:
    """The driver's side of the replay server: counts what it added, notices restarts (a failed call, or a
    new incarnation in a reply), asks the restarted server what it lost, and repeats the call."""

    RESTART_WAIT_S = 120.0

    def __init__(self, make, max_failures: int, say, counters: dict):
        self.make, self.say, self.max_failures = make, say, max_failures
        self.actor = make()
        self.added_steps = self.added_episodes = 0
        self.incarnation = None
        self.counters = counters  # replay/restarts, replay/lost_steps, replay/lost_episodes

    def _get(self, method: str, *args):
        """``actor.method(*args)``, waiting while the actor restarts (Ray refuses calls meanwhile)."""
        import ray
        import ray.exceptions as rx

        deadline = time.time() + self.RESTART_WAIT_S
        while True:
            try:
                return ray.get(getattr(self.actor, method).remote(*args))
            except rx.ActorUnavailableError:
                if time.time() > deadline:
                    raise
                time.sleep(0.2)

    def _call(self, method: str, *args):
        """A call that notices a restart; the reply of a status-returning method updates the incarnation."""
        try:
            out = self._get(method, *args)
        except _actor_errors() as e:
            self._restarted(f"{type(e).__name__} in {method}")
            out = self._get(method, *args)
        inc = out.get("incarnation") if isinstance(out, dict) else None
        if inc and self.incarnation and inc != self.incarnation:
            self._restarted("new incarnation")
        if inc:
            self.incarnation = inc
        return out

    def _restarted(self, why: str) -> None:
        self.counters["replay/restarts"] += 1
        rec = self._get("recovery", self.added_steps, self.added_episodes)
        self.incarnation = rec["incarnation"]
        self.counters["replay/lost_steps"] += rec["lost_steps"]
        self.counters["replay/lost_episodes"] += rec["lost_episodes"]
        self.say(f"vlndist: replay server restarted ({why}): restored {rec['restored_from'] or 'nothing'} "
                 f"({rec['restored_steps']} steps), lost {rec['lost_steps']} steps / {rec['lost_episodes']} episodes")
        if self.counters["replay/restarts"] > self.max_failures:
            raise WorkerFailures(f"the replay server failed {self.counters['replay/restarts']} times, more than "
                                 f"max_worker_failures={self.max_failures}; last: {why}")

    def restore(self, data: bytes) -> None:
        st = self._call("restore", data)
        self.added_steps, self.added_episodes = st["added_steps"], st["added"]

    def extend(self, records: list) -> dict:
        # the reply comes after the add: a new incarnation in it means the restart happened before this call,
        # so the loss is counted against what was added before it
        st = self._call("extend", records)
        self.added_steps += sum(r.steps for r in records)
        self.added_episodes += len(records)
        return st

    def sample(self, n: int):
        self._call("status")  # a restart since the last call is counted before sampling
        try:
            return self._get("sample_episodes", n)
        except _actor_errors() as e:
            self._restarted(f"{type(e).__name__} in sample_episodes")
            return self._get("sample_episodes", n)

    def snapshot(self) -> None:
        self._call("status")
        self._get("snapshot")

    def save_snapshot(self, path) -> None:
        """What :func:`learner.local.save_checkpoint` calls: the server's snapshot, written here."""
        atomic_write_bytes(Path(path), self._get("snapshot_bytes"))

    def shutdown(self) -> None:
        import ray

        try:
            ray.kill(self.actor)
        except Exception:  # noqa: BLE001
            pass


class Collector:
    """The driver's side of rollouts: the request every worker gets next (mode, beta, phase tag, newest
    weights), and the episodes received and not yet trained on, filtered by phase and policy lag."""

    def __init__(self, pool: RolloutPool, per_worker: int, max_policy_lag: int, counters: dict):
        self.pool, self.per_worker, self.max_lag, self.counters = pool, per_worker, max_policy_lag, counters
        self.request = {"mode": "teacher", "beta": 0.0, "tag": -1}
        self.weights = (0, None)  # (version, ObjectRef), one ray.put per version
        self.waiting: list = []  # (version, record, metrics)
        self.episodes = 0
        self.window = (0, time.time())  # env steps received since the last throughput reading, and when

    def publish(self, version: int, state_dict: dict) -> None:
        import ray

        self.weights = (version, ray.put(state_dict))

    def start(self, mode: str, beta: float, tag: int) -> None:
        """What the workers act next; a new tag (phase) discards the episodes waiting from the last one."""
        if tag != self.request["tag"]:
            self.waiting = []
        self.request.update(mode=mode, beta=beta, tag=tag)
        busy = set(self.pool.inflight.values())
        for w in range(len(self.pool.actors)):
            if w not in busy:
                self._submit(w)

    def _submit(self, w: int) -> None:
        r = self.request
        self.pool.submit(w, (self.per_worker, r["mode"], r["beta"], r["tag"], self.weights[0], [self.weights[1]]))

    def gather(self, n: int, version: int) -> list:
        """``n`` (version, record, metrics) episodes of the current phase, acted by a policy at most
        ``max_policy_lag`` versions behind ``version`` (any version for teacher data)."""
        mode, tag, c = self.request["mode"], self.request["tag"], self.counters
        while True:
            if mode != "teacher":
                keep = [e for e in self.waiting if version - e[0] <= self.max_lag]
                c["lag/dropped_episodes"] += len(self.waiting) - len(keep)
                self.waiting = keep
            if len(self.waiting) >= n:
                batch, self.waiting = self.waiting[:n], self.waiting[n:]
                return batch
            w, frag = self.pool.next(STALL_S)
            self._submit(w)
            if frag is None:
                continue
            self.window = (self.window[0] + frag.steps, self.window[1])
            self.episodes += len(frag.records)
            if frag.tag != tag:
                c["rollout/dropped_phase_fragments"] += 1
            elif mode != "teacher" and version - frag.version > self.max_lag:
                c["lag/dropped_fragments"] += 1
                c["lag/dropped_episodes"] += len(frag.records)
            else:
                self.waiting += [(frag.version, r, m) for r, m in zip(frag.records, frag.metrics)]

    def steps_per_s(self) -> float:
        """Env steps received per second since the last call."""
        steps, t = self.window
        now = time.time()
        self.window = (0, now)
        return steps / max(1e-9, now - t)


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


def _worker_spec(config: TrainConfig, data_dir: Path, vocab, feature_options: dict, split: str, batch: int,
                 env_config, seed: int, worker_id: int = 0) -> dict:
    """RolloutWorker's keyword arguments, as local mode builds them."""
    return dict(data_dir=str(data_dir), split=split, batch_size=batch, env_config=env_config, model=config.model,
                model_config=config.model_config, vocab=vocab, feature_options=feature_options,
                seed=seed, worker_id=worker_id, ablate=config.ablate)


def train_distributed(config: TrainConfig, out: Path | None = None, tracking_uri: str | None = None,
                      address: str | None = None, resume: bool = False, quiet: bool = False) -> dict:
    """Train as the config says on Ray (``address``: None starts or reuses a local Ray, ``auto`` the
    running cluster, ``ray://HOST:PORT`` a remote one); returns {split: summary} of the final evaluation,
    as :func:`learner.local.train` does. ``resume`` continues the run in ``out`` from its newest checkpoint."""
    import ray

    # mlflow.set_tracking_uri also sets $MLFLOW_TRACKING_URI: put it back afterwards, or the next training in
    # this process would log into this run's store
    prior_uri = os.environ.get("MLFLOW_TRACKING_URI")
    started = connect(address)
    try:
        return _Driver(config, out, tracking_uri, resume, quiet).run()
    finally:
        if prior_uri is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = prior_uri
        if started:
            ray.shutdown()


class _Driver:
    def __init__(self, config: TrainConfig, out, tracking_uri, resume: bool, quiet: bool):
        self.config, self.tracking_uri, self.resume = config, tracking_uri, resume
        self.say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
        self.run_dir = Path(out).resolve() if out else default_run_dir(config)

    def run(self) -> dict:
        import ray

        from actors.remote import (make_evaluator_actor, make_replay_server, make_rollout_actor,
                                   replay_actor_name, rollout_actor_name)

        config, say, run = self.config, self.say, self.run_dir
        setup = prepare_run(config, run)  # builds the feature cache before the actors start
        data_dir, env_config = setup.data_dir, setup.env_config
        vocab, feature_options = setup.vocab, setup.feature_options
        policy, learner = setup.policy, setup.learner
        data_args = (str(data_dir), config.data, config.synthetic_seed)
        self._check_resources(ray)
        generation = {}

        def make_worker(i: int, fresh: bool = False):
            generation[i] = generation.get(i, 0) + int(fresh)
            spec = _worker_spec(config, data_dir, vocab, feature_options, config.train_split, config.envs,
                                env_config.replace(shuffle=True), config.seed + 1000 * generation[i], i)
            name = rollout_actor_name(run, i) + (f".{generation[i]}" if generation[i] else "")
            return make_rollout_actor(spec, cpus=config.worker_cpus, threads=config.worker_threads, data=data_args,
                                      name=name)

        counters = {"replay/restarts": 0, "replay/lost_steps": 0, "replay/lost_episodes": 0,
                    "lag/dropped_fragments": 0, "lag/dropped_episodes": 0, "rollout/dropped_phase_fragments": 0}
        eval_config = env_config.replace(full_metrics=True, shuffle=False)
        evaluators: dict = {}

        def evaluate(split: str, version: int, ref) -> tuple[dict, dict]:
            if split not in evaluators:
                spec = _worker_spec(config, data_dir, vocab, feature_options, split, 64, eval_config, config.seed + 1)
                evaluators[split] = make_evaluator_actor(spec, cpus=config.evaluator_cpus,
                                                         threads=config.worker_threads, data=data_args)
            return ray.get(evaluators[split].evaluate.remote(version, [ref]))

        resumed = load_checkpoint(run) if self.resume else None
        tracker = Tracker(run, config, self.tracking_uri, run_id=resumed[1]["mlflow_run_id"] if resumed else None)
        say(f"run directory: {run}\ndata: {data_dir}  model: {config.model} "
            f"({sum(p.numel() for p in policy.parameters()):,} parameters)  ray: {config.workers} rollout workers x "
            f"{config.envs} envs, {ray.cluster_resources().get('CPU', 0):g} CPUs in the cluster, learner on {learner.device}")
        t0 = time.time()
        best, best_sr, step, episodes_done = None, -1.0, 0, 0
        replay_snapshot = None
        if resumed:
            ckpt, meta = resumed
            policy.load_state_dict(meta["weights"])
            learner.load_state(meta["optimizer"])
            replay_snapshot = meta["replay"]
            learner.version, learner.updates, step = meta["version"], meta["updates"], meta["step"]
            best, best_sr, episodes_done = meta["best"], meta["best_sr"], meta["episodes"]
            say(f"resumed from {ckpt} (update {step})")

        pool = RolloutPool(make_worker, config.workers, config.max_worker_failures, say)
        per_worker = config.fragment_episodes or math.ceil(config.batch_episodes / config.workers)
        rollouts = Collector(pool, per_worker, config.max_policy_lag, counters)
        rollouts.episodes = episodes_done
        rollouts.publish(learner.version, learner.weights())

        def eval_weights():  # (version, weights ref) to evaluate: the published ones, or the weight average
            if learner.average is None:
                return rollouts.weights
            return learner.version, ray.put(learner.eval_weights())
        replay = None
        schedule = [(k, phase, u) for k, phase in enumerate(config.phases) for u in range(phase.updates)]
        try:
            for i, (k, phase, u) in enumerate(schedule):
                if i < step:
                    continue  # done before the checkpoint this run resumed from
                if config.time_budget_s and time.time() - t0 > config.time_budget_s:
                    break
                beta = phase.rollout_beta(u)
                learner.set_lr(phase.learning_rate(u, config.lr))
                rollouts.start(MODE[phase.algo], beta, k)
                if phase.algo in REPLAYED and replay is None:
                    replay = self._make_replay(make_replay_server, replay_actor_name, counters, replay_snapshot, pool)
                batch = rollouts.gather(config.batch_episodes, learner.version)
                records = [r for _, r, _ in batch]
                lag = float(np.mean([learner.version - v for v, _, _ in batch]))
                if phase.algo in REPLAYED:
                    held = replay.extend(records)
                    sampled = replay.sample(config.batch_episodes)
                    stats = learner.update(sampled.records, phase.algo, demo=sampled.is_demo, **phase.learner_options(u))
                    stats["replay/size"] = held["steps"]
                else:
                    stats = learner.update(records, phase.algo, **phase.learner_options(u))
                rollouts.publish(learner.version, learner.weights())
                step += 1
                if step % 10 == 0:
                    stats.update({"rollout/steps_per_s": rollouts.steps_per_s(), "rollout/episodes": rollouts.episodes,
                                  "env/candidates_dropped": sum(pool.dropped_candidates),
                                  "train/sr": float(np.mean([m["sr"] for _, _, m in batch])), "lag/mean": lag})
                    if phase.algo == "dagger":
                        stats["train/beta"] = beta
                    stats.update(self._counters(pool, counters))
                    tracker.log(stats, step)
                if step % config.eval_every == 0:
                    summary, _ = evaluate(config.select_split, *eval_weights())
                    tracker.log(_eval_metrics(f"eval/{config.select_split}", summary), step)
                    say(f"[{time.time() - t0:6.0f}s] update {step:5d} {phase.algo:9s} "
                        f"{config.select_split} SR {summary['sr']:.3f} SPL {summary['spl']:.3f} "
                        f"nDTW {summary['ndtw']:.3f}  restarts {pool.restarts}")
                    if summary["sr"] > best_sr:
                        best_sr, best = summary["sr"], learner.eval_weights()
                        learner.eval_policy.save(run / "policy", vocab, {"feature_options": feature_options,
                                                            "env": config.env, "update": step})
                if step % config.checkpoint_every == 0:
                    if replay is not None:
                        replay.snapshot()
                    save_checkpoint(run, step, learner, {"best": best, "best_sr": best_sr,
                                                         "run_id": tracker.run.info.run_id,
                                                         "episodes": rollouts.episodes, "replay": replay})
            pool.settle()  # a worker that died after its last fragment is counted too
            pool.shutdown()  # the final evaluation needs the CPUs more than the rollouts do
            if best is None or step % config.eval_every:
                summary, _ = evaluate(config.select_split, *eval_weights())
                if summary["sr"] > best_sr:
                    best_sr, best = summary["sr"], learner.eval_weights()
                    learner.eval_policy.save(run / "policy", vocab, {"feature_options": feature_options, "env": config.env,
                                                        "update": step})
            policy.load_state_dict(best)
            best_ref = ray.put(best)
            results = {}
            for split in config.eval_splits:
                summary, trajectories = evaluate(split, learner.version, best_ref)
                results[split] = summary
                record_evaluation(run, split, summary, trajectories, tracker, step)
            tracker.log(self._counters(pool, counters), step)
            tracker.artifact(run / "config.yaml")
            tracker.artifact(run / "vocab.json")
            say(f"\n== {config.name}: best policy (selected on {config.select_split}), {step} updates, "
                f"{time.time() - t0:.0f} s, {config.workers} rollout workers, {pool.restarts} restarts, "
                f"{counters['lag/dropped_fragments']} fragments dropped for policy lag")
            say(metrics.format_rows(list(results.items())))
            tracker.end("FINISHED")
            return results
        except BaseException:
            tracker.end("FAILED")
            raise
        finally:
            pool.shutdown()
            if replay is not None:
                replay.shutdown()
            for ev in evaluators.values():
                ray.kill(ev)

    # --- helpers -------------------------------------------------------------------------------------------
    @staticmethod
    def _counters(pool: RolloutPool, counters: dict) -> dict:
        out = dict(counters)
        out["workers/restarts"] = pool.restarts
        return out

    def _make_replay(self, make_replay_server, replay_actor_name, counters, snapshot, pool) -> RemoteReplay:
        """The replay server (with the SAC demonstrations when configured, or the checkpoint's replay)."""
        import dataclasses as dc

        config, run = self.config, self.run_dir
        options = dict(capacity_steps=config.replay_capacity, demo_capacity_steps=config.replay_capacity,
                       demo_ratio=config.demo_ratio if config.demo_episodes else 0.0, seed=config.seed)
        rr = RemoteReplay(lambda: make_replay_server(options, str(run / "replay"), name=replay_actor_name(run)),
                          config.max_worker_failures, self.say, counters)
        if snapshot is not None:
            rr.restore(snapshot.snapshot_bytes())
        elif config.demo_episodes:
            import ray

            demos = ray.get(pool.actors[0].collect.remote(config.demo_episodes, "teacher", 0.0, -2, -1, []))
            rr.extend([dc.replace(r, is_demo=True) for r in demos.records[: config.demo_episodes]])
        return rr

    def _check_resources(self, ray) -> None:
        c = self.config
        need = c.workers * c.worker_cpus + c.evaluator_cpus
        have = ray.cluster_resources().get("CPU", 0.0)
        if need > have:
            self.say(f"vlndist: warning: {c.workers} rollout workers x worker_cpus={c.worker_cpus:g} + evaluator_cpus="
                     f"{c.evaluator_cpus:g} need {need:g} CPUs but the cluster has {have:g}: actors will wait for "
                     "CPUs (an autoscaling cluster adds nodes; otherwise lower workers or worker_cpus)")


__all__ = ["train_distributed", "connect", "in_ray_job", "Collector", "RolloutPool", "RemoteReplay", "WorkerFailures"]
