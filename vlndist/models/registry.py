"""The policies by name: what a config's ``model:`` builds and what a saved policy is rebuilt as."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file

from ..data.errors import DataError
from ..data.tokenizer import Vocabulary
from .avast import AVAST, AVASTConfig
from .core import FORMAT, Policy
from .tree_transformer import TreeTransformer, TreeTransformerConfig

MODELS = {
    "tree_transformer": (TreeTransformer, TreeTransformerConfig),
    "avast": (AVAST, AVASTConfig),
}


def build_policy(name: str, config: dict, vocab_size: int, feature_dim: int) -> Policy:
    """A policy by model name, with its config given as a dict (unknown keys name themselves)."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; expected one of {', '.join(sorted(MODELS))}")
    cls, config_cls = MODELS[name]
    try:
        cfg = config_cls(**config)
    except TypeError as e:
        raise ValueError(f"bad {name} config: {e}") from None
    return cls(cfg, vocab_size, feature_dim)


def load_policy(path: str | Path, registry: dict | None = None) -> tuple[Policy, Vocabulary, dict]:
    """Rebuild a saved policy: (policy, vocabulary, metadata). A missing or corrupt file, a missing or mistyped
    key of ``policy.json`` and a NaN or infinite weight are DataErrors naming the file and the key or tensor;
    weights are read with safetensors (no pickled code runs)."""
    path = Path(path)
    meta_file, weights = path / "policy.json", path / "weights.safetensors"
    try:
        meta = json.loads(meta_file.read_bytes())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(meta_file, f"cannot read the policy description: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DataError(meta_file, f"not a vlndist policy (expected format {FORMAT!r})")
    models = registry or MODELS
    if meta.get("model") not in models:
        raise DataError(meta_file, f"unknown model {meta.get('model')!r}; known: {', '.join(sorted(models))}")
    for key, types, what in (("vocab", dict, "a vocabulary object"), ("config", dict, "an object of model options"),
                             ("feature_dim", int, "a positive integer")):
        if key not in meta:
            raise DataError(meta_file, f"missing key {key!r} ({what})")
        value = meta[key]
        if not isinstance(value, types) or isinstance(value, bool) or (key == "feature_dim" and value < 1):
            raise DataError(meta_file, f"key {key!r} must be {what}, got {value!r:.60}")
    vocab = Vocabulary.from_json(meta["vocab"], f"{meta_file} [vocab]")
    cls, config_cls = models[meta["model"]]
    try:
        config = config_cls(**meta["config"])
    except (TypeError, ValueError) as e:
        raise DataError(meta_file, f"bad model config (key 'config'): {e}") from None
    policy = cls(config, len(vocab), meta["feature_dim"])
    try:
        state = load_file(str(weights))
    except Exception as e:  # safetensors raises its own error types for truncated or foreign files
        raise DataError(weights, f"cannot read the weights: {e}") from None
    for name, tensor in state.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise DataError(weights, f"tensor {name!r} holds NaN or infinite values ({bad} of {tensor.numel()})")
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise DataError(weights, f"weights do not match the model: {str(e).splitlines()[0]}") from None
    return policy, vocab, meta
