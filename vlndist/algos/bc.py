"""Behaviour cloning with the teacher's actions.

AVAST paper ("AVAST: Attentive Variational State Tracker in a Reinforced Navigator"), Algorithm 1 (pre-training the state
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

from ..replay.record import NO_ORACLE
from .base import Algorithm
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


def prefixed(name: str, losses: dict) -> dict:
    """``{"loss": l, ...}`` -> ``{"<name>_loss": l, ...}``: an algorithm's diagnostics under its own name."""
    return {f"{name}_{k}": v for k, v in losses.items()}


def imitation_term(batch, out, weight: float) -> tuple[torch.Tensor, dict]:
    """``weight x`` the cross-entropy to the stored oracle labels along the episodes' own paths (steps without
    a label left out): the IL + RL mixture an RL phase adds with ``il_weight`` (EnvDrop, Tan et al. 2019,
    "Learning to Navigate Unseen Environments: Back Translation with Environmental Dropout", whose loss is
    L_RL + il_weight L_IL)."""
    labels = batch.fields["oracle_actions"]
    labelled = batch.valid & (labels != NO_ORACLE)
    il = bc_loss(out.logits, batch.mask, labels.masked_fill(~labelled, 0), labelled, BCConfig())
    return weight * il["loss"], {"il_loss": il["loss"], "il_accuracy": il["accuracy"]}


class BC(Algorithm):
    """Behaviour cloning on the teacher's labels; a phase's ``beta0`` below 1 injects noise into the
    demonstrations (the rollout worker's DART noise), its ``label_smoothing`` smooths the labels."""

    name = "bc"
    rollout_mode = "teacher"
    fields = ("oracle_actions",)
    phase_options = ("beta0", "label_smoothing")
    update_options = ("label_smoothing",)

    @classmethod
    def rollout_beta(cls, phase, update: int) -> float:
        return float(phase.beta0)

    @classmethod
    def options(cls, phase, update: int) -> dict:
        return {"label_smoothing": float(phase.label_smoothing)}

    def loss(self, batch, out, policy, label_smoothing: float = 0.0):
        losses = bc_loss(out.logits, batch.mask, batch.fields["oracle_actions"], batch.valid, BCConfig(label_smoothing))
        return losses["loss"], prefixed(self.name, losses)
