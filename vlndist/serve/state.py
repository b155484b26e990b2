"""The opaque ``/v1/act`` state a client carries between calls: msgpack, signed with
HMAC-SHA256 under a secret shared by every replica, so any replica can continue any episode (no session
affinity) and a tampered or foreign state is refused.

Wire form: ``v1.<base64url(msgpack payload)>.<base64url(tag)>`` where the tag is
``HMAC-SHA256(key, b"vlndist-state-v1." + payload)`` and ``key = SHA256(secret || model fingerprint)``:
a state signed for one model (or by a deployment with another secret) fails verification elsewhere. Its
length is capped (``max_chars``) before anything is decoded; the payload is unpacked with msgpack size
limits and must be a map. Both base64url parts must be canonical: the URL-safe alphabet only, no padding, no
stray bits (so exactly one string carries a given state). Signing is not encryption: the client can read
the state (it holds its own instruction and moves, nothing secret).

Expiry: the codec writes the issue time (``iat``, Unix seconds) into every state it signs and, with
``ttl_s`` set (default :data:`DEFAULT_TTL_S`, one day; ``None`` or 0: never), refuses a state issued longer
ago (422 ``state_expired``), or one without an issue time; one issued more than :data:`CLOCK_SKEW_S` in the
future is a ``bad_state``. Every answer carries a new state, so the limit is on the time between two calls
of an episode. :meth:`StateCodec.decode` returns the payload without ``iat``; what it holds beyond that is
checked by :func:`vlndist.serve.state_payload.check_state`."""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import math
import os
import re
import secrets
import sys
import time

import msgpack

from .errors import ApiError

PREFIX = "v1."
DOMAIN = b"vlndist-state-v1."
DEFAULT_MAX_CHARS = 256 * 1024
SECRET_ENV = "VLNDIST_STATE_SECRET"
DEFAULT_TTL_S = 86400  # a day between two calls of an episode
CLOCK_SKEW_S = 300  # how far in the future a state's issue time may be (replicas' clocks differ a little)
ISSUED_AT = "iat"
_B64URL = re.compile(r"[A-Za-z0-9_-]*")


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    """Strict base64url: the URL-safe alphabet, no padding, and the canonical spelling of its bytes;
    ValueError otherwise (``base64.urlsafe_b64decode`` alone skips foreign characters)."""
    if not _B64URL.fullmatch(text) or len(text) % 4 == 1:
        raise ValueError("not base64url")
    raw = base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))
    if _b64(raw) != text:  # unused low bits set in the last character
        raise ValueError("not canonical base64url")
    return raw


def state_secret(generate_warning: str | None = None) -> bytes:
    """``VLNDIST_STATE_SECRET`` when set; else a random secret (with a warning naming where it applies)."""
    value = os.environ.get(SECRET_ENV)
    if value:
        return value.encode()
    if generate_warning:
        print(f"vlndist serve: warning: {SECRET_ENV} is unset; {generate_warning}", file=sys.stderr, flush=True)
    return secrets.token_hex(32).encode()


class StateCodec:
    def __init__(self, secret: bytes | str, fingerprint: str, max_chars: int = DEFAULT_MAX_CHARS,
                 ttl_s: float | None = DEFAULT_TTL_S):
        """``ttl_s``: how old (seconds since it was issued) a state may be; None or 0: no limit."""
        if isinstance(secret, str):
            secret = secret.encode()
        if not secret:
            raise ValueError("the state secret must not be empty")
        if ttl_s is not None and (not math.isfinite(ttl_s) or ttl_s < 0):
            raise ValueError(f"the state TTL must be a number of seconds >= 0, got {ttl_s!r}")
        self.key = hashlib.sha256(secret + b"\0" + fingerprint.encode()).digest()
        self.max_chars = int(max_chars)
        self.ttl_s = float(ttl_s) if ttl_s else None

    def _tag(self, payload: bytes) -> bytes:
        return hmac.new(self.key, DOMAIN + payload, hashlib.sha256).digest()

    def encode(self, payload: dict, issued_at: float | None = None) -> str:
        """The signed state of ``payload``, stamped with ``issued_at`` (default: now)."""
        iat = int(time.time() if issued_at is None else issued_at)
        raw = msgpack.packb({**payload, ISSUED_AT: iat}, use_bin_type=True)
        text = f"{PREFIX}{_b64(raw)}.{_b64(self._tag(raw))}"
        if len(text) > self.max_chars:  # a server-side limit: the episode grew past what a state may hold
            raise ApiError(422, "state_too_large", f"state: the new state would be {len(text)} characters, "
                           f"over the cap of {self.max_chars}", "state")
        return text

    def decode(self, text) -> dict:
        """The payload of a state this deployment signed; a 4xx naming ``state`` otherwise."""
        if not isinstance(text, str):
            raise ApiError(422, "bad_state", "state: expected a string", "state")
        if len(text) > self.max_chars:
            raise ApiError(413, "state_too_large", f"state: {len(text)} characters, over the cap of {self.max_chars}", "state")
        parts = text.split(".")
        if len(parts) != 3 or parts[0] + "." != PREFIX:
            raise ApiError(422, "bad_state", "state: not a vlndist state (expected v1.<payload>.<signature>)", "state")
        try:
            raw, tag = _unb64(parts[1]), _unb64(parts[2])
        except (binascii.Error, ValueError):
            raise ApiError(422, "bad_state", "state: not valid base64url", "state") from None
        if not hmac.compare_digest(tag, self._tag(raw)):
            raise ApiError(403, "bad_state", "state: signature check failed (tampered, or signed by another "
                           "deployment or model)", "state")
        try:
            payload = msgpack.unpackb(raw, raw=False, strict_map_key=True)
        except Exception:  # a valid signature over garbage means our own bug, still never a 5xx for the client
            raise ApiError(422, "bad_state", "state: payload is not valid msgpack", "state") from None
        if not isinstance(payload, dict):
            raise ApiError(422, "bad_state", "state: payload is not a map", "state")
        self._check_age(payload.pop(ISSUED_AT, None))
        return payload

    def _check_age(self, iat) -> None:
        if iat is None:
            if self.ttl_s is not None:
                raise ApiError(422, "state_expired", "state: carries no issue time, so its age cannot be told "
                               "(start a new episode)", "state")
            return
        if not isinstance(iat, int) or isinstance(iat, bool) or not 0 <= iat < 1 << 40:
            raise ApiError(422, "bad_state", f"state.{ISSUED_AT}: not a time (Unix seconds)", f"state.{ISSUED_AT}")
        if self.ttl_s is None:
            return
        age = time.time() - iat
        if age < -CLOCK_SKEW_S:
            raise ApiError(422, "bad_state", f"state.{ISSUED_AT}: issued {-age:.0f} s in the future",
                           f"state.{ISSUED_AT}")
        if age > self.ttl_s:
            raise ApiError(422, "state_expired", f"state: issued {age:.0f} s ago, states expire after "
                           f"{self.ttl_s:g} s (start a new episode)", "state")
