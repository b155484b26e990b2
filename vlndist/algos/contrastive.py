"""Contrastive alignment pre-training (``algo: contrastive``): the policy's alignment model learns whether a
viewpoint lies on the path an instruction describes.

Paper: "11-777 Vision Language Navigation R2R" (external memory, contrastive alignment and DAgger), section
3.2.1: "For each instruction, we sample a positive viewpoint which is on the correct trajectory. And we
sample a negative viewpoint randomly in the current scan", and later only "wrong viewpoints which are 2
meters away from the correct trajectory" (close ones look alike and the agent can recover from them). The
model (:class:`vlndist.models.alignment.AlignmentModel`) predicts the pair's class by a softmax over two
neurons; the loss is the mean cross-entropy over the batch's pairs:

    L = -(1 / 2B) sum_b [ log p(aligned | u_b, f(pos_b)) + log p(not aligned | u_b, f(neg_b)) ].

Self-supervised: the instructions are those of the batch's episodes (the teacher's rollouts, so a phase needs
no labels beyond the gold paths); one positive and one negative per instruction per update. "2 m from the
path" is the straight-line distance from a viewpoint to the nearest viewpoint of the gold path (closeness is
what makes two panoramas look alike; geodesic distance would call a viewpoint behind a wall far). A scan
with no viewpoint that far gives that instruction no negative. Only the alignment model's parameters get
gradients: the navigator's stay as they are.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .base import Algorithm

MIN_NEGATIVE_DISTANCE_M = 2.0


def path_distance(positions: np.ndarray, path: np.ndarray) -> np.ndarray:
    """(V,) straight-line metres from each of ``positions`` (V, 3) to the nearest of the viewpoints ``path``."""
    d = np.linalg.norm(positions[:, None, :] - positions[np.asarray(path)][None, :, :], axis=-1)
    return d.min(axis=1)


def sample_pairs(world, paths: list, rng: np.random.Generator,
                 min_distance: float = MIN_NEGATIVE_DISTANCE_M) -> tuple[np.ndarray, np.ndarray]:
    """One positive and one negative viewpoint (global indices of ``world``) per gold path in ``paths``
    (arrays of global indices): the positive a uniform draw from the path, the negative a uniform draw from the
    included viewpoints of the same scan at least ``min_distance`` metres from every path viewpoint (-1 where
    the scan has none)."""
    pos, neg = np.empty(len(paths), np.int64), np.full(len(paths), -1, np.int64)
    for i, path in enumerate(paths):
        path = np.asarray(path, dtype=np.int64)
        pos[i] = path[rng.integers(len(path))]
        k = int(world.vp_scan[path[0]])
        lo = int(world.offset[k])
        scan = world.scans[k]
        far = scan.included.astype(bool) & (path_distance(scan.positions, path - lo) >= min_distance)
        choices = np.flatnonzero(far)
        if len(choices):
            neg[i] = lo + choices[rng.integers(len(choices))]
    return pos, neg


def alignment_logits(policy, tokens: torch.Tensor, panos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The policy's alignment model on instructions ``tokens`` (B, L) and panoramas ``panos`` (B, 36, D):
    (logits (B, 2), joint representations (B, joint_dim))."""
    u = policy.alignment.encode(tokens, (tokens != 0).sum(1).clamp(min=1))
    return policy.alignment(u, panos)


class Contrastive(Algorithm):
    """Pre-trains ``policy.alignment`` (a policy built with ``alignment: true``) on the batch's instructions."""

    name = "contrastive"
    rollout_mode = "teacher"

    def __init__(self, policy, config=None, device="cpu"):
        super().__init__(policy, config, device)
        if getattr(policy, "alignment", None) is None:
            raise ValueError("algo contrastive needs a policy with an alignment model (model avast with "
                             "model_config.alignment: true)")
        self.seed = int(getattr(config, "seed", 0) or 0)
        self.calls = 0

    @classmethod
    def rollout_beta(cls, phase, update: int) -> float:
        return 1.0

    def with_auxiliaries(self, **options) -> bool:
        return False

    def loss(self, batch, out, policy, **options):
        env, builder = batch.env, batch.builder
        rng = np.random.default_rng([self.seed, self.calls])
        self.calls += 1
        eps = np.array([r.episode for r in batch.records])
        paths = [env.ep_gold[e, : env.ep_len[e]] for e in eps]
        pos, neg = sample_pairs(env.world, paths, rng)
        has = neg >= 0
        vps = np.concatenate([pos, neg[has]])
        panos = torch.from_numpy(np.asarray(builder.array[builder.rows[vps]], dtype=np.float32)).to(batch.device)
        rows = torch.from_numpy(np.concatenate([np.arange(len(pos)), np.flatnonzero(has)])).to(batch.device)
        target = torch.cat([torch.ones(len(pos)), torch.zeros(int(has.sum()))]).long().to(batch.device)
        logits, _ = alignment_logits(policy, batch.tokens[rows], panos)
        loss = F.cross_entropy(logits.float(), target)
        with torch.no_grad():
            right = logits.argmax(-1) == target
            stats = {"contrastive_loss": loss.detach(), "contrastive_accuracy": right.float().mean(),
                     "contrastive_accuracy_positive": right[target == 1].float().mean(),
                     "contrastive_accuracy_negative": right[target == 0].float().mean() if has.any() else 0.0}
        return loss, stats

    def state_dict(self) -> dict:
        return {"calls": self.calls}

    def load_state_dict(self, state: dict) -> None:
        self.calls = int(state.get("calls", 0))
