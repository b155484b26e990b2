"""The batched policy forward behind every decision.

A batch of :class:`Decision` rows (each one observation, one instruction, one recurrent state) runs as
**one** policy forward (:class:`BatchForward`): the rows' inputs are padded to common candidate / tree /
history sizes (:func:`concat_inputs`), instructions come from an LRU cache of encoded rows (encoded in one
batched call when missing), recurrent states are stacked. This is what ``@serve.batch`` and the in-process
batcher feed. :func:`pack_state` / :func:`unpack_state` carry a row's recurrent state in the ``/v1/act``
state; :func:`scores_and_probabilities` turns a row's logits into what the answers report.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, fields

import numpy as np
import torch

from ..models import InputBuilder, Language, StepInputs
from ..models.inputs import candidate_width

MAX_STATE_ABS = 1e6  # a recurrent state value past this is not one the policy made (LSTM cells grow by < 1 a step)

# StepInputs fields with a padded dim 1 (candidates, tree nodes, history) and their pad values
_PAD = {"cand_feat": 0.0, "cand_angle": 0.0, "cand_mask": False, "stop_mask": False, "cand_node": 0,
        "node_feat": 0.0, "node_angle": 0.0, "node_heading": 0.0, "tree_parent": -1, "tree_depth": 0, "node_mask": False,
        "history": 0, "history_mask": False}


@dataclass
class Decision:
    """One row of a batched forward: ``inputs`` (lead (1,)), or the env observation ``obs`` (lead (1,)) they
    are built from inside the batch (rows with observations of one shape share one InputBuilder call);
    ``tokens`` (vocab.max_length,) ids and the row's recurrent state (``None``: the policy's initial state)."""

    inputs: StepInputs | None
    tokens: np.ndarray
    state: object = None
    obs: dict | None = None


@dataclass
class DecisionResult:
    logits: np.ndarray  # (C,) this row's own candidates (masked entries -inf)
    state: object


def concat_inputs(rows: list[StepInputs]) -> StepInputs:
    """Rows (each lead (1,)) -> one batch, padding candidates, tree nodes and history to the widest row."""
    out = {}
    for f in fields(StepInputs):
        ts = [getattr(r, f.name) for r in rows]
        if f.name not in _PAD or len({t.shape[1] for t in ts}) == 1:
            out[f.name] = torch.cat(ts, 0)
            continue
        width = max(t.shape[1] for t in ts)
        full = torch.full((len(ts), width) + tuple(ts[0].shape[2:]), _PAD[f.name], dtype=ts[0].dtype)
        for i, t in enumerate(ts):
            full[i, : t.shape[1]] = t[0]
        out[f.name] = full
    return StepInputs(**out)


def _cat_state(states: list):
    first = states[0]
    if first is None:
        return None
    if isinstance(first, torch.Tensor):
        return torch.cat(states, 0)
    if isinstance(first, (tuple, list)):
        return type(first)(_cat_state([s[i] for s in states]) for i in range(len(first)))
    if isinstance(first, dict):
        return {k: _cat_state([s[k] for s in states]) for k in first}
    raise TypeError(f"cannot batch recurrent state of type {type(first).__name__}")


def _row_state(state, i: int):
    if state is None:
        return None
    if isinstance(state, torch.Tensor):
        return state[i:i + 1].clone()
    if isinstance(state, (tuple, list)):
        return type(state)(_row_state(s, i) for s in state)
    return {k: _row_state(v, i) for k, v in state.items()}


def _pad_language(lang: Language, width: int) -> Language:
    """One cached row (lead 1) padded along the word axis to ``width``: zeros, mask False; ``extra``
    tensors of shape (1, words, ...) (at least 3 dims, dim 1 the row's word axis) are padded the same way."""
    n = lang.tokens.shape[1]
    if n == width:
        return lang

    def pad(t: torch.Tensor, value=0, min_dim: int = 3) -> torch.Tensor:
        if t.dim() < min_dim or t.shape[1] != n:
            return t
        return torch.cat([t, torch.full((t.shape[0], width - n, *t.shape[2:]), value, dtype=t.dtype)], 1)
    return Language(pad(lang.tokens), pad(lang.mask, False, 2), lang.summary, {k: pad(v) for k, v in lang.extra.items()})


def pack_state(state):
    """A row's recurrent state -> msgpack-able (tensors as float32 bytes with their shape)."""
    if state is None:
        return None
    if isinstance(state, torch.Tensor):
        return {"shape": list(state.shape), "f32": state.detach().to(torch.float32).contiguous().numpy().tobytes()}
    if isinstance(state, (tuple, list)):
        return [pack_state(s) for s in state]
    return {"dict": {k: pack_state(v) for k, v in state.items()}}


def unpack_state(obj, template):
    """Inverse of :func:`pack_state`, checked against the policy's initial state (structure, shapes)."""
    if template is None:
        if obj is not None:
            raise ValueError("recurrent state given for a stateless model")
        return None
    if isinstance(template, torch.Tensor):
        if not isinstance(obj, dict) or list(obj.get("shape", ())) != list(template.shape):
            raise ValueError("recurrent state has the wrong shape")
        if not isinstance(obj.get("f32"), bytes):
            raise ValueError("recurrent state values are not float32 bytes")
        arr = np.frombuffer(obj["f32"], dtype=np.float32)
        if arr.size != template.numel():
            raise ValueError("recurrent state has the wrong size")
        if not np.isfinite(arr).all() or np.abs(arr).max(initial=0.0) > MAX_STATE_ABS:
            raise ValueError(f"recurrent state holds NaN, infinite or out-of-range values (|x| > {MAX_STATE_ABS:g})")
        return torch.from_numpy(arr.reshape(template.shape).copy()).to(template.dtype)
    if isinstance(template, (tuple, list)):
        if not isinstance(obj, list) or len(obj) != len(template):
            raise ValueError("recurrent state has the wrong structure")
        return type(template)(unpack_state(o, t) for o, t in zip(obj, template))
    if not isinstance(obj, dict) or set(obj.get("dict", {})) != set(template):
        raise ValueError("recurrent state has the wrong keys")
    return {k: unpack_state(obj["dict"][k], v) for k, v in template.items()}


def softmax(x: np.ndarray) -> np.ndarray:
    z = np.exp(x - x.max())
    return z / z.sum()


def scores_and_probabilities(logits) -> tuple[list, list[float]]:
    """The reported score and probability of each candidate, from the policy's logits of the valid candidates:
    a float64 softmax over the finite ones. A candidate the policy rules out (-inf, as a vetoed STOP) gets
    probability 0 and score None. NaN or +inf, or no finite logit at all, is a fault of the policy: a
    RuntimeError (a 500), never a made-up distribution in a 200."""
    x = np.asarray(logits, dtype=np.float64)
    ok = np.isfinite(x)
    if np.isnan(x).any() or np.isposinf(x).any() or not ok.any():
        raise RuntimeError(f"the policy's logits are not usable (NaN, +inf or none finite): {x.tolist()[:16]}")
    probs = np.zeros_like(x)
    z = np.exp(x[ok] - x[ok].max())
    probs[ok] = z / z.sum()
    return [v if f else None for v, f in zip(x.tolist(), ok.tolist())], probs.tolist()


class BatchForward:
    """The policy in eval mode, the InputBuilder of the served graph and an LRU of encoded instructions
    (``language_cache`` rows); calls are serialised by one lock, so any thread may call it."""

    def __init__(self, policy, inputs: InputBuilder, language_cache: int = 4096):
        self.policy, self.inputs = policy, inputs
        self._lock = threading.Lock()
        self._lang: OrderedDict[bytes, Language] = OrderedDict()
        self._lang_cap = int(language_cache)

    def __call__(self, items: list[Decision]) -> list[DecisionResult]:
        """One policy forward for every row (rows may mix scans, spaces and clients)."""
        with self._lock, torch.inference_mode():
            lang = self._language([it.tokens for it in items])
            states = [it.state if it.state is not None else self.policy.initial_state(lang.select(slice(i, i + 1)))
                      for i, it in enumerate(items)]
            out = self.policy.act(lang, _cat_state(states), self._batch_inputs(items), only_logits=True)
            logits = out.logits.float().numpy()
            width = [it.inputs.cand_mask.shape[1] if it.inputs is not None else candidate_width(it.obs["action_mask"])
                     for it in items]
            return [DecisionResult(logits[i, : width[i]].copy(), _row_state(out.state, i)) for i in range(len(items))]

    def unpack_state(self, packed, tokens: np.ndarray):
        """A packed recurrent state (None: the initial one) for the instruction ``tokens``; ValueError when
        it does not fit the policy's state for that instruction."""
        if packed is None:
            return None
        with self._lock, torch.inference_mode():
            template = self.policy.initial_state(self._language([tokens]))
        return unpack_state(packed, template)

    def _language(self, token_rows: list[np.ndarray]) -> Language:
        keys = [t.tobytes() for t in token_rows]
        missing = list(dict.fromkeys(k for k in keys if k not in self._lang))
        if missing:
            rows = {k: t for k, t in zip(keys, token_rows)}
            tokens = torch.from_numpy(np.stack([rows[k] for k in missing]).astype(np.int64))
            enc = self.policy.encode_language(tokens, (tokens != 0).sum(1).clamp(min=1))
            for j, k in enumerate(missing):
                r = enc.select(slice(j, j + 1))
                self._lang[k] = Language(r.tokens.clone(), r.mask.clone(), r.summary.clone(),
                                         {n: v.clone() for n, v in r.extra.items()})
        for k in keys:
            self._lang.move_to_end(k)
        langs = [self._lang[k] for k in keys]
        while len(self._lang) > self._lang_cap:
            self._lang.popitem(last=False)
        width = max(x.tokens.shape[1] for x in langs)
        if any(x.tokens.shape[1] != width for x in langs):
            # rows encoded in different batches can have different (batch-trimmed) lengths: pad them to the
            # widest with masked-out positions (a mismatch here was a 500 under concurrent /v1/act load)
            langs = [_pad_language(x, width) for x in langs]
        return Language(torch.cat([x.tokens for x in langs]), torch.cat([x.mask for x in langs]),
                        torch.cat([x.summary for x in langs]),
                        {n: torch.cat([x.extra[n] for x in langs]) for n in langs[0].extra})

    def _batch_inputs(self, items: list[Decision]) -> StepInputs:
        """The batch's StepInputs in item order: rows given as observations are built together, one
        InputBuilder call per observation shape (per action space and max_steps)."""
        groups: dict = {}
        for i, it in enumerate(items):
            key = None if it.obs is None else tuple((k, np.shape(v)) for k, v in it.obs.items())
            groups.setdefault(key, []).append(i)
        if len(groups) == 1 and None not in groups:
            return self.inputs({k: np.concatenate([it.obs[k] for it in items]) for k in items[0].obs})
        rows: list = [None] * len(items)
        for key, idx in groups.items():
            if key is None:
                for i in idx:
                    rows[i] = items[i].inputs
                continue
            x = self.inputs({k: np.concatenate([items[i].obs[k] for i in idx]) for k in items[idx[0]].obs})
            for j, i in enumerate(idx):
                rows[i] = x.select(slice(j, j + 1))
        return concat_inputs(rows)
