"""The API's error type: every refusal names its kind (for the error counter) and the field it is about."""

from __future__ import annotations


class ApiError(Exception):
    """A 4xx (or, for server faults, a 5xx) answer: ``status``, ``kind`` (a short label: ``validation``,
    ``unknown_scan``, ``bad_state``, ...), ``field`` (dotted path into the request body, or None) and a
    human message; ``headers``: extra response headers (e.g. ``connection: close``)."""

    def __init__(self, status: int, kind: str, message: str, field: str | None = None, errors: list | None = None,
                 headers: dict | None = None):
        super().__init__(message)
        self.status, self.kind, self.message, self.field = status, kind, message, field
        self.errors, self.headers = errors, headers

    def body(self) -> dict:
        err = {"kind": self.kind, "field": self.field, "message": self.message}
        if self.errors:
            err["errors"] = self.errors
        return {"error": err}


def invalid(field: str, message: str, kind: str = "validation") -> ApiError:
    """A 422 about one field of the body."""
    return ApiError(422, kind, f"{field}: {message}", field)
