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
