"""The driver's side of the replay server actor (:class:`actors.remote.ReplayServer`): the same calls as a
local :class:`vlndist.replay.RecurrentReplay`, surviving restarts of the server.

``replay/restarts``, ``replay/lost_steps``, ``replay/lost_episodes``: replay server restarts and what they
lost since its last snapshot.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vlndist.data.paths import atomic_write_bytes
from vlndist.replay import ReplaySize

from .pool import WorkerFailures, actor_errors


class RemoteReplay:
    """The driver's side of the replay server: counts what it added, notices restarts (a failed call, or a
    new incarnation in a reply), asks the restarted server what it lost, and repeats the call."""

    RESTART_WAIT_S = 120.0
    CALL_TIMEOUT_S = 300.0  # a server that answers no call in this long is hung: the run stops naming the call

    def __init__(self, make, max_failures: int, say, counters: dict):
        self.make, self.say, self.max_failures = make, say, max_failures
        self.actor = make()
        self.added_steps = self.added_episodes = 0
        self.incarnation = None
        self.last_status: dict | None = None
        self.counters = counters  # replay/restarts, replay/lost_steps, replay/lost_episodes

    def _get(self, method: str, *args):
        """``actor.method(*args)``, waiting while the actor restarts (Ray refuses calls meanwhile); a call
        unanswered for CALL_TIMEOUT_S stops the run with a WorkerFailures naming it."""
        import ray
        import ray.exceptions as rx

        deadline = time.time() + self.RESTART_WAIT_S
        while True:
            try:
                return ray.get(getattr(self.actor, method).remote(*args), timeout=self.CALL_TIMEOUT_S)
            except rx.GetTimeoutError:
                raise WorkerFailures(f"the replay server did not answer {method} within {self.CALL_TIMEOUT_S:g} s "
                                     "(hung, or its node is overloaded); the run stops and resumes with --resume "
                                     "from its last checkpoint") from None
            except rx.ActorUnavailableError:
                if time.time() > deadline:
                    raise
                time.sleep(0.2)

    def _call(self, method: str, *args):
        """A call that notices a restart; the reply of a status-returning method updates the incarnation."""
        try:
            out = self._get(method, *args)
        except actor_errors() as e:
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

    @property
    def size(self) -> ReplaySize:
        """What the server held at the last reply (steps, episodes)."""
        st = self.last_status or {"steps": 0, "episodes": 0}
        return ReplaySize(st["steps"], st["episodes"], st.get("demo_steps", 0), st.get("demo_episodes", 0))

    def restore(self, data: bytes) -> None:
        st = self.last_status = self._call("restore", data)
        self.added_steps, self.added_episodes = st["added_steps"], st["added"]

    def extend(self, records: list) -> dict:
        # the reply comes after the add: a new incarnation in it means the restart happened before this call,
        # so the loss is counted against what was added before it
        st = self.last_status = self._call("extend", records)
        self.added_steps += sum(r.steps for r in records)
        self.added_episodes += len(records)
        return st

    def _sample(self, method: str, *args):
        self._call("status")  # a restart since the last call is counted before sampling
        try:
            return self._get(method, *args)
        except actor_errors() as e:
            self._restarted(f"{type(e).__name__} in {method}")
            return self._get(method, *args)

    def sample_episodes(self, n: int, beta: float = 0.4):
        return self._sample("sample_episodes", n, beta)

    def sample_sequences(self, n: int, length: int, burn_in: int = 0, beta: float = 0.4):
        return self._sample("sample_sequences", n, length, burn_in, beta)

    def update_priorities(self, ids, priorities) -> int:
        """The learner's new priorities of sampled ids (a message of ids and floats; ids a restart lost
        are counted as stale by the server)."""
        return self._sample("update_priorities", np.asarray(ids, np.int64), np.asarray(priorities, np.float64))

    def snapshot(self) -> None:
        self._call("status")
        self._get("snapshot")

    def save_snapshot(self, path) -> None:
        """What a checkpoint calls (:func:`learner.checkpoint.save_checkpoint`): the server's snapshot, written here."""
        atomic_write_bytes(Path(path), self._get("snapshot_bytes"))

    def shutdown(self) -> None:
        import ray

        try:
            ray.kill(self.actor)
        except Exception:  # noqa: BLE001
            pass
