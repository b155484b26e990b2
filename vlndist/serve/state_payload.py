"""What a ``/v1/act`` state may hold, checked like a request body before anything replays it.

A state's signature proves who made it, not that it is sound: a deployment's secret can leak, and a bug in a
signer must not become a 500 (or a 30 GiB allocation) here. So the decoded payload of either kind is
validated with pydantic (``extra="forbid"``, strict types, ranges, bounded lengths and ids), then for the
consistency of its parts:

- ``graph`` (a graph the server knows): ``scan``, ``start`` (ids), ``h`` (start heading in [0, 2 pi]), ``tok``
  (the instruction's token ids, each a word of the model's vocabulary, at most its length cap), ``sp``
  (action space), ``ms`` (budget, 1..``MAX_STEPS_CAP``), ``a`` (the actions so far, fewer than ``ms``; each
  is checked against the action mask when it is replayed), ``rs`` (the recurrent state, or None);
- ``robot`` (client features): ``tok``, ``ms``, ``a`` (decisions so far, 1..``ms - 1``), ``nodes`` (the
  trajectory tree: ``[id, parent, depth, heading, elevation]``, the root first with parent -1, every other
  node's parent an earlier node and its depth one more; at most ``a`` nodes), ``nf`` (each node's pooled
  feature, float16 bytes of ``len(nodes) x feature_dim`` values, finite and within the client feature
  bound), ``hist`` (the pointer after each decision: ``a`` entries, the first the root, each a node),
  ``ptr`` (the last of ``hist``), ``pend`` (the move chosen last: ``[id, heading, elevation]``), ``rs``.

Any break is a 422 ``bad_state`` naming the field inside the state (``state.ptr``, ``state.nodes[2]``,
``state.tok[0]``)."""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError

from .errors import ApiError
from .schemas import MAX_STEPS_CAP, Finite, Ident, Space, field_path
from .validation import MAX_FEATURE_ABS, state_tokens

MAX_ACTION = 1 << 16  # an action index past any candidate padding (the replay checks it against the mask)

Steps = Annotated[int, Field(ge=1, le=MAX_STEPS_CAP)]
Token = Annotated[int, Field(ge=1)]  # 0 pads; the vocabulary's size is checked after
NodeIndex = Annotated[int, Field(ge=0, lt=MAX_STEPS_CAP)]
# msgpack has no tuples: these fixed-length records arrive as lists (each item still strictly typed)
Node = Annotated[tuple[Ident, Annotated[int, Field(ge=-1, lt=MAX_STEPS_CAP)], NodeIndex, Finite, Finite], Strict(False)]
Pending = Annotated[tuple[Ident, Finite, Finite], Strict(False)]


class _State(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    tok: list[Token] = Field(min_length=1)
    ms: Steps
    rs: object = None  # checked against the policy's own state by unpacking it


class GraphState(_State):
    k: Literal["graph"]
    scan: Ident
    start: Ident
    h: float = Field(ge=0.0, le=math.tau, allow_inf_nan=False)
    sp: Space
    a: list[Annotated[int, Field(ge=0, lt=MAX_ACTION)]] = Field(max_length=MAX_STEPS_CAP - 1)


class RobotState(_State):
    k: Literal["robot"]
    a: int = Field(ge=1, lt=MAX_STEPS_CAP)
    ptr: NodeIndex
    hist: list[NodeIndex] = Field(min_length=1, max_length=MAX_STEPS_CAP)
    nodes: list[Node] = Field(min_length=1, max_length=MAX_STEPS_CAP)
    nf: bytes
    pend: Pending


def bad_state(field: str, message: str) -> ApiError:
    """A 422 ``bad_state`` about ``field`` of the state payload (``ptr`` -> ``state.ptr``)."""
    name = f"state.{field}" if field else "state"
    return ApiError(422, "bad_state", f"{name}: {message}", name)


def _check_tokens(tok: list, vocab) -> None:
    if len(tok) > vocab.max_length:
        raise bad_state("tok", f"{len(tok)} token ids, the model reads at most {vocab.max_length}")
    for i, t in enumerate(tok):
        if t >= len(vocab):
            raise bad_state(f"tok[{i}]", f"token id {t} is not in the model's vocabulary of {len(vocab)}")


def _check_graph(s: GraphState) -> None:
    if len(s.a) >= s.ms:
        raise bad_state("a", f"{len(s.a)} decisions: a state of budget ms={s.ms} holds at most {s.ms - 1}")


def _check_robot(s: RobotState, feature_dim: int) -> None:
    if s.a >= s.ms:
        raise bad_state("a", f"{s.a} decisions: a state of budget ms={s.ms} holds at most {s.ms - 1}")
    if len(s.hist) != s.a:
        raise bad_state("hist", f"{len(s.hist)} entries, expected one per decision ({s.a})")
    if len(s.nodes) > s.a:
        raise bad_state("nodes", f"{len(s.nodes)} nodes after {s.a} decisions (at most one new node a decision)")
    for i, (_, parent, depth, _, _) in enumerate(s.nodes):
        if i == 0 and (parent != -1 or depth != 0):
            raise bad_state("nodes[0]", "the root must have parent -1 and depth 0")
        if i and not 0 <= parent < i:
            raise bad_state(f"nodes[{i}]", f"parent {parent} is not an earlier node")
        if i and depth != s.nodes[parent][2] + 1:
            raise bad_state(f"nodes[{i}]", f"depth {depth} is not its parent's depth + 1")
    n = len(s.nodes)
    for i, h in enumerate(s.hist):
        if h >= n or (i == 0 and h != 0):
            raise bad_state(f"hist[{i}]", f"{h} is not a node of the tree ({n} nodes, the first the root)")
    if s.ptr != s.hist[-1]:
        raise bad_state("ptr", f"{s.ptr} is not the last pointer of hist ({s.hist[-1]})")
    if len(s.nf) != n * feature_dim * 2:
        raise bad_state("nf", f"{len(s.nf)} bytes, expected {n} nodes x {feature_dim} float16 values")
    nf = np.frombuffer(s.nf, dtype=np.float16)
    if not np.isfinite(nf).all() or np.abs(nf).max(initial=0) > MAX_FEATURE_ABS:
        raise bad_state("nf", f"node features must be finite and within [-{MAX_FEATURE_ABS:.0f}, {MAX_FEATURE_ABS:.0f}]")


def check_state(payload: dict, vocab, feature_dim: int, unpack) -> dict:
    """``payload`` (a decoded, verified state) when it is sound; a 422 ``bad_state`` naming the field
    otherwise. ``unpack(rs, tokens)``: the policy's check of a recurrent state (ValueError when it does not
    fit); the token ids are the instruction's, as :func:`vlndist.serve.validation.state_tokens` builds them."""
    kind = payload.get("k")
    model = GraphState if kind == "graph" else RobotState if kind == "robot" else None
    if model is None:
        raise bad_state("k", f"unknown kind {str(kind)[:40]!r} (expected 'graph' or 'robot')")
    try:
        s = model.model_validate(payload)
    except ValidationError as e:
        first = e.errors(include_url=False, include_input=False)[0]
        raise bad_state(field_path(first["loc"]) if first["loc"] else "", first["msg"]) from None
    _check_tokens(s.tok, vocab)
    if isinstance(s, GraphState):
        _check_graph(s)
    else:
        _check_robot(s, feature_dim)
    try:
        unpack(s.rs, state_tokens(vocab, s.tok))
    except (KeyError, TypeError, ValueError) as e:
        raise bad_state("rs", str(e)) from None
    return payload
