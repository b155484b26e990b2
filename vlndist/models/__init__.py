"""Policies behind one interface (:mod:`vlndist.models.core`): Tree-Transformer (with the sequential
baseline as its ``history="sequence"`` mode) and AVAST (``tracker="ast"`` or ``"avast"``)."""

from .avast import AVAST, AVASTConfig
from .core import Language, Policy, StepOutput, load_policy
from .inputs import InputBuilder, StepInputs, stack_observations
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


__all__ = ["AVAST", "AVASTConfig", "InputBuilder", "Language", "MODELS", "Policy", "StepInputs", "StepOutput",
           "TreeTransformer", "TreeTransformerConfig", "build_policy", "load_policy", "stack_observations"]
