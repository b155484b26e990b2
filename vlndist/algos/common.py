"""Pieces every loss in :mod:`vlndist.algos` shares: masked softmax / entropy over a variable candidate
set, means over valid steps, gathering the taken action, and the checks the configs run.

Conventions (those of :class:`vlndist.models.core.StepOutput`): per-candidate tensors are (*, C) with
``mask`` (*, C) bool marking real candidates (the model puts logits = -inf and q = 0 at the others), and
per-step tensors are (*) with ``valid`` (*) bool marking real steps; ``*`` is (B, T) for stored episodes.
A padding step may have every candidate masked. Nothing here reads the values at masked entries (they
are replaced before any arithmetic), so they produce neither NaN nor gradient.
"""

from __future__ import annotations

import math

import torch

NEG_INF = float("-inf")


# --- masked distributions over candidates --------------------------------------------------------------

def masked_log_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``log pi(c)`` over the candidates where ``mask`` is True; exactly 0 (not -inf, not NaN) at masked
    entries, and 0 everywhere in a row whose candidates are all masked (a padding step). The gradient
    w.r.t. a masked logit is 0."""
    mask = mask.bool()
    x = logits.masked_fill(~mask, NEG_INF)
    x = x.masked_fill(~mask.any(-1, keepdim=True), 0.0)  # all-masked row: finite, so no -inf - -inf
    return torch.log_softmax(x, dim=-1).masked_fill(~mask, 0.0)


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``pi(c)``: 0 at masked entries; an all-masked row is all 0 (not uniform, not NaN)."""
    return masked_log_softmax(logits, mask).exp() * mask


def masked_entropy(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``H = -sum_c pi(c) log pi(c)`` over the valid candidates only: (*, C) -> (*)."""
    logp = masked_log_softmax(logits, mask)
    return -(logp.exp() * mask * logp).sum(-1)


def gather_actions(x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``x[..., a]``: (*, C) and (*) -> (*). Negative actions (a padding convention) read index 0; the
    caller masks those steps out."""
    return x.gather(-1, actions.long().clamp(min=0).unsqueeze(-1)).squeeze(-1)


# --- means over valid steps ----------------------------------------------------------------------------

def masked_mean(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over the entries where ``valid`` is True (0 when there are none). Invalid entries are
    selected away, not multiplied by 0, so an inf / NaN there does not leak in."""
    valid = valid.bool()
    return torch.where(valid, x, torch.zeros_like(x)).sum() / valid.sum().clamp(min=1)


def count(valid: torch.Tensor) -> torch.Tensor:
    """Number of True entries, at least 1 (the denominator of :func:`masked_mean`)."""
    return valid.bool().sum().clamp(min=1)


# --- input checks --------------------------------------------------------------------------------------

def check_shapes(**tensors) -> None:
    """``name=(tensor, expected_shape)``: a ValueError naming the first tensor whose shape differs."""
    for name, (t, shape) in tensors.items():
        if t is not None and tuple(t.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(t.shape)}")


def check_actions(mask: torch.Tensor, actions: torch.Tensor, valid: torch.Tensor, name: str = "actions") -> None:
    """Every valid step's action must be one of its valid candidates (a label at a masked candidate
    would otherwise read ``log pi = 0`` and silently count as perfect)."""
    C = mask.shape[-1]
    valid = valid.bool()
    a = actions.long()
    in_range = (a >= 0) & (a < C)
    ok = in_range & gather_actions(mask.bool(), a.clamp(max=C - 1))
    bad = valid & ~ok
    if bool(bad.any()):
        where = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(f"{name} at valid step {where} is {int(a[where])}, not a valid candidate")


# --- config checks (each raises a ValueError naming the field) -------------------------------------------

def check_number(obj, name: str, lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False, hi_open: bool = False, allow_inf: bool = False) -> None:
    v = getattr(obj, name)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ValueError(f"{name} must be a {'' if allow_inf else 'finite '}number, got {v!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {v!r}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ValueError(f"{name} must be {'<' if hi_open else '<='} {hi}, got {v!r}")


def check_int(obj, name: str, lo: int) -> None:
    v = getattr(obj, name)
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")


def check_bool(obj, name: str) -> None:
    v = getattr(obj, name)
    if not isinstance(v, bool):
        raise ValueError(f"{name} must be True or False, got {v!r}")


def check_choice(obj, name: str, choices: tuple) -> None:
    v = getattr(obj, name)
    if v not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {v!r}")
