"""R2R episodes: ``annotations/R2R_{split}.json`` read into one record per instruction.

Formats: train/val records hold ``distance, scan, path_id, path, heading, instructions``; a test split has no
``distance`` and only the start in ``path``. An instruction's id is ``f"{path_id}_{k}"``.

Splits: ``train``, ``val_seen``, ``val_unseen`` and ``test`` always mean the whole files. Derived splits come
from scan lists in the data directory (``splits/{name}_scans.txt``), never from new annotation files: with
``splits/dev_unseen_scans.txt`` present, ``dev_unseen`` is every episode of train and val_seen on those
scans, and ``train_rest`` / ``val_seen_rest`` are train / val_seen without them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .errors import DataError, is_finite_number, parse_json_array

STANDARD_SPLITS = ("train", "val_seen", "val_unseen", "test")


@dataclass(frozen=True)
class Episode:
    """One instruction of one path. ``path`` is the gold viewpoint sequence (only the start for test)."""

    instr_id: str
    path_id: int
    scan: str
    path: tuple[str, ...]
    heading: float
    instruction: str
    distance: float | None

    @property
    def start(self) -> str:
        return self.path[0]

    @property
    def goal(self) -> str | None:
        return self.path[-1] if self.distance is not None else None


def annotation_file(data_dir: Path, split: str) -> Path:
    return Path(data_dir) / "annotations" / f"R2R_{split}.json"


def derived_splits(data_dir: Path) -> dict[str, tuple[str, frozenset[str], bool]]:
    """Derived split name -> (base split, scan set, keep those scans?) from ``splits/*_scans.txt``."""
    out: dict[str, tuple[str, frozenset[str], bool]] = {}
    held = Path(data_dir) / "splits" / "dev_unseen_scans.txt"
    if held.is_file():
        scans = frozenset(s.strip() for s in held.read_text().split() if s.strip())
        out["dev_unseen"] = ("train+val_seen", scans, True)
        out["train_rest"] = ("train", scans, False)
        out["val_seen_rest"] = ("val_seen", scans, False)
    return out


def available_splits(data_dir: Path) -> list[str]:
    """Every split name this directory can serve, standard files first."""
    names = [s for s in STANDARD_SPLITS if annotation_file(data_dir, s).is_file()]
    extra = sorted(p.stem.removeprefix("R2R_") for p in (Path(data_dir) / "annotations").glob("R2R_*.json"))
    names += [s for s in extra if s not in names]
    names += list(derived_splits(data_dir))
    return names


def load_split(data_dir: Path, split: str) -> list[Episode]:
    """Every instruction of a split (standard file, any ``R2R_<name>.json``, or a derived split)."""
    derived = derived_splits(data_dir)
    if split in derived:
        base, scans, keep = derived[split]
        episodes = [e for b in base.split("+") for e in load_split(data_dir, b)]
        return [e for e in episodes if (e.scan in scans) == keep]
    path = annotation_file(data_dir, split)
    if not path.is_file():
        known = ", ".join(available_splits(data_dir)) or "none"
        raise DataError(path, f"no annotation file for split {split!r} (available: {known})")
    return parse_annotations(path.read_bytes(), path)


def parse_annotations(raw: bytes, path: Path) -> list[Episode]:
    """Validate and expand one annotation file; a DataError names the file, the record and the value."""
    data = parse_json_array(raw, path, "episodes")
    out: list[Episode] = []
    seen: set[int] = set()
    for i, rec in enumerate(data):
        where = f"record {i}"
        if not isinstance(rec, dict):
            raise DataError(path, f"expected an object, got {type(rec).__name__}", where)
        for key in ("scan", "path_id", "path", "heading", "instructions"):
            if key not in rec:
                raise DataError(path, f"missing field {key!r}", where)
        pid = rec["path_id"]
        if not isinstance(pid, int) or isinstance(pid, bool):
            raise DataError(path, f"path_id must be an integer, got {pid!r}", where)
        where = f"record {i} (path_id {pid})"
        if pid in seen:
            raise DataError(path, f"duplicate path_id {pid}", where)
        seen.add(pid)
        scan, vps, heading, instrs = rec["scan"], rec["path"], rec["heading"], rec["instructions"]
        if not isinstance(scan, str) or not scan:
            raise DataError(path, f"scan must be a non-empty string, got {scan!r}", where)
        if not isinstance(vps, list) or not vps or not all(isinstance(v, str) and v for v in vps):
            raise DataError(path, f"path must be a non-empty list of viewpoint ids, got {str(vps)[:80]}", where)
        if not is_finite_number(heading):
            raise DataError(path, f"heading must be a finite number, got {heading!r}", where)
        if not isinstance(instrs, list) or not instrs or not all(isinstance(s, str) for s in instrs):
            raise DataError(path, f"instructions must be a non-empty list of strings, got {str(instrs)[:80]}", where)
        distance = rec.get("distance")
        if distance is not None and (not is_finite_number(distance) or distance < 0):
            raise DataError(path, f"distance must be a non-negative number, got {distance!r}", where)
        for k, text in enumerate(instrs):
            out.append(Episode(f"{pid}_{k}", pid, scan, tuple(vps), float(heading), text,
                               None if distance is None else float(distance)))
    return out
