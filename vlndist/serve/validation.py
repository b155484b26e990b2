"""Checks of what a request carries beyond its schema (:mod:`.schemas` checks types and sizes): the
instruction against the model's vocabulary, the token ids a state holds, and client-sent feature arrays
(checked with numpy: faster than per-element validation, and the message still names the field and index).
A client's mistake is a 422 naming the field; a state's, a ValueError its caller reports as ``bad_state``."""

from __future__ import annotations

import numpy as np

from ..data.tokenizer import tokenize
from .errors import invalid


def instruction_tokens(vocab, text: str | None, field: str = "instruction") -> np.ndarray:
    """Fixed-width token ids of an instruction; 422 when it is missing, empty or too long."""
    if text is None:
        raise invalid(field, "required on the first call")
    words = tokenize(text)
    if not text.strip() or not words:
        raise invalid(field, "must contain at least one word")
    cap = vocab.max_length - 2
    if len(words) > cap:
        raise invalid(field, f"{len(words)} tokens, the model reads at most {cap}", "instruction_too_long")
    return vocab.encode(text)[0]


def state_tokens(vocab, ids) -> np.ndarray:
    """The fixed-width token ids of the instruction a state holds (its non-zero ids); ValueError if bad."""
    if not isinstance(ids, list) or not all(isinstance(i, int) and 0 <= i < len(vocab) for i in ids):
        raise ValueError("bad instruction tokens")
    out = np.zeros(vocab.max_length, dtype=np.int32)
    out[: len(ids)] = ids[: vocab.max_length]
    return out


def feature_array(value, shape: tuple, field: str, feature_dim: int) -> np.ndarray:
    """``value`` as a finite float32 array of ``shape``; 422 (``bad_features``) naming ``field`` otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float32)
    except (ValueError, TypeError):
        raise invalid(field, f"expected an array of shape {shape}", "bad_features") from None
    if arr.shape != shape:
        raise invalid(field, f"expected shape {shape}, got {arr.shape} (feature_dim is {feature_dim})", "bad_features")
    if not np.isfinite(arr).all():
        raise invalid(field, "contains NaN or infinite values", "bad_features")
    return arr


def client_observation(observation, feature_dim: int) -> tuple[np.ndarray, list, np.ndarray]:
    """A robot's observation -> (pano (36, D), candidates, their features (K, D)); no pano reads as zeros."""
    o, D = observation, feature_dim
    if o is None:
        raise invalid("observation", "required: this episode runs on client features")
    pano = np.zeros((36, D), np.float32) if o.pano is None else feature_array(o.pano, (36, D), "observation.pano", D)
    feats = np.stack([feature_array(c.feature, (D,), f"observation.candidates[{i}].feature", D)
                      for i, c in enumerate(o.candidates)]) if o.candidates else np.zeros((0, D), np.float32)
    return pano, list(o.candidates), feats
