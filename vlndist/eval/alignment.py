"""Analyses of the contrastive joint representation (a policy built with ``alignment: true``).

Paper: "11-777 Vision Language Navigation R2R" (external memory, contrastive alignment and DAgger), section
5.3.1: Table 4 (the classifier's accuracy on aligned and misaligned viewpoint-instruction pairs), Table 5
(cosine similarity of the joint embedding between the current viewpoint and the next viewpoint of a correct
or a wrong move) and Figure 9 (the joint embeddings of the two kinds of pairs, here a PCA picture).

- :func:`pair_accuracy`: one positive (on the gold path) and one negative (same scan, at least 2 m from the
  path) per instruction of a split, drawn by :func:`vlndist.algos.contrastive.sample_pairs` from ``seed``;
  accuracy over positives, negatives and all pairs, and the joint embeddings (for the picture).
- :func:`next_step_similarity`: along each gold path, at every viewpoint but the last, the cosine similarity
  of the joint embedding (the instruction with the current viewpoint's panorama) with that of the next
  viewpoint on the path (the correct move) and, averaged, with those of the other neighbours (wrong moves).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..algos.contrastive import alignment_logits, sample_pairs
from ..data import DataDir
from ..data.features import open_features
from ..env.world import World
from ..models import InputBuilder


class _Pairs:
    """A split's instructions, their gold paths (global indices) and the features of the policy's run."""

    def __init__(self, policy, vocab, data_dir, split: str, feature_options=None, limit: int = 0):
        if getattr(policy, "alignment", None) is None:
            raise ValueError("the policy has no alignment model (model_config.alignment: true)")
        data = DataDir(data_dir)
        episodes = [e for e in data.episodes(split) if e.distance is not None]
        if not episodes:
            raise ValueError(f"split {split} has no gold paths to pair instructions with")
        episodes = episodes[:limit] if limit else episodes
        self.world = World.from_data(data, sorted({e.scan for e in episodes}))
        self.builder = InputBuilder(self.world, open_features(data.root, feature_options))
        self.paths = [np.array([self.world.global_index(e.scan, v) for v in e.path]) for e in episodes]
        self.tokens = vocab.encode_batch([e.instruction for e in episodes])[0]
        self.policy = policy.eval()

    def panos(self, vps: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(self.builder.array[self.builder.rows[vps]], dtype=np.float32))

    def classify(self, rows: np.ndarray, vps: np.ndarray, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """(P(aligned) (n,), joint (n, J)) of instruction ``rows[i]`` with viewpoint ``vps[i]``."""
        probs, joints = [], []
        with torch.inference_mode():
            for i in range(0, len(rows), batch):
                r, v = rows[i: i + batch], vps[i: i + batch]
                tokens = torch.from_numpy(self.tokens[r]).long()
                tokens = tokens[:, : max(1, int((tokens != 0).sum(1).max()))]
                logits, joint = alignment_logits(self.policy, tokens, self.panos(v))
                probs.append(torch.softmax(logits.float(), -1)[:, 1].numpy())
                joints.append(joint.float().numpy())
        return np.concatenate(probs), np.concatenate(joints)


def pair_accuracy(policy, vocab, data_dir, split: str, feature_options=None, seed: int = 0, limit: int = 0) -> dict:
    """Table 4 on ``split``: ``{"positive", "negative", "all"}`` accuracies (P(aligned) > 0.5 is a positive
    prediction), ``n_positive`` / ``n_negative``, and ``joint`` / ``label`` (the embeddings of every pair and
    1 / 0) for :func:`pair_picture`."""
    p = _Pairs(policy, vocab, data_dir, split, feature_options, limit)
    pos, neg = sample_pairs(p.world, p.paths, np.random.default_rng(seed))
    has = neg >= 0
    rows = np.concatenate([np.arange(len(pos)), np.flatnonzero(has)])
    label = np.concatenate([np.ones(len(pos)), np.zeros(int(has.sum()))])
    prob, joint = p.classify(rows, np.concatenate([pos, neg[has]]))
    right = (prob > 0.5) == (label == 1)
    return {"positive": float(right[label == 1].mean()), "negative": float(right[label == 0].mean()) if has.any()
            else float("nan"), "all": float(right.mean()), "n_positive": int(len(pos)), "n_negative": int(has.sum()),
            "joint": joint, "label": label}


def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    return (a * b).sum(-1) / np.maximum(na * nb, 1e-12)


def next_step_similarity(policy, vocab, data_dir, split: str, feature_options=None, limit: int = 0) -> dict:
    """Table 5 on ``split``: mean cosine similarity of the current viewpoint's joint embedding with the next
    gold viewpoint's (``correct``) and with the other neighbours' (``wrong``, each step's mean), over the
    steps of every gold path that have a wrong move; ``steps``: how many."""
    p = _Pairs(policy, vocab, data_dir, split, feature_options, limit)
    w = p.world
    rows, cur, nxt, wrong_rows, wrong_vps, wrong_step = [], [], [], [], [], []
    for i, path in enumerate(p.paths):
        for t in range(len(path) - 1):
            others = [int(n) for n in w.nbr[path[t]] if n >= 0 and n != path[t + 1]]
            if not others:
                continue
            step = len(cur)
            rows.append(i), cur.append(path[t]), nxt.append(path[t + 1])
            wrong_rows += [i] * len(others)
            wrong_vps += others
            wrong_step += [step] * len(others)
    if not cur:
        raise ValueError(f"split {split}: no path step has a wrong move to compare with")
    rows, wrong_rows, wrong_step = np.array(rows), np.array(wrong_rows), np.array(wrong_step)
    _, j_cur = p.classify(rows, np.array(cur))
    _, j_next = p.classify(rows, np.array(nxt))
    _, j_wrong = p.classify(wrong_rows, np.array(wrong_vps))
    correct = _cosine(j_cur, j_next)
    sims = _cosine(j_cur[wrong_step], j_wrong)
    wrong = np.bincount(wrong_step, sims, len(cur)) / np.bincount(wrong_step, minlength=len(cur))
    return {"correct": float(correct.mean()), "wrong": float(wrong.mean()), "steps": int(len(cur)),
            "correct_higher": float((correct > wrong).mean())}


def pair_picture(path: Path, joint: np.ndarray, label: np.ndarray, title: str = "") -> Path:
    """Figure 9 as a PCA picture: the joint embeddings of aligned (1) and misaligned (0) pairs on their first
    two principal components."""
    from .. import plots

    x = joint - joint.mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    xy = x @ vt[:2].T if vt.shape[0] >= 2 else np.c_[x @ vt[:1].T, np.zeros(len(x))]
    return plots.pair_scatter(Path(path), xy, label, title or "joint representation of viewpoint-instruction pairs")
