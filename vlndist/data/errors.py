"""Errors raised on bad input: each names the file, the record and the bad value."""

from __future__ import annotations

import math


class DataError(ValueError):
    """A malformed data file or record. ``str()`` names the file, the record and what is wrong."""

    def __init__(self, path, message: str, record: str | None = None):
        self.path = str(path)
        self.record = record
        self.detail = message
        where = f"{self.path}" + (f" [{record}]" if record else "")
        super().__init__(f"{where}: {message}")


def is_finite_number(x) -> bool:
    """A JSON number that is finite as a float: not a bool, NaN, infinity or an int beyond the float range."""
    if not isinstance(x, (int, float)) or isinstance(x, bool):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def parse_json_array(raw: bytes, source, what: str) -> list:
    """``raw`` parsed as a JSON array (of ``what``: "episodes", "results"); a DataError naming ``source``
    when it is not valid JSON or not an array."""
    import json

    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(source, f"not valid JSON: {e}") from None
    if not isinstance(data, list):
        raise DataError(source, f"expected a JSON array of {what}, got {type(data).__name__}")
    return data


class WriteError(OSError):
    """A file or directory that could not be written (a full disk, a read-only or missing folder). Keeps the
    cause's ``errno``; ``str()`` names the path, the cause and what was left behind."""

    def __init__(self, path, cause: OSError, message: str):
        super().__init__(cause.errno, cause.strerror or str(cause), str(path))
        self.message = message

    def __str__(self) -> str:
        return self.message
