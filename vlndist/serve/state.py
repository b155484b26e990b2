"""The opaque ``/v1/act`` state a client carries between calls: msgpack, signed with
HMAC-SHA256 under a secret shared by every replica, so any replica can continue any episode (no session
affinity) and a tampered or foreign state is refused.

Wire form: ``v1.<base64url(msgpack payload)>.<base64url(tag)>`` where the tag is
``HMAC-SHA256(key, b"vlndist-state-v1." + payload)`` and ``key = SHA256(secret || model fingerprint)``:
a state signed for one model (or by a deployment with another secret) fails verification elsewhere. Its
length is capped (``max_chars``) before anything is decoded; the payload is unpacked with msgpack size
limits and must be a map. Signing is not encryption: the client can read the state (it holds its own
instruction and moves, nothing secret)."""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import os
import secrets
import sys

import msgpack

from .errors import ApiError

PREFIX = "v1."
DOMAIN = b"vlndist-state-v1."
DEFAULT_MAX_CHARS = 256 * 1024
SECRET_ENV = "VLNDIST_STATE_SECRET"


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def state_secret(generate_warning: str | None = None) -> bytes:
    """``VLNDIST_STATE_SECRET`` when set; else a random secret (with a warning naming where it applies)."""
    value = os.environ.get(SECRET_ENV)
    if value:
        return value.encode()
    if generate_warning:
        print(f"vlndist serve: warning: {SECRET_ENV} is unset; {generate_warning}", file=sys.stderr, flush=True)
    return secrets.token_hex(32).encode()


class StateCodec:
    def __init__(self, secret: bytes | str, fingerprint: str, max_chars: int = DEFAULT_MAX_CHARS):
        if isinstance(secret, str):
            secret = secret.encode()
        if not secret:
            raise ValueError("the state secret must not be empty")
        self.key = hashlib.sha256(secret + b"\0" + fingerprint.encode()).digest()
        self.max_chars = int(max_chars)

    def _tag(self, payload: bytes) -> bytes:
        return hmac.new(self.key, DOMAIN + payload, hashlib.sha256).digest()

    def encode(self, payload: dict) -> str:
        raw = msgpack.packb(payload, use_bin_type=True)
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
        return payload
