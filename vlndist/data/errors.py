"""Errors raised on bad input: each names the file, the record and the bad value."""

from __future__ import annotations


class DataError(ValueError):
    """A malformed data file or record. ``str()`` names the file, the record and what is wrong."""

    def __init__(self, path, message: str, record: str | None = None):
        self.path = str(path)
        self.record = record
        self.detail = message
        where = f"{self.path}" + (f" [{record}]" if record else "")
        super().__init__(f"{where}: {message}")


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
