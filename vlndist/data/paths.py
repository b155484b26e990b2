"""Where things live: the cache directory and the default data directories, resolved in one place."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

CACHE_ENV = "VLNDIST_CACHE"
R2R_ENV = "VLNDIST_R2R_DIR"
REPO_ROOT = Path(__file__).resolve().parents[2]


def cache_dir(sub: str | None = None) -> Path:
    """The on-disk cache (``$VLNDIST_CACHE``, default ``~/.cache/vlndist``); never inside a data dir,
    which may be read-only."""
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "vlndist").expanduser()
    path = root / sub if sub else root
    path.mkdir(parents=True, exist_ok=True)
    return path


def r2r_dir() -> Path | None:
    """The real R2R-format directory: ``$VLNDIST_R2R_DIR``, else ``../shared/data/r2r`` beside the repo
    checkout when it exists; None when neither is there."""
    env = os.environ.get(R2R_ENV)
    if env:
        return Path(env).expanduser().resolve()
    default = (REPO_ROOT.parent / "shared" / "data" / "r2r").resolve()
    return default if default.is_dir() else None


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
