"""Behaviour cloning with the teacher's actions.

AVAST paper (``shared/papers/avast-variational-state-tracker.txt``), Algorithm 1 (pre-training the state
tracker with a Seq2Seq agent) and Eq. 12: maximise ``J_pi = E_{(o_t, a*_t) ~ D}[pi(a*_t | [s^u_t; s^tau_t])]``,
which we train, as usual, as its log-likelihood: the mean cross-entropy over valid steps

    L_BC = (1 / N) sum_{valid (b, t)} -log pi(a*_{b,t} | s_{b,t}),    N = number of valid steps.

Optional label smoothing spreads ``eps`` over the step's *valid* candidates only (K_t of them):
``target = (1 - eps) onehot(a*) + eps / K_t``, so
``CE_t = -(1 - eps) log pi(a*_t) - (eps / K_t) sum_{valid c} log pi(c)``.
The ELBO of AVAST (Eq. 16) is a separate term: :func:`vlndist.algos.elbo.elbo_loss`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .common import check_actions, check_number, check_shapes, gather_actions, masked_log_softmax, masked_mean


@dataclass(frozen=True)
class BCConfig:
    """``label_smoothing``: eps in [0, 1) (0 = plain cross-entropy)."""

    label_smoothing: float = 0.0

    def __post_init__(self):
        check_number(self, "label_smoothing", 0.0, 1.0, hi_open=True)


def cross_entropy(logits: torch.Tensor, mask: torch.Tensor, actions: torch.Tensor, valid: torch.Tensor,
                  label_smoothing: float = 0.0) -> torch.Tensor:
    """Per-step (smoothed) cross-entropy to the label ``actions`` (*): 0 at invalid steps. Raises a
    ValueError when a valid step's label is not one of its valid candidates."""
    check_shapes(mask=(mask, logits.shape), actions=(actions, logits.shape[:-1]), valid=(valid, logits.shape[:-1]))
    mask, valid = mask.bool(), valid.bool()
    check_actions(mask, actions, valid)
    logp = masked_log_softmax(logits, mask)                       # (*, C), 0 at masked candidates
    nll = -gather_actions(logp, actions)                          # -log pi(a*_t)
    if label_smoothing > 0.0:
        k = mask.sum(-1).clamp(min=1)                             # K_t valid candidates
        uniform = -logp.sum(-1) / k                               # -(1 / K_t) sum_c log pi(c)
        nll = (1.0 - label_smoothing) * nll + label_smoothing * uniform
    return nll.masked_fill(~valid, 0.0)


def bc_loss(logits: torch.Tensor, mask: torch.Tensor, teacher_actions: torch.Tensor, valid: torch.Tensor,
            config: BCConfig = BCConfig()) -> dict:
    """Eq. 12 as a loss. ``logits`` / ``mask`` (B, T, C), ``teacher_actions`` / ``valid`` (B, T).

    Returns ``{"loss": mean CE over valid steps (differentiable), "accuracy": fraction of valid steps
    whose argmax is the teacher's action (detached)}``."""
    ce = cross_entropy(logits, mask, teacher_actions, valid, config.label_smoothing)
    loss = masked_mean(ce, valid)
    with torch.no_grad():
        greedy = logits.masked_fill(~mask.bool(), float("-inf")).argmax(-1)
        accuracy = masked_mean((greedy == teacher_actions.long()).float(), valid)
    return {"loss": loss, "accuracy": accuracy}
