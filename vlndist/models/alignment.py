"""The contrastive alignment model: does this viewpoint lie on the path this instruction describes?

Paper: "11-777 Vision Language Navigation R2R" (external memory, contrastive alignment and DAgger), section
3.2.2 and Figure 4. The instruction's words go through a bidirectional LSTM, ``u~`` (the last states of both
directions); ``u~`` attends over the 36 view features of the viewpoint, ``A_i = f_i^T W_attn u~``,
``a = softmax(A)``, ``f~ = sum_i a_i f_i``; ``[f~; u~]`` goes through a feed-forward network whose last layer
is a softmax over two classes (aligned / not aligned). Its second-to-last layer is the *joint
representation*, which a navigator reads beside its own inputs once the model is pre-trained
(``algo: contrastive``, :mod:`vlndist.algos.contrastive`).

Choices the paper leaves open: the model has its own word embedding (the navigator's encoders are not
shared, so pre-training touches nothing else); the view features carry no orientation (a pair's viewpoint is
seen from no particular heading); the feed-forward network has one hidden layer with ReLU, the joint
representation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence


@dataclass(frozen=True)
class AlignmentConfig:
    """``word_dim``: word embedding; ``hidden``: each direction of the BiLSTM (``u~`` has 2 x hidden values);
    ``joint_dim``: the joint representation (the classifier's hidden layer)."""

    word_dim: int = 64
    hidden: int = 64
    joint_dim: int = 64

    def __post_init__(self):
        for name in ("word_dim", "hidden", "joint_dim"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"alignment {name} must be a positive integer, got {v!r}")


class AlignmentModel(nn.Module):
    def __init__(self, config: AlignmentConfig, vocab_size: int, feature_dim: int):
        super().__init__()
        c = self.config = config
        self.embed = nn.Embedding(vocab_size, c.word_dim, padding_idx=0)
        self.lstm = nn.LSTM(c.word_dim, c.hidden, batch_first=True, bidirectional=True)
        self.attn = nn.Linear(2 * c.hidden, feature_dim, bias=False)  # W_attn u~, then f_i . (W_attn u~)
        self.hidden_layer = nn.Linear(feature_dim + 2 * c.hidden, c.joint_dim)
        self.classify = nn.Linear(c.joint_dim, 2)

    def encode(self, tokens: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """``u~`` (B, 2 hidden): the forward LSTM's state after the last word and the backward one's after
        the first (packed: padding never reaches the LSTM)."""
        lens = lengths.detach().to("cpu", torch.long).clamp(min=1)
        packed = pack_padded_sequence(self.embed(tokens.long()), lens, batch_first=True, enforce_sorted=False)
        _, (h_n, _) = self.lstm(packed)
        return torch.cat([h_n[-2], h_n[-1]], dim=-1)

    def attend(self, u: torch.Tensor, pano: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``f~`` (*, D) and the view weights ``a`` (*, 36) for ``u~`` (*, 2 hidden) and ``pano`` (*, 36, D)."""
        scores = (pano @ self.attn(u).unsqueeze(-1)).squeeze(-1)
        a = torch.softmax(scores, dim=-1)
        return (a.unsqueeze(-2) @ pano).squeeze(-2), a

    def forward(self, u: torch.Tensor, pano: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits (*, 2): [not aligned, aligned], the joint representation (*, joint_dim))."""
        f, _ = self.attend(u, pano)
        joint = torch.relu(self.hidden_layer(torch.cat([f, u], dim=-1)))
        return self.classify(joint), joint
