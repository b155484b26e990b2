"""Policies behind one interface (:mod:`vlndist.models.core`): Tree-Transformer (with the sequential
baseline as its ``history="sequence"`` mode) and AVAST (``tracker="ast"`` or ``"avast"``); built and loaded
by name through :mod:`vlndist.models.registry`."""

from .avast import AVAST, AVASTConfig
from .core import Language, Policy, StepOutput
from .inputs import InputBuilder, StepInputs, stack_observations
from .registry import MODELS, build_policy, load_policy
from .tree_transformer import TreeTransformer, TreeTransformerConfig

__all__ = ["AVAST", "AVASTConfig", "InputBuilder", "Language", "MODELS", "Policy", "StepInputs", "StepOutput",
           "TreeTransformer", "TreeTransformerConfig", "build_policy", "load_policy", "stack_observations"]
