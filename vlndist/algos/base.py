"""What the learner and an algorithm agree on: the :class:`Batch` a loss sees and the :class:`Algorithm` object.

The learner (``learner/learner.py``) owns the forward and backward pass, clipping, weight averaging and the
device. An algorithm owns everything else about its update: which record fields it needs, how its rollouts
act, which phase options it reads, its loss and diagnostics, and its own state (SAC-discrete's target network
and temperature). The learner never asks an algorithm's name; :mod:`.registry` maps names to classes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

ROLLOUT_MODES = ("teacher", "dagger", "sample")


@dataclass
class Batch:
    """Stored episodes re-simulated into model inputs, on the learner's device.

    ``records`` the B :class:`~vlndist.replay.EpisodeRecord`; ``valid`` (B, T) real decisions; ``inputs`` the
    model's :class:`~vlndist.models.StepInputs` with leading dims (B, T) (``inputs.cand_mask`` the candidates);
    ``obs`` the env's observations as numpy (B, T, ...); ``tokens`` (B, L) the instructions; ``demo`` (B,) bool
    expert demonstrations (None when the batch has none); ``env`` the learner's BatchEnv (its world and gold
    paths, for losses that label states); ``fields`` the record fields the algorithm asked for, padded to (B, T)
    tensors; ``bootstrap`` (B, T) bool, for an algorithm that asks for it: the step just after the last
    decision of each *truncated* episode (one that ran out of decisions without STOP), whose state the
    inputs hold (the batch is then one step longer than its longest episode) and whose value the
    episode's return or TD target bootstraps from; ``valid`` is False there. An episode that ended with
    STOP is terminal: nothing follows it.

    Sampled as windows (R2D2 sequences: :meth:`vlndist.replay.RecurrentReplay.sample_sequences`), row i's
    time axis holds the window's decisions only (``records[i]``'s decisions ``start .. end - 1``); a window
    cut before its episode's end bootstraps from the next decision's state, as a truncated episode does;
    ``burn_in`` then says where each row's recurrent state starts (:meth:`evaluate`). ``weights`` (B,):
    prioritized replay's importance weights, which scale each row's terms of the loss (None: uniform).
    ``builder``: the learner's :class:`~vlndist.models.InputBuilder`, whose feature arrays hold every
    viewpoint's panorama (contrastive pre-training draws viewpoints the episodes never visited)."""

    records: list
    valid: torch.Tensor
    inputs: object
    obs: dict
    tokens: torch.Tensor
    env: object
    fields: dict = field(default_factory=dict)
    demo: torch.Tensor | None = None
    bootstrap: torch.Tensor | None = None
    burn_in: BurnIn | None = None
    weights: torch.Tensor | None = None
    builder: object = None  # the learner's InputBuilder (its features of every viewpoint), for losses that need more

    def evaluate(self, policy):
        """``policy``'s :meth:`~vlndist.models.Policy.evaluate` of the batch (the learner's policy, or another
        network such as SAC-discrete's target), each row starting from its burn-in's state."""
        language = self.language(policy)
        state = None if self.burn_in is None else policy.start_state(language, *self.burn_in)
        return policy.evaluate(language, self.inputs, self.evaluated, state=state)

    @property
    def evaluated(self) -> torch.Tensor:
        """(B, T) the steps the policy evaluates: the decisions and the bootstrap states."""
        return self.valid if self.bootstrap is None else self.valid | self.bootstrap

    @property
    def mask(self) -> torch.Tensor:
        return self.inputs.cand_mask

    @property
    def device(self) -> torch.device:
        return self.valid.device

    def language(self, policy):
        """The batch's instructions encoded by ``policy`` (another network than the one trained, e.g. a target)."""
        lengths = (self.tokens != 0).sum(1).clamp(min=1)
        return policy.encode_language(self.tokens, lengths)


class BurnIn(NamedTuple):
    """Where the recurrent state of each row of a :class:`Batch` of windows starts (R2D2, Kapturowski et al.
    2019, "Recurrent Experience Replay in Distributed Reinforcement Learning", section 3): the stored state
    ``stored`` (B, H) where ``has_stored`` (B,), else the policy's initial state, then ``steps`` (B,) decisions
    of ``inputs`` (leading dims (B, Tb); None when no row has any) run without gradient or loss (the arguments
    of :meth:`vlndist.models.Policy.start_state`)."""

    stored: torch.Tensor
    has_stored: torch.Tensor
    inputs: object
    steps: torch.Tensor


def pad_field(records: list, name: str, T: int, device, starts=None) -> torch.Tensor:
    """Record field ``name`` of every record, zero-padded to (B, T), as a tensor of the field's dtype family;
    with ``starts`` (B,), record i's values from its decision ``starts[i]`` on (a window; cut at T)."""
    values = [getattr(r, name) for r in records]
    if starts is not None:
        values = [v[int(s): int(s) + T] for v, s in zip(values, starts)]
    dtype = np.int64 if np.asarray(values[0]).dtype.kind in "iub" else np.float32
    out = np.zeros((len(records), T), dtype=dtype)
    for i, v in enumerate(values):
        out[i, : len(v)] = v
    return torch.from_numpy(out).to(device)


class Algorithm:
    """One training algorithm. Subclasses set the class attributes and implement :meth:`loss`.

    - ``name``: its registry name (the ``algo:`` of a config phase);
    - ``rollout_mode``: what rollout workers act for it: ``teacher`` (the teacher's actions, or noise-injected
      ones below ``beta = 1``), ``dagger`` (the teacher with probability beta, else the policy, labelled by the
      DAgger oracle) or ``sample`` (the policy's samples);
    - ``uses_replay``: it trains on samples of the recurrent replay, not on the newest rollouts alone;
    - ``fields``: the record fields :meth:`loss` reads from ``batch.fields`` (padded to (B, T));
    - ``bootstrap``: its targets bootstrap a truncated episode from the value of the state it was cut off in
      (the batch then holds that state: ``Batch.bootstrap``);
    - ``phase_options``: the :class:`learner.config.Phase` fields it reads besides algo, updates, lr and
      lr_schedule (a phase setting any other is refused, naming the algorithms that read it);
    - ``update_options``: the keyword options :meth:`loss` takes (what :meth:`options` returns);
    - ``sequence_replay``: it trains on the replay's burn-in windows and prioritized samples when the config
      asks for them (``replay_sequence_length``, ``replay_prioritized``): its loss reads ``Batch.weights``
      and leaves each row's replay priority in :attr:`priorities`.

    The learner builds one object per algorithm a run uses, with the policy, the training config and the
    device, and keeps it for the run (its :meth:`state_dict` goes into checkpoints)."""

    name: str = ""
    rollout_mode: str = "sample"
    uses_replay: bool = False
    fields: tuple = ()
    bootstrap: bool = False
    phase_options: tuple = ()
    update_options: tuple = ()
    sequence_replay: bool = False

    def __init__(self, policy: torch.nn.Module, config=None, device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.priorities = None  # (B,) float64 of the last loss, for a sequence_replay algorithm

    # --- what a phase asks of the rollouts and of the update ---------------------------------------------
    @classmethod
    def rollout_beta(cls, phase, update: int) -> float:
        """The rollouts' probability of the teacher's action at the phase's ``update`` (0-based)."""
        return 0.0

    @classmethod
    def options(cls, phase, update: int) -> dict:
        """The keyword options of :meth:`loss` at the phase's ``update`` (0-based)."""
        return {}

    def check_options(self, options: dict) -> None:
        unknown = sorted(set(options) - set(self.update_options))
        if unknown:
            known = ", ".join(self.update_options) or "none"
            raise ValueError(f"option {unknown[0]} is not one of {self.name}'s update options ({known})")

    # --- the update --------------------------------------------------------------------------------------
    def begin(self, policy, **options) -> None:
        """Before the forward pass (SAC-discrete: copy the policy into the target at a phase's start)."""

    def loss(self, batch: Batch, out, policy, **options) -> tuple[torch.Tensor, dict]:
        """(the differentiable total, named diagnostics (scalars or 0-d tensors)) of ``out``, the policy's
        :meth:`~vlndist.models.Policy.evaluate` output on ``batch``."""
        raise NotImplementedError

    def with_auxiliaries(self, **options) -> bool:
        """Whether the model's auxiliary losses (ELBO, on-track) join this update's loss."""
        return True

    def after_backward(self, policy, **options) -> None:
        """Between ``backward`` and clipping (e.g. keep gradients of some parameters only)."""

    def zero_grad(self) -> None:
        """Clear the gradients of the algorithm's own parameters (the learner clears the policy's)."""

    def after_step(self, policy, **options) -> None:
        """After the policy's optimiser step (e.g. the temperature's step, the target's Polyak update)."""

    # --- its state in checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


def scalars(losses: dict) -> dict:
    """Named tensors / numbers as floats (detached)."""
    return {k: float(v.detach() if torch.is_tensor(v) else v) for k, v in losses.items()}
