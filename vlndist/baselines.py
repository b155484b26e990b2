"""Reference agents that need no training: the floors and ceiling a learned policy is judged against.

- ``shortest``: walks the shortest path from the start to the goal (uses the goal: an upper bound, SR = 1).
- ``random``: at every decision picks uniformly among the neighbours and STOP (at most ``max_steps``
  decisions; a truncated walk stops where it stands).
- ``rules``: a rule-based instruction follower. It reads direction words in order (left, right, slight
  left/right, around, straight) and turns each into a heading change for one move, then keeps going as
  straight as the graph allows; it stops once the landmark named after the last "stop"/"wait" word fills
  enough of some view, as seen through the ``objects`` FeatureStore (the same inputs a policy gets).
  It is the floor that shows a learned policy's score means learning.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .data import DataDir, Episode, Scan
from .data.features import FeatureStore, object_tokens, token_bucket
from .data.tokenizer import tokenize

Agent = Callable[[Episode, Scan, np.random.Generator], list[int]]
MAX_STEPS = 15


def shortest_agent(episode: Episode, scan: Scan, rng: np.random.Generator) -> list[int]:
    start, goal = scan.index[episode.path[0]], scan.index[episode.path[-1]]
    return scan.shortest_path(start, goal) or [start]


def random_agent(episode: Episode, scan: Scan, rng: np.random.Generator, max_steps: int = MAX_STEPS) -> list[int]:
    walk = [scan.index[episode.start]]
    for _ in range(max_steps):
        nbrs = scan.neighbours(walk[-1])
        choice = int(rng.integers(len(nbrs) + 1))
        if choice == len(nbrs):
            break
        walk.append(int(nbrs[choice]))
    return walk


_TURNS = {"left": -math.pi / 2, "right": math.pi / 2}
_SLIGHT = {"slight", "slightly", "bear", "veer"}
_AROUND = {"around", "u"}
_STRAIGHT = {"straight", "forward", "ahead", "continue"}
_STOP_WORDS = {"stop", "wait", "halt", "stand"}
_FILLER = set("""a an the at by next to in of on near beside front your you and it its with this that there
here just right left between inside outside facing face end is are be when once then get reach up
near beside""".split())


def parse_instruction(text: str) -> tuple[list[float], list[str]]:
    """Heading changes in the order the instruction names them, and the stop-landmark tokens."""
    toks = tokenize(text)
    turns: list[float] = []
    for i, t in enumerate(toks):
        prev = toks[i - 1] if i else ""
        if t in _TURNS:
            turns.append(_TURNS[t] / (2 if prev in _SLIGHT else 1))
        elif t in _AROUND and prev in {"turn", "-"}:
            turns.append(math.pi)
        elif t in _STRAIGHT:
            turns.append(0.0)
    stops = [i for i, t in enumerate(toks) if t in _STOP_WORDS]
    tail = toks[stops[-1] + 1:] if stops else toks[-6:]
    landmark = [t for t in tail if t.isalpha() and t not in _FILLER]
    return turns, landmark


class RuleFollower:
    """The ``rules`` agent (see module docstring); ``threshold`` is the box-area fraction of one view at
    which the landmark counts as reached."""

    def __init__(self, features: FeatureStore, threshold: float = 0.2, max_steps: int = MAX_STEPS,
                 room_prefix: str = "token"):
        if features.backend != "objects":
            raise ValueError("the rule follower reads object features (FeatureStore back-end 'objects')")
        self.features, self.threshold, self.max_steps = features, threshold, max_steps
        self.room_prefix = room_prefix

    def landmark_score(self, scan: Scan, vp: int, buckets: list[int]) -> float:
        if not buckets or (scan.name, scan.viewpoint_ids[vp]) not in self.features:
            return 0.0
        feats = self.features.gather(scan, [vp])[0]
        return float(feats[:, buckets].max())

    def __call__(self, episode: Episode, scan: Scan, rng: np.random.Generator) -> list[int]:
        turns, landmark = parse_instruction(episode.instruction)
        dim = self.features.dim
        buckets = sorted({token_bucket(t, dim) for w in landmark for t in object_tokens(w, self.room_prefix)})
        walk = [scan.index[episode.start]]
        heading = episode.heading
        for step in range(self.max_steps):
            here = walk[-1]
            lo, hi = scan.nbr_ptr[here], scan.nbr_ptr[here + 1]
            if hi == lo:
                break
            desired = heading + (turns[step] if step < len(turns) else 0.0)
            off = np.abs((scan.nbr_heading[lo:hi] - desired + math.pi) % (2 * math.pi) - math.pi)
            nbrs = scan.nbr_idx[lo:hi]
            if len(walk) > 1 and len(nbrs) > 1:
                off = np.where(nbrs == walk[-2], np.inf, off)  # do not walk straight back
            k = int(np.argmin(off))
            walk.append(int(nbrs[k]))
            heading = float(scan.nbr_heading[lo + k])
            if self.landmark_score(scan, walk[-1], buckets) >= self.threshold:
                break
        return walk


def run_agent(data: DataDir, split: str, agent: Agent, seed: int = 0, limit: int | None = None) -> dict[str, list[int]]:
    """instr_id -> walk (viewpoint indices) of an agent over a split, in file order, seeded."""
    rng = np.random.default_rng(seed)
    out = {}
    for ep in data.episodes(split)[:limit]:
        out[ep.instr_id] = agent(ep, data.scan(ep.scan), rng)
    return out


def make_agent(name: str, data: DataDir) -> Agent:
    if name == "shortest":
        return shortest_agent
    if name == "random":
        return random_agent
    if name == "rules":
        return RuleFollower(FeatureStore.open(data.root, "objects"))
    raise ValueError(f"unknown baseline agent {name!r}; expected shortest, random or rules")
