"""A data directory in the R2R layout, with its scans and splits loaded on demand and kept in memory."""

from __future__ import annotations

from pathlib import Path

from .episodes import Episode, available_splits, load_split
from .errors import DataError
from .scan import Scan


class DataDir:
    """``connectivity/{scan}_connectivity.json``, ``annotations/R2R_{split}.json``, optional ``objects/``,
    ``features/`` and ``splits/``. Read-only: nothing is ever written here (caches go to VLNDIST_CACHE)."""

    def __init__(self, root: str | Path):
        self.root = Path(root).expanduser().resolve()
        if not (self.root / "connectivity").is_dir():
            raise DataError(self.root, "not an R2R-format data directory: no connectivity/ folder")
        self._scans: dict[str, Scan] = {}
        self._splits: dict[str, list[Episode]] = {}

    def __repr__(self) -> str:
        return f"DataDir({str(self.root)!r})"

    def connectivity_file(self, scan: str) -> Path:
        return self.root / "connectivity" / f"{scan}_connectivity.json"

    def scan_names(self) -> list[str]:
        """Every scan with a connectivity file, sorted."""
        return sorted(p.name.removesuffix("_connectivity.json")
                      for p in (self.root / "connectivity").glob("*_connectivity.json"))

    def scan(self, name: str) -> Scan:
        if name not in self._scans:
            path = self.connectivity_file(name)
            if not path.is_file():
                raise DataError(path, f"unknown scan {name!r}: no connectivity file")
            self._scans[name] = Scan.load(path, name)
        return self._scans[name]

    def scans(self, names=None) -> dict[str, Scan]:
        return {n: self.scan(n) for n in (self.scan_names() if names is None else names)}

    def splits(self) -> list[str]:
        return available_splits(self.root)

    def episodes(self, split: str) -> list[Episode]:
        if split not in self._splits:
            self._splits[split] = load_split(self.root, split)
        return self._splits[split]

    def resolve(self, episode: Episode) -> tuple[Scan, list[int]]:
        """The episode's scan and its path as viewpoint indices; DataError naming the unknown id."""
        scan = self.scan(episode.scan)
        try:
            return scan, [scan.index[v] for v in episode.path]
        except KeyError as e:
            raise DataError(self.root / "annotations", f"unknown viewpoint {e.args[0]!r} in scan {episode.scan}",
                            f"instr_id {episode.instr_id}") from None
