"""Checks of what a request carries beyond its schema (:mod:`.schemas` checks types and sizes): the
instruction against the model's vocabulary, the token ids a state holds, and client-sent feature arrays
(checked with numpy: faster than per-element validation, and the message still names the field and index).
A client's mistake is a 422 naming the field; a state's, a ValueError its caller reports as ``bad_state``.

Client feature values must lie in ``[-MAX_FEATURE_ABS, MAX_FEATURE_ABS]`` (10^4): far beyond what any feature
back-end produces (object features are ``log(1 + 100 a)``, a few units; pooled CNN / CLIP image features are
of order 1 to 100), inside float16's range (the state keeps each tree node's pooled panorama as float16, which
overflows at 65504), and small enough that the policy's float32 forward stays finite."""

from __future__ import annotations

import numpy as np

from ..data.tokenizer import tokenize
from .errors import invalid

MAX_FEATURE_ABS = 1e4  # the bound on every client feature value (see above)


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


def _first(bad: np.ndarray) -> tuple[tuple, str]:
    """The index of the first True entry of ``bad``, and it written ``[i][j]``."""
    at = np.unravel_index(int(np.argmax(bad)), bad.shape)
    return at, "".join(f"[{int(i)}]" for i in at)


def feature_array(value, shape: tuple, field: str, feature_dim: int) -> np.ndarray:
    """``value`` as a float32 array of ``shape``, finite and within ``MAX_FEATURE_ABS``; 422 (``bad_features``)
    naming ``field`` and the first bad index otherwise. Checked in float64, so a value past float32's range
    is reported as too large, not as infinite."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError, OverflowError):
        raise invalid(field, f"expected an array of shape {shape}", "bad_features") from None
    if arr.shape != shape:
        raise invalid(field, f"expected shape {shape}, got {arr.shape} (feature_dim is {feature_dim})", "bad_features")
    bad = ~np.isfinite(arr)
    if bad.any():
        raise invalid(field, f"contains NaN or infinite values (at {_first(bad)[1]})", "bad_features")
    bad = np.abs(arr) > MAX_FEATURE_ABS
    if bad.any():
        at, where = _first(bad)
        raise invalid(field, f"value {arr[at]:.6g} at {where} is outside [-{MAX_FEATURE_ABS:.0f}, "
                      f"{MAX_FEATURE_ABS:.0f}], the bound on feature values", "bad_features")
    return arr.astype(np.float32)


def client_observation(observation, feature_dim: int) -> tuple[np.ndarray, list, np.ndarray]:
    """A robot's observation -> (pano (36, D), candidates, their features (K, D)); no pano reads as zeros."""
    o, D = observation, feature_dim
    if o is None:
        raise invalid("observation", "required: this episode runs on client features")
    pano = np.zeros((36, D), np.float32) if o.pano is None else feature_array(o.pano, (36, D), "observation.pano", D)
    feats = np.stack([feature_array(c.feature, (D,), f"observation.candidates[{i}].feature", D)
                      for i, c in enumerate(o.candidates)]) if o.candidates else np.zeros((0, D), np.float32)
    return pano, list(o.candidates), feats
