"""The AVAST ELBO as an auxiliary loss (AVAST paper, "AVAST: Attentive Variational State Tracker in a Reinforced Navigator",
Eq. 16; Algorithm 1 updates the tracker with Eqs. 14 and 16 together):

    J_ELBO = E_q [ sum_t ln p(o_t | s^tau_<=t, o_<t) - KL(q(s^tau_t | o_<=t, s^tau_<t) || p(s^tau_t | o_<t, s^tau_<t)) ]

maximised, so the loss is its negative, averaged over valid steps and weighted:

    L_ELBO = weight * (1 / N) sum_{valid t} (kl_weight * kl_t - recon_logp_t)

``kl_t`` (B, T) is the model's KL(posterior || prior) (the paper prints the arguments the other way round;
see :mod:`vlndist.models.avast`), ``recon_logp_t`` (B, T) the log-likelihood of the observation the step
reconstructs (for AVAST, the intention view of the *taken* action, 0 for STOP:
:meth:`vlndist.models.avast.AVAST.elbo_terms` gives both per step). ``kl_weight`` = 1 is Eq. 16 (a
beta-VAE-style weight otherwise). Unlike :meth:`AVAST.elbo_loss`, this does not divide by the
observation's dimension; scale ``weight`` accordingly.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .common import check_number, check_shapes, masked_mean


@dataclass(frozen=True)
class ELBOConfig:
    """``weight`` >= 0: the term's weight in the total loss; ``kl_weight`` >= 0: the KL's weight inside."""

    weight: float = 1.0
    kl_weight: float = 1.0

    def __post_init__(self):
        check_number(self, "weight", 0.0)
        check_number(self, "kl_weight", 0.0)


def elbo_loss(kl: torch.Tensor, recon_logp: torch.Tensor, valid: torch.Tensor,
              config: ELBOConfig = ELBOConfig()) -> torch.Tensor:
    """``weight * mean_{valid} (kl_weight * kl - recon_logp)``: a differentiable scalar (0 without valid
    steps). ``kl``, ``recon_logp``, ``valid``: one shape, e.g. (B, T)."""
    check_shapes(recon_logp=(recon_logp, kl.shape), valid=(valid, kl.shape))
    return config.weight * masked_mean(config.kl_weight * kl - recon_logp, valid)


class ELBOTerm:
    """The AVAST ELBO on the taken actions, added to any algorithm's loss for a policy whose config sets
    ``elbo_weight`` (weighted by ``elbo_weight`` / the observation's size, and ``kl_weight``)."""

    name = "elbo"
    fields = ("actions",)

    @staticmethod
    def applies(policy) -> bool:
        return hasattr(policy, "elbo_terms") and bool(getattr(policy.config, "elbo_weight", 0))

    def __call__(self, batch, out, policy) -> tuple[torch.Tensor, dict]:
        terms = policy.elbo_terms(out, batch.fields["actions"], batch.valid)
        cfg = ELBOConfig(weight=policy.config.elbo_weight / policy.observation_size, kl_weight=policy.config.kl_weight)
        elbo = elbo_loss(terms["kl"], terms["recon"], batch.valid, cfg)
        return elbo, {"elbo": elbo}
