"""Replay snapshots: the file envelope around a state dict, written atomically, with restore and loss counts.

This module knows nothing of what it stores: it works on any object with ``state_dict() -> dict`` and
``load_state_dict(state, where=...)`` (the replay: :meth:`vlndist.replay.RecurrentReplay.state_dict`), whose
state is plain msgpack (ints, floats, strings, bytes, lists, maps). A snapshot is that state as the body of
a ``codec.seal`` envelope of kind ``"snapshot"``: magic, kind, :data:`SNAPSHOT_VERSION`, and a CRC-32 of
the packed body, so a flipped bit anywhere is an error, never a wrong value.

Recovery (DESIGN principle 5, "lose nothing"): :func:`save` writes a temp file, fsyncs it and
``os.replace``-s it over the target, so a crash leaves the old snapshot or the new one, never half of one.
:func:`restore_latest` takes the newest ``replay-<n>.msgpack`` in a directory (``n``: the caller's count,
the replay's added steps); a corrupt one (any malformed content: always a ValueError) is an error naming the file, unless the caller allows falling
back to an older one, and then the corrupt file is kept aside (renamed ``*.corrupt``) and reported. Given
the caller's own count of what it had added, the report says how many steps and episodes were added after
the snapshot and are lost.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..data.paths import fsync_dir
from .codec import malformed_as_value_error, seal, unseal

SNAPSHOT_VERSION = 1
NAME = re.compile(r"^replay-(\d+)\.msgpack$")


# --- encoding -----------------------------------------------------------------------------------------
def encode(state: dict) -> bytes:
    """A state dict as snapshot bytes (the checksummed envelope)."""
    return seal("snapshot", SNAPSHOT_VERSION, state)


def decode(data: bytes, where: str = "replay snapshot: ") -> dict:
    """The state dict in snapshot bytes, after checking magic, kind, version and checksum (a ValueError
    naming ``where`` and the field otherwise). The state itself is the loader's to check."""
    return malformed_as_value_error(where, unseal, data, "snapshot", SNAPSHOT_VERSION, where)


def load_state(load_state_dict, state: dict, where: str):
    """``load_state_dict(state, where)``, where malformed content of any kind is a ValueError naming ``where``
    (a body with a valid checksum can still hold anything: sizes that overflow, a bool for an int, ...)."""
    return malformed_as_value_error(where, load_state_dict, state, where)


# --- files --------------------------------------------------------------------------------------------
def write_atomic(path, data: bytes) -> Path:
    """Write ``data`` atomically: temp file in the same directory, fsync, os.replace, fsync the dir."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(path.parent)
    return path


def save(target, path) -> Path:
    """Snapshot ``target.state_dict()`` to ``path`` atomically."""
    return write_atomic(path, encode(target.state_dict()))


def where_of(path) -> str:
    """The error prefix naming a snapshot file."""
    return f"replay snapshot {Path(path)}: "


def read(path) -> dict:
    """The state dict in the snapshot file ``path`` (envelope errors name the file)."""
    return decode(Path(path).read_bytes(), where_of(path))


def load(target, path) -> None:
    """``target.load_state_dict`` with the state in ``path``; errors name the file."""
    load_state(target.load_state_dict, read(path), where_of(path))


def snapshot_files(directory) -> list[tuple[int, Path]]:
    """``(n, path)`` of each ``replay-<n>.msgpack`` in ``directory``, newest (largest n) first."""
    d = Path(directory)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := NAME.match(p.name)) and p.is_file()]
    return sorted(found, reverse=True)


def save_in(target, directory, number: int, keep: int = 2) -> Path:
    """Save as ``directory/replay-<number>.msgpack`` and delete all but the ``keep`` newest. ``number``
    orders the snapshots (the replay passes its added steps)."""
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    path = save(target, Path(directory) / f"replay-{int(number):012d}.msgpack")
    for _, old in snapshot_files(directory)[keep:]:
        old.unlink()
    return path


@dataclass
class RestoreReport:
    """What :func:`restore_latest` did. ``path`` None: no snapshot, the replay starts empty.
    ``lost_*``: added (by the caller's count) after the snapshot, so not in the restored replay."""

    path: Path | None
    added_steps: int
    added_episodes: int
    lost_steps: int | None
    lost_episodes: int | None
    corrupt: list = field(default_factory=list)  # (path kept aside, error) of snapshots that failed
    incomplete: list = field(default_factory=list)  # temp files of interrupted saves (ignored)

    def __str__(self) -> str:
        src = f"restored {self.path}" if self.path else "no snapshot: starting empty"
        lost = "" if self.lost_steps is None else f", lost {self.lost_steps} steps"
        lost += "" if self.lost_episodes is None else f" / {self.lost_episodes} episodes"
        bad = f", {len(self.corrupt)} corrupt snapshot(s) set aside" if self.corrupt else ""
        return f"{src} ({self.added_steps} steps added before it{lost}{bad})"


def restore_latest(target, directory, added_steps=None, added_episodes=None, allow_fallback=False, *,
                   counts: Callable[[object], tuple[int, int]]) -> RestoreReport:
    """Load the newest readable snapshot in ``directory`` into ``target`` (left as it is when there is
    none). ``counts(target)``: the (steps, episodes) added before the restored snapshot, compared with
    the caller's ``added_steps`` / ``added_episodes`` to count what was lost. A corrupt snapshot is an
    error unless ``allow_fallback``; then it is renamed ``*.corrupt`` and an older one tried. The target's
    ``load_state_dict`` must leave it unchanged when it raises, so a failed try costs nothing."""
    directory = Path(directory)
    incomplete = sorted(p for p in directory.glob(".replay-*.tmp-*")) if directory.is_dir() else []
    corrupt = []
    chosen = None
    for _, path in snapshot_files(directory):
        try:
            load(target, path)
        except ValueError as e:
            if not allow_fallback:
                raise ValueError(f"{e} (restore_latest(allow_fallback=True) would restore an older snapshot "
                                 "and count what is lost)") from None
            aside = path.with_name(path.name + ".corrupt")
            os.replace(path, aside)
            corrupt.append((aside, str(e)))
            continue
        chosen = path
        break
    snap_steps, snap_eps = (int(x) for x in counts(target)) if chosen else (0, 0)
    lost_steps = lost_eps = None
    if added_steps is not None:
        lost_steps = int(added_steps) - snap_steps
        if lost_steps < 0:
            raise ValueError(f"the caller counts {added_steps} steps added but {chosen or directory} holds "
                             f"{snap_steps}: a snapshot from another run?")
    if added_episodes is not None:
        lost_eps = int(added_episodes) - snap_eps
        if lost_eps < 0:
            raise ValueError(f"the caller counts {added_episodes} episodes added but {chosen or directory} "
                             f"holds {snap_eps}: a snapshot from another run?")
    return RestoreReport(chosen, snap_steps, snap_eps, lost_steps, lost_eps, corrupt, incomplete)
