"""Where things live: the cache directory and the default data directories, resolved in one place."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

CACHE_ENV = "VLNDIST_CACHE"
R2R_ENV = "VLNDIST_R2R_DIR"


def cache_dir(sub: str | None = None) -> Path:
    """The on-disk cache (``$VLNDIST_CACHE``, default ``~/.cache/vlndist``); never inside a data dir,
    which may be read-only."""
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "vlndist").expanduser()
    path = root / sub if sub else root
    path.mkdir(parents=True, exist_ok=True)
    return path


def r2r_dir() -> Path | None:
    """The real R2R-format directory of ``$VLNDIST_R2R_DIR``; None when it is unset. There is no default
    location: an installed vlndist has no checkout to look beside (``.ci/run`` sets the variable for the tests)."""
    env = os.environ.get(R2R_ENV)
    return Path(env).expanduser().resolve() if env else None


R2R_SOURCES = "pass --data DIR, set the config key data to the directory, or set VLNDIST_R2R_DIR"


def bytes_digest(raw: bytes) -> str:
    """Content hash (blake2b, 20 hex chars): the cache key of what is derived from these bytes."""
    return hashlib.blake2b(raw, digest_size=10).hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temp file and a rename, so readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def fsync_dir(path: Path) -> None:
    """Flush a directory's entries (a rename into it) to disk; a no-op where the filesystem cannot (the rename
    itself is still atomic)."""
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
