"""The Ray side of the actors: the plain classes (RolloutWorker, RecurrentReplay) in their own processes (DESIGN principle 2: the same classes as local mode, wrapped, not rewritten).

- :class:`RolloutActor`: one RolloutWorker. ``collect`` pulls the newest weights by reference only when
  the learner has published a version it does not hold, runs its B envs until enough episodes finished and
  returns one :class:`Fragment` (id-only records and their per-episode metrics).
- :class:`ReplayServer`: the recurrent replay. It restores its newest snapshot when Ray restarts it and
  reports, against the driver's own count of what it added, what the restart lost.

Every actor reports an ``incarnation`` (a token drawn when its process starts), so the driver notices a
restart even when no call of its own failed (an actor killed while idle and restarted by Ray).
:func:`make_rollout_actor` and :func:`make_replay_server` set the resources, restart policy and names; the
evaluator actor is :mod:`vlndist.eval.actor`'s.
"""

from __future__ import annotations

import fcntl
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import ray
import torch

from vlndist.data.paths import cache_dir
from vlndist.data.spec import DataSpec
from vlndist.replay import RecurrentReplay

from .rollout import RolloutWorker, WorkerSpec


def rollout_actor_name(run_dir: Path | str, index: int) -> str:
    """The Ray name of rollout worker ``index`` of the run in ``run_dir`` (``ray.get_actor(name)`` finds it,
    e.g. to kill it by hand)."""
    return f"vlndist:{Path(run_dir).name}:rollout-{index}"


def replay_actor_name(run_dir: Path | str) -> str:
    return f"vlndist:{Path(run_dir).name}:replay"


def evaluator_actor_name(run_dir: Path | str, split: str) -> str:
    """The Ray name of the evaluator of ``split`` of the run in ``run_dir``."""
    return f"vlndist:{Path(run_dir).name}:evaluator-{split}"


def ensure_data(data_dir: str, spec: DataSpec) -> str:
    """The data directory on this node. A synthetic world missing here (another node than the driver's,
    without shared storage) is generated again from its spec, under a file lock so that actors starting
    together on one node generate it once."""
    path = Path(data_dir)
    if (path / "connectivity").is_dir():
        return str(path)
    if spec.data != "synthetic":
        raise FileNotFoundError(f"data directory {path} (config key 'data') is missing on node "
                                f"{os.uname().nodename}: put the data at the same absolute path on every node "
                                "(shared storage) or set VLNDIST_R2R_DIR in the runtime env")
    with open(cache_dir() / ".synthetic.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return str(spec.resolve())


@dataclass
class Fragment:
    """What a rollout worker sends per ``collect`` call: the finished episodes of one T-step x B-env stretch,
    all acted by policy ``version`` (ids only: a few hundred bytes per episode)."""

    worker: int
    incarnation: str
    version: int
    tag: int  # the driver's request tag (its phase index): fragments of an earlier phase are not used
    mode: str
    records: list  # EpisodeRecord
    metrics: list  # per episode, what the env measured (sr, spl, ...)
    steps: int  # env steps taken (B per batch step) to produce them
    seconds: float
    dropped_candidates: int = 0
    meta: dict = field(default_factory=dict)


def build_worker(spec: WorkerSpec, threads: int, data: tuple | None) -> RolloutWorker:
    """The RolloutWorker of an actor process: its torch threads, and the data dir made present on this node
    (``data``: (the driver's data directory, the config's DataSpec); None: use the spec's as it is)."""
    torch.set_num_threads(threads)
    if data:
        spec = spec.replace(data_dir=ensure_data(*data))
    return RolloutWorker(spec)


class RolloutActor:
    """A :class:`RolloutWorker` in a Ray actor, built from its :class:`WorkerSpec`."""

    def __init__(self, spec: WorkerSpec, threads: int = 1, data: tuple | None = None):
        self.worker = build_worker(spec, threads, data)
        self.index = spec.worker_id
        self.incarnation = uuid.uuid4().hex[:12]
        self.calls = 0

    def collect(self, min_episodes: int, mode: str, beta: float, tag: int, version: int, weights: list) -> Fragment:
        """Act until ``min_episodes`` episodes finished. ``weights`` is ``[ObjectRef]`` (boxed, so Ray does not
        fetch it for us): fetched only when ``version`` is newer than the worker's policy."""
        if version != self.worker.version and weights:
            self.worker.set_weights(ray.get(weights[0]), version)
        t = time.perf_counter()
        steps0 = self.worker.steps_done
        episodes = self.worker.run(min_episodes, mode, beta)
        self.calls += 1
        return Fragment(self.index, self.incarnation, self.worker.version, tag, mode,
                        [e.record for e in episodes], [e.metrics for e in episodes],
                        self.worker.steps_done - steps0, time.perf_counter() - t,
                        int(self.worker.env.dropped_candidates), {"pid": os.getpid()})

    def info(self) -> dict:
        w = self.worker
        return {"worker": self.index, "incarnation": self.incarnation, "pid": os.getpid(), "version": w.version,
                "episodes": w.episodes_done, "steps": w.steps_done, "calls": self.calls}


class ReplayServer:
    """A :class:`RecurrentReplay` in a Ray actor, snapshotted into ``snapshot_dir``.

    When Ray restarts the actor (it died, was killed or ran out of memory) the constructor runs again and
    restores the newest readable snapshot there (a corrupt one is set aside and an older one used).
    :meth:`recovery` tells the driver what the restart lost, given what the driver had added."""

    def __init__(self, replay_options: dict, snapshot_dir: str | None = None, keep: int = 2):
        self.replay = RecurrentReplay(**replay_options)
        self.snapshot_dir = snapshot_dir
        self.keep = keep
        self.incarnation = uuid.uuid4().hex[:12]
        self.restored_from = None
        if snapshot_dir:
            report = self.replay.restore_latest(snapshot_dir, allow_fallback=True)
            self.restored_from = str(report.path) if report.path else None
            self.corrupt = [str(p) for p, _ in report.corrupt]
        # what the replay held when this process started: the baseline of the loss count
        self._restored = (self.replay.stats["added_steps"], self.replay.stats["added"])

    def extend(self, records: list) -> dict:
        self.replay.extend(records)
        return self.status()

    def sample_episodes(self, n: int, beta: float = 0.4):
        return self.replay.sample_episodes(n, beta)

    def sample_sequences(self, n: int, length: int, burn_in: int = 0, beta: float = 0.4):
        return self.replay.sample_sequences(n, length, burn_in, beta)

    def update_priorities(self, ids, priorities) -> int:
        return self.replay.update_priorities(ids, priorities)

    def status(self) -> dict:
        s = self.replay.size
        return {"incarnation": self.incarnation, "steps": s.steps, "episodes": s.episodes,
                "added_steps": self.replay.stats["added_steps"], "added": self.replay.stats["added"]}

    def stats(self) -> dict:
        return {**self.replay.stats, "incarnation": self.incarnation}

    def snapshot(self) -> str | None:
        """Save a snapshot in the snapshot directory (the newest ``keep`` are kept); its path."""
        if not self.snapshot_dir:
            return None
        return str(self.replay.save_snapshot_in(self.snapshot_dir, self.keep))

    def snapshot_bytes(self) -> bytes:
        return self.replay.snapshot_bytes()

    def restore(self, data: bytes) -> dict:
        """Become the snapshotted replay (a resumed run's checkpoint), and snapshot it at once so that a
        restart comes back to it."""
        self.replay.restore(data)
        self._restored = (self.replay.stats["added_steps"], self.replay.stats["added"])
        self.snapshot()
        return self.status()

    def recovery(self, added_steps: int, added_episodes: int) -> dict:
        """Given how many steps and episodes the caller had added in total (before any call to this
        incarnation), what this incarnation restored and what was lost."""
        steps0, eps0 = self._restored
        if added_steps < steps0 or added_episodes < eps0:
            raise ValueError(f"the caller counts {added_steps} steps / {added_episodes} episodes added but the "
                             f"restored replay ({self.restored_from}) holds {steps0} / {eps0}: another run's snapshot?")
        return {"incarnation": self.incarnation, "restored_from": self.restored_from,
                "restored_steps": steps0, "restored_episodes": eps0,
                "lost_steps": added_steps - steps0, "lost_episodes": added_episodes - eps0}


# --- the ray.remote wrappers ------------------------------------------------------------------------------
# max_restarts=-1: Ray restarts a dead actor as often as needed; the driver counts restarts and stops the run
# past the config's max_worker_failures (a cap that belongs to the run, not to one actor).
def make_rollout_actor(spec: WorkerSpec, *, cpus: float, threads: int, data: tuple | None = None,
                       name: str | None = None):
    cls = ray.remote(RolloutActor)
    return cls.options(num_cpus=cpus, max_restarts=-1, max_task_retries=0, name=name).remote(spec, threads, data)


def make_replay_server(replay_options: dict, snapshot_dir: str | None, *, cpus: float = 0.0, name: str | None = None,
                       max_restarts: int = -1):
    cls = ray.remote(ReplayServer)
    return cls.options(num_cpus=cpus, max_restarts=max_restarts, max_task_retries=0, name=name).remote(
        replay_options, snapshot_dir)
