"""Environment options, validated in one place (a bad value names the option and what it accepts)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

ACTION_SPACES = ("tree", "panoramic")
CANDIDATE_ORDERS = ("nearest_view", "avast")
REWARDS = ("tree_ndtw", "distance", "ndtw", "combined")
DEFAULT_MAX_CANDIDATES = {"tree": 32, "panoramic": 14}


@dataclass(frozen=True)
class EnvConfig:
    """``action_space``: ``tree`` (the tree paper's tree-based action space) or ``panoramic``;
    ``tree_k``: dynamic filtering, the k most recent ancestors allowed as via-nodes (int or ``"all"``);
    ``candidate_order``: ``nearest_view`` (STOP last) or ``avast`` (STOP first);
    ``reward``: ``tree_ndtw``, ``distance``, ``ndtw`` or ``combined``;
    ``max_steps``: the decision budget; ``max_candidates``: padding (None: 32 tree, 14 panoramic);
    ``forced_errors`` / ``forced_return``: the tree paper's forced error-and-correction protocol;
    ``forced_heading``: the agent's heading after the forced return: ``reverse`` (as the walk back leaves it,
    facing away from the detour: the protocol) or ``start`` (the episode's start heading again: a diagnostic
    that separates what the detour's history does from what the turned-round heading does);
    ``shuffle``: episode order; ``seed``: episode order and forced-error choices;
    ``full_metrics``: also CLS and the analyses at episode end (slower; the fast path has the rest)."""

    action_space: str = "tree"
    tree_k: int | str = 5
    candidate_order: str = "nearest_view"
    reward: str = "tree_ndtw"
    max_steps: int = 15
    max_candidates: int | None = None
    forced_errors: int = 0
    forced_return: bool = True
    forced_heading: str = "reverse"
    shuffle: bool = False
    seed: int = 0
    full_metrics: bool = False

    def __post_init__(self) -> None:
        def bad(name, expected):
            raise ValueError(f"env option {name}={getattr(self, name)!r} is invalid: expected {expected}")

        if self.action_space not in ACTION_SPACES:
            bad("action_space", " or ".join(ACTION_SPACES))
        if self.candidate_order not in CANDIDATE_ORDERS:
            bad("candidate_order", " or ".join(CANDIDATE_ORDERS))
        if self.reward not in REWARDS:
            bad("reward", ", ".join(REWARDS))
        if not (self.tree_k == "all" or (isinstance(self.tree_k, int) and not isinstance(self.tree_k, bool)
                                         and self.tree_k >= 0)):
            bad("tree_k", "a non-negative int or 'all'")
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            bad("max_steps", "an int >= 1")
        if self.max_candidates is not None and (not isinstance(self.max_candidates, int) or self.max_candidates < 2):
            bad("max_candidates", "an int >= 2 or None")
        if not isinstance(self.forced_errors, int) or self.forced_errors < 0:
            bad("forced_errors", "an int >= 0")
        if self.forced_heading not in ("reverse", "start"):
            bad("forced_heading", "reverse or start")
        if self.forced_heading == "start" and not self.forced_return:
            bad("forced_heading", "reverse when forced_return is False (start sets the heading after the return)")

    @property
    def candidates(self) -> int:
        return self.max_candidates or DEFAULT_MAX_CANDIDATES[self.action_space]

    @classmethod
    def from_kwargs(cls, **kwargs) -> "EnvConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise ValueError(f"unknown env option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**kwargs)

    def replace(self, **kwargs) -> "EnvConfig":
        return replace(self, **kwargs)
