"""The driver's side of the rollout worker actors: a pool that keeps one ``collect`` call in flight per worker
and restarts failed workers, and a collector that turns the fragments coming back into the episodes of the
current request (its phase, its policy lag) and publishes weights.

- ``lag/dropped_fragments`` (``lag/dropped_episodes``): fragments (episodes) acted by a policy more than
  ``max_policy_lag`` versions behind the learner, dropped (teacher data has no policy lag);
  ``rollout/dropped_phase_fragments``: fragments that came back after their phase ended;
- ``workers/restarts``: rollout workers that died (killed, out of memory, an exception in ``collect``), or
  hung (a ``collect`` call running past the sample timeout, ``sample_timeout_s``: killed), and were restarted;
  past ``max_worker_failures`` the run stops with an error naming that option.
"""

from __future__ import annotations

import math
import os
import time

STALL_S = float(os.environ.get("VLNDIST_STALL_S", "600"))  # no fragment for this long: the run stops


class WorkerFailures(RuntimeError):
    """More rollout worker / replay server failures than ``max_worker_failures`` allows."""


def actor_errors():
    import ray.exceptions as rx

    return tuple(e for e in (rx.RayActorError, rx.RayTaskError, rx.ObjectLostError,
                             getattr(rx, "OutOfMemoryError", None), getattr(rx, "ActorUnavailableError", None))
                 if e is not None)


def describe_error(error: BaseException) -> str:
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
    replaced by a new actor at once. A call still running ``sample_timeout`` seconds after it was submitted
    (counted from when its worker answered first, so placing and building an actor is not counted) is a hung
    worker: it is killed, replaced by a new actor and counted as a failure."""

    def __init__(self, make, n: int, max_failures: int, say, sample_timeout: float = math.inf):
        self.make, self.say, self.max_failures, self.sample_timeout = make, say, max_failures, sample_timeout
        self.actors: list = [None] * n
        self.built: list = [None] * n  # per worker: an ObjectRef that answers once it is built, then that time
        for i in range(n):
            self._new(i, make(i))
        self.inflight: dict = {}  # ObjectRef -> worker index
        self.started: dict = {}  # ObjectRef -> when it was submitted
        self.incarnation: list = [None] * n
        self.consecutive = [0] * n  # deaths in a row with no fragment between
        self.restarting = [False] * n  # a failure was counted and the worker has not delivered since
        self.restarts = 0
        self.failures = 0
        self.dropped_candidates = [0] * n

    def _new(self, i: int, actor) -> None:
        """Worker ``i`` is ``actor``: the first call queued on it answers once Ray has placed and built it."""
        self.actors[i] = actor
        self.built[i] = actor.info.remote()

    def submit(self, i: int, request: tuple) -> None:
        ref = self.actors[i].collect.remote(*request)
        self.inflight[ref] = i
        self.started[ref] = time.time()

    def _deadline(self, ref, now: float) -> float | None:
        """When the call ``ref`` is past the sample timeout; None while its worker is still being placed or
        built (that wait is bounded by the stall limit instead)."""
        import ray

        i = self.inflight[ref]
        built = self.built[i]
        if not isinstance(built, float):
            if ray.wait([built], timeout=0)[0]:  # answered (or failed: the call then fails too)
                self.built[i] = built = now
            else:
                return None
        return max(self.started[ref], built) + self.sample_timeout

    def next(self, timeout: float):
        """(worker index, Fragment or None when the call failed or timed out); raises on a stall (no
        fragment from any worker for ``timeout`` seconds) or too many failures."""
        import ray

        stall = time.time() + timeout
        while True:
            now = time.time()
            deadlines = {ref: self._deadline(ref, now) for ref in self.inflight}
            # while a worker is being built, look again each second for when its clock starts
            wait = min([stall - now, *(d - now for d in deadlines.values() if d is not None),
                        *([1.0] if None in deadlines.values() else [])])
            ready, _ = ray.wait(list(self.inflight), num_returns=1, timeout=max(0.0, wait))
            if ready:
                break
            now = time.time()
            late = [ref for ref, d in deadlines.items() if d is not None and d <= now]
            if late:
                i = self.inflight.pop(late[0])
                self.started.pop(late[0], None)
                self._timed_out(i)
                return i, None
            if now >= stall:
                raise TimeoutError(f"no fragment from any of {len(self.actors)} rollout workers in {timeout:.0f} s: "
                                   "does the cluster have workers x worker_cpus CPUs free (config keys workers, "
                                   "worker_cpus, evaluator_cpus)?")
        i = self.inflight.pop(ready[0])
        self.started.pop(ready[0], None)
        try:
            frag = ray.get(ready[0])
        except actor_errors() as e:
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
            self.started.pop(ref, None)
            try:
                ray.get(ref)
            except actor_errors() as e:
                if not self.restarting[i]:  # the run is over: counted, but no longer a reason to stop it
                    self._count(i, f"at the end of the run: {describe_error(e)}", enforce=False)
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

    def _timed_out(self, i: int) -> None:
        """Worker ``i``'s call ran past the sample timeout: the actor is alive but hung (a stuck env, a
        deadlock), which no failed call would ever show. Killed and replaced, and counted like a crash."""
        self._count(i, f"no fragment within sample_timeout_s={self.sample_timeout:g} s: hung, killed")
        self.restarting[i] = True
        self._replace(i)

    def _failed(self, i: int, error: BaseException) -> None:
        import ray.exceptions as rx

        if isinstance(error, rx.ActorUnavailableError) and self.restarting[i]:
            time.sleep(0.2)  # the restart already counted is still in progress: ask again shortly
            return
        self._count(i, describe_error(error))
        self.restarting[i] = True
        if not isinstance(error, rx.RayActorError):
            # an exception inside collect: its env and policy state are suspect, so the worker is replaced by
            # a new actor (a new handle, so no later call can reach the old process while a kill is in
            # flight, which an in-place ``ray.kill(no_restart=False)`` allows)
            self._replace(i)
            return
        # the process died and Ray brings it back: the next call's clock starts once it is built again
        self.built[i] = self.actors[i].info.remote()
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
        self._new(i, self.make(i, fresh=True))
        self.consecutive[i] = 0
        self.say(f"vlndist: rollout worker {i} replaced by a new actor")

    def shutdown(self) -> None:
        import ray

        for a in self.actors:
            try:
                ray.kill(a)
            except Exception:  # noqa: BLE001
                pass


class Collector:
    """The driver's side of rollouts: the request every worker gets next (mode, beta, phase tag, newest
    weights), and the episodes received and not yet trained on, filtered by phase and policy lag."""

    def __init__(self, pool: RolloutPool, per_worker: int, max_policy_lag: int, counters: dict):
        self.pool, self.per_worker, self.max_lag, self.counts = pool, per_worker, max_policy_lag, counters
        self.request = {"mode": "teacher", "beta": 0.0, "tag": -1}
        self.weights = (0, None)  # (version, ObjectRef), one ray.put per version
        self.waiting: list = []  # (version, record, metrics)
        self.episodes_done = 0  # episodes received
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
        mode, tag, c = self.request["mode"], self.request["tag"], self.counts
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
            self.episodes_done += len(frag.records)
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
