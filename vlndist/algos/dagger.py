"""DAgger: dataset aggregation (Ross, Gordon & Bagnell 2011, "A Reduction of Imitation Learning and
Structured Prediction to No-Regret Online Learning", Algorithm 3.1), as applied to R2R in
the report "11-777 Vision Language Navigation R2R" (external memory, contrastive alignment, DAgger) sections 3.3 and 5.4.

Iteration i of Ross et al.:

1. roll out the mixture policy ``pi_i = beta_i pi* + (1 - beta_i) pi_hat_i``: at every step the executed
   action is the teacher's with probability ``beta_i``, the student's otherwise (:func:`mix_actions`);
2. label every *visited* state with the oracle's action (on R2R: the first step of the shortest path
   from where the agent stands back to / along the gold path; sec. 3.3, Fig. 5) and add the pairs to the
   aggregated dataset D <- D u D_i;
3. train the next student on all of D: the cross-entropy to the oracle labels (:func:`dagger_loss`, the
   same per-step CE as behaviour cloning, :func:`vlndist.algos.bc.cross_entropy`).

``beta_i`` (:meth:`DAggerConfig.beta_at`), for iteration ``i = 0, 1, ...``:

- ``"linear"``:      ``beta_i = max(beta_min, beta0 - (beta0 - beta_min) * i / decay_iterations)``;
- ``"exponential"``: ``beta_i = max(beta_min, beta0 * decay ** i)`` (Ross et al.'s ``beta_i = p^(i-1)``
  with ``beta0 = 1``, ``beta_min = 0``, ``decay = p``, counting from 0).

``beta0 = 1`` first iteration is pure teacher forcing (behaviour cloning); ``beta = 0`` is pure student
forcing with oracle labels (the paper's "student-forcing supervised learning" round).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .base import Algorithm
from .bc import cross_entropy, prefixed
from .common import check_choice, check_int, check_number, masked_mean

SCHEDULES = ("linear", "exponential")


@dataclass(frozen=True)
class DAggerConfig:
    """``beta0`` / ``beta_min``: the teacher's probability at iteration 0 and its floor (0 <= beta_min <=
    beta0 <= 1); ``schedule``: ``"linear"`` (reaches ``beta_min`` after ``decay_iterations``) or
    ``"exponential"`` (multiplied by ``decay`` in (0, 1] per iteration); ``label_smoothing`` as in BC."""

    beta0: float = 1.0
    beta_min: float = 0.0
    schedule: str = "exponential"
    decay: float = 0.5
    decay_iterations: int = 10
    label_smoothing: float = 0.0

    def __post_init__(self):
        check_number(self, "beta0", 0.0, 1.0)
        check_number(self, "beta_min", 0.0, self.beta0)
        check_choice(self, "schedule", SCHEDULES)
        check_number(self, "decay", 0.0, 1.0, lo_open=True)
        check_int(self, "decay_iterations", 1)
        check_number(self, "label_smoothing", 0.0, 1.0, hi_open=True)

    def beta_at(self, iteration: int) -> float:
        """The teacher's probability for DAgger iteration ``iteration`` (0-based)."""
        if not isinstance(iteration, (int, np.integer)) or isinstance(iteration, bool) or iteration < 0:
            raise ValueError(f"iteration must be an integer >= 0, got {iteration!r}")
        if self.schedule == "linear":
            beta = self.beta0 - (self.beta0 - self.beta_min) * iteration / self.decay_iterations
        else:
            beta = self.beta0 * self.decay ** int(iteration)
        return float(max(self.beta_min, beta))


def beta_at(iteration: int, config: DAggerConfig = DAggerConfig()) -> float:
    """Same as ``config.beta_at(iteration)``."""
    return config.beta_at(iteration)


def mix_actions(teacher, student, beta: float, rng=None):
    """The executed actions of the mixture policy: per step, ``teacher`` with probability ``beta``, else
    ``student``. Both numpy arrays or both torch tensors of one shape; the result has their type, dtype
    (and device). ``rng``: a ``numpy.random.Generator``, a ``torch.Generator``, an int seed, or None (a
    fresh unseeded generator). ``beta = 1`` always gives ``teacher`` and ``beta = 0`` always ``student``,
    whatever the generator (a draw ``u`` in [0, 1) picks the teacher iff ``u < beta``)."""
    if isinstance(beta, bool) or not isinstance(beta, (int, float, np.floating)) or not 0.0 <= float(beta) <= 1.0:
        raise ValueError(f"beta must be a number in [0, 1], got {beta!r}")
    if tuple(np.shape(teacher)) != tuple(np.shape(student)):
        raise ValueError(f"teacher and student must have one shape, got {tuple(np.shape(teacher))} and "
                         f"{tuple(np.shape(student))}")
    shape = tuple(np.shape(teacher))
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        rng = np.random.default_rng(int(rng))
    if isinstance(rng, torch.Generator):
        u = torch.rand(shape, generator=rng, device=rng.device)
    else:
        u = (rng if rng is not None else np.random.default_rng()).random(shape)
    if isinstance(teacher, torch.Tensor):
        if not isinstance(student, torch.Tensor):
            raise ValueError("teacher and student must both be numpy arrays or both torch tensors")
        u = torch.as_tensor(u).to(teacher.device)
        return torch.where(u < float(beta), teacher, student.to(teacher.dtype))
    if isinstance(student, torch.Tensor):
        raise ValueError("teacher and student must both be numpy arrays or both torch tensors")
    u = u.cpu().numpy() if isinstance(u, torch.Tensor) else u
    teacher, student = np.asarray(teacher), np.asarray(student)
    return np.where(u < float(beta), teacher, student).astype(teacher.dtype, copy=False)


def dagger_loss(logits: torch.Tensor, mask: torch.Tensor, oracle_actions: torch.Tensor, valid: torch.Tensor,
                config: DAggerConfig = DAggerConfig()) -> dict:
    """Step 3 above on a batch drawn from the aggregated dataset: the mean cross-entropy over valid steps
    to the oracle's labels (not to the executed actions, which may be the student's). ``logits`` /
    ``mask`` (B, T, C), ``oracle_actions`` / ``valid`` (B, T). Returns ``{"loss", "accuracy"}`` (the
    fraction of valid steps whose argmax is the oracle's label, detached)."""
    ce = cross_entropy(logits, mask, oracle_actions, valid, config.label_smoothing)
    with torch.no_grad():
        greedy = logits.masked_fill(~mask.bool(), float("-inf")).argmax(-1)
        accuracy = masked_mean((greedy == oracle_actions.long()).float(), valid)
    return {"loss": masked_mean(ce, valid), "accuracy": accuracy}


class DAgger(Algorithm):
    """DAgger with a linear beta schedule over the phase, from its ``beta0`` to its ``beta_min``, trained on
    the replay of every oracle-labelled episode so far (the aggregated dataset D <- D u D_i of Algorithm 3.1,
    FIFO at the config's replay_capacity steps)."""

    name = "dagger"
    rollout_mode = "dagger"
    uses_replay = True
    fields = ("oracle_actions",)
    phase_options = ("beta0", "beta_min", "label_smoothing")
    update_options = ("label_smoothing",)

    @classmethod
    def rollout_beta(cls, phase, update: int) -> float:
        return DAggerConfig(beta0=phase.beta0, beta_min=phase.beta_min, schedule="linear",
                            decay_iterations=max(1, phase.updates)).beta_at(update)

    @classmethod
    def options(cls, phase, update: int) -> dict:
        return {"label_smoothing": float(phase.label_smoothing)}

    def loss(self, batch, out, policy, label_smoothing: float = 0.0):
        losses = dagger_loss(out.logits, batch.mask, batch.fields["oracle_actions"], batch.valid,
                             DAggerConfig(label_smoothing=label_smoothing))
        return losses["loss"], prefixed(self.name, losses)
