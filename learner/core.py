"""The small interfaces the training loop (:mod:`learner.loop`) runs against. A mode (local, Ray) supplies a
:class:`Transport`: where episodes come from, where weights go, who evaluates, and which replay holds the
episodes of replayed algorithms. Everything else (phases, algorithms, evaluation and selection, checkpoints,
resume, tracking) is the loop's, the same in every mode.

    episodes:  EpisodeSource.take(n)  ->  Learner.update  ->  WeightPublisher.publish(version, weights)
                        |                      ^
                        +-> Replay.extend -----+-- Replay.sample_episodes(n) / sample_sequences(n, length, burn_in)
                                                        (algorithms with uses_replay; their new priorities:
                                                         Replay.update_priorities(ids, priorities))
    selection / final tables:  Evaluator.evaluate(split, version, weights, limit)
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

# counters every mode reports (0 where a mode has nothing to count), so a run logs the same metric names in
# every mode; see actors/pool.py and actors/replay_client.py for what the Ray mode counts
COUNTERS = ("workers/restarts", "replay/restarts", "replay/lost_steps", "replay/lost_episodes",
            "lag/dropped_fragments", "lag/dropped_episodes", "rollout/dropped_phase_fragments", "evaluators/restarts")


@runtime_checkable
class EpisodeSource(Protocol):
    """Finished episodes acted by the rollout workers (``actors.rollout.Episode``: record and metrics)."""

    episodes_done: int

    def start(self, mode: str, beta: float, tag: int) -> None:
        """What the workers act from now on: the rollout mode, the teacher's probability, the phase index."""

    def take(self, n: int, version: int) -> list:
        """``n`` finished episodes of the current request, acted by a policy close enough to ``version``."""

    def demonstrations(self, n: int) -> list:
        """``n`` teacher episodes' records (the replay's demonstration store)."""

    def restart(self, step: int) -> None:
        """A checkpoint boundary at update ``step``: where a mode can, the episode stream restarts from a seed
        of (seed, step), so that a resumed run continues exactly as the uninterrupted one."""

    def counters(self) -> dict:
        """``rollout/steps_per_s`` (since the last call), ``rollout/episodes``, ``env/candidates_dropped``
        and the :data:`COUNTERS` this source keeps."""


@runtime_checkable
class WeightPublisher(Protocol):
    def publish(self, version: int, weights: dict) -> None:
        """Make ``weights`` (CPU state dict of policy ``version``) what the workers act with next."""


@runtime_checkable
class Evaluator(Protocol):
    def evaluate(self, split: str, version: int, weights: dict, limit: int = 0) -> tuple[dict, dict]:
        """(pooled summary, instr_id -> trajectory) of greedy episodes on ``split`` (its first ``limit``
        instructions; 0: all), by :func:`vlndist.eval.runner.evaluate_split`."""


@runtime_checkable
class Replay(Protocol):
    """The recurrent replay (``vlndist.replay.RecurrentReplay`` or its server's client)."""

    @property
    def size(self): ...

    def extend(self, records: list): ...

    def sample_episodes(self, n: int, beta: float = 0.4): ...

    def sample_sequences(self, n: int, length: int, burn_in: int = 0, beta: float = 0.4): ...

    def update_priorities(self, ids, priorities): ...

    def save_snapshot(self, path): ...


class Transport:
    """What a mode supplies. ``source``, ``publisher`` and ``evaluator`` as above; :meth:`replay` builds the
    replay on first need (or from a checkpoint's snapshot); the hooks default to doing nothing."""

    source: EpisodeSource
    publisher: WeightPublisher
    evaluator: Evaluator

    def replay(self, options: dict, snapshot=None) -> Replay:
        """A replay with ``options`` (RecurrentReplay's keyword arguments), or the one ``snapshot`` (a
        :class:`vlndist.replay.RecurrentReplay` read from a checkpoint) holds."""
        raise NotImplementedError

    def describe(self) -> str:
        """One line about the mode, for the run's header."""
        return ""

    def counters(self) -> dict:
        """The source's counters and any the mode adds (the replay server's)."""
        return self.source.counters()

    def before_checkpoint(self, step: int, replay) -> None:
        """Just before a checkpoint's files are written."""

    def end_rollouts(self) -> None:
        """The training updates are over: free what the final evaluation needs more than the rollouts."""

    def summary(self) -> str:
        """What the final line adds about the mode (workers, restarts)."""
        return ""

    def close(self) -> None:
        """Release every actor and process the transport started (also after an error)."""
