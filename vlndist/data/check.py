"""``vlndist data check``: validate an R2R-format data directory and count what it holds.

Checks every connectivity file (JSON, field types, sizes), every requested split (fields, known scans and
viewpoints), that every gold path follows edges, that ``distance`` equals the gold path's length within
0.01 m, every object annotation file (names, view indices, and ``bbox2d`` boxes of four finite numbers >= 0
inside the 640x480 view) and every image feature file in ``features/`` (shape, finite values). Each problem
names the file, the record and the bad value.

:func:`warn_gold_path_jumps` is what a training prints about the splits it uses: a gold path step between two
viewpoints that no edge joins, counted per split.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .dataset import DataDir
from .episodes import annotation_file, derived_splits, load_split
from .errors import DataError
from .features import check_feature_file, read_object_file

DISTANCE_TOLERANCE = 0.01


@dataclass
class CheckReport:
    root: Path
    scans: dict = field(default_factory=dict)
    splits: dict = field(default_factory=dict)
    objects: dict = field(default_factory=dict)
    features: dict = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors

    def format(self) -> str:
        lines = [f"data directory: {self.root}"]
        if self.scans:
            s = self.scans
            lines.append(f"scans: {s['scans']}  viewpoints: {s['viewpoints']} ({s['included']} included, "
                         f"{s['isolated']} included without an edge)  edges: {s['edges']}  "
                         f"mean degree: {s['mean_degree']:.2f}  disconnected scans: {s['disconnected_scans']}")
        if self.objects:
            o = self.objects
            lines.append(f"object files: {o['files']}  objects: {o['objects']}  boxes: {o['boxes']}")
        for name, n in self.features.items():
            lines.append(f"features {name}: {n} viewpoints")
        if self.splits:
            lines.append(f"{'split':<16}{'episodes':>10}{'instructions':>14}{'scans':>8}")
            for name, c in self.splits.items():
                lines.append(f"{name:<16}{c['episodes']:>10}{c['instructions']:>14}{c['scans']:>8}")
        if self.errors:
            lines.append(f"{len(self.errors)} problem(s):")
            lines += [f"  {e}" for e in self.errors[:50]]
            if len(self.errors) > 50:
                lines.append(f"  ... and {len(self.errors) - 50} more")
        else:
            lines.append("OK")
        return "\n".join(lines)


def check_data_dir(root: str | Path, splits: list[str] | None = None) -> CheckReport:
    try:
        data = DataDir(root)
    except DataError as e:
        return CheckReport(Path(root), errors=[str(e)])
    report = CheckReport(data.root)
    names = data.scan_names()
    if not names:
        report.errors.append(f"{data.root / 'connectivity'}: no *_connectivity.json files")
    scans = {}
    for name in names:
        try:
            scans[name] = data.scan(name)
        except DataError as e:
            report.errors.append(str(e))
    if scans:
        deg = np.concatenate([s.degree()[s.included] for s in scans.values()])
        report.scans = {
            "scans": len(scans),
            "viewpoints": sum(s.num_viewpoints for s in scans.values()),
            "included": int(sum(s.included.sum() for s in scans.values())),
            "isolated": int((deg == 0).sum()),
            "edges": int(sum(s.num_edges for s in scans.values()) // 2),
            "mean_degree": float(deg.mean()) if len(deg) else 0.0,
            "disconnected_scans": sum(_components(s) > 1 for s in scans.values()),
        }
    _check_objects(data, report)
    _check_features(data, report)
    if splits is None:
        splits = [s for s in data.splits() if s not in derived_splits(data.root)] + list(derived_splits(data.root))
    for split in splits:
        try:
            episodes = load_split(data.root, split)
        except DataError as e:
            report.errors.append(str(e))
            continue
        report.splits[split] = {
            "episodes": len({e.path_id for e in episodes}),
            "instructions": len(episodes),
            "scans": len({e.scan for e in episodes}),
        }
        if split in derived_splits(data.root):
            continue  # its records were checked with their base files
        report.errors += _check_paths(data, split, episodes, scans)
    return report


def _check_paths(data: DataDir, split: str, episodes, scans) -> list[str]:
    errors: list[str] = []
    src = annotation_file(data.root, split)
    seen: set[int] = set()
    for ep in episodes:
        if ep.path_id in seen:
            continue
        seen.add(ep.path_id)
        where = f"{src} [path_id {ep.path_id}]"
        scan = scans.get(ep.scan)
        if scan is None:
            errors.append(f"{where}: unknown scan {ep.scan!r} (no connectivity file)")
            continue
        unknown = [v for v in ep.path if v not in scan.index]
        if unknown:
            errors.append(f"{where}: unknown viewpoint {unknown[0]!r} in path (scan {ep.scan})")
            continue
        idx = [scan.index[v] for v in ep.path]
        if ep.distance is None:
            continue  # test format: only the start is given
        length = 0.0
        for k, (a, b) in enumerate(zip(idx[:-1], idx[1:])):
            slot = scan.edge_slot(a, b)
            if slot < 0:
                errors.append(f"{where}: path jumps from {ep.path[k]!r} to {ep.path[k + 1]!r} (step {k}), "
                              "which are not joined by an edge")
                break
            length += float(scan.nbr_len[scan.nbr_ptr[a] + slot])
        else:
            if abs(length - ep.distance) > DISTANCE_TOLERANCE:
                errors.append(f"{where}: distance {ep.distance} differs from the path length {length:.3f} "
                              f"by more than {DISTANCE_TOLERANCE} m")
    return errors


def _check_objects(data: DataDir, report: CheckReport) -> None:
    folder = data.root / "objects"
    if not folder.is_dir():
        return
    files = objects = boxes = 0
    for f in sorted(folder.glob("*.json")):
        files += 1
        try:
            objs = read_object_file(f)[2]
        except DataError as e:
            report.errors.append(str(e))
            continue
        objects += len(objs)
        boxes += sum(len(b) for _, _, b in objs.values())
    report.objects = {"files": files, "objects": objects, "boxes": boxes}


def _check_features(data: DataDir, report: CheckReport) -> None:
    folder = data.root / "features"
    if not folder.is_dir():
        return
    for f in sorted(p for pat in ("*.tsv", "*.hdf5", "*.h5") for p in folder.glob(pat)):
        try:
            report.features[f.name] = check_feature_file(f)
        except DataError as e:
            report.errors.append(str(e))


class Jump(NamedTuple):
    """A gold path step from ``source`` to ``target`` (viewpoint ids), step ``step`` of path ``path_id``, that
    is not an edge of the scan's graph."""

    path_id: int
    step: int
    source: str
    target: str


def gold_path_jumps(data: DataDir, split: str) -> list[Jump]:
    """Every gold path step of ``split`` that is not an edge of the graph (each path once, in file order).
    Paths on unknown scans or through unknown viewpoints are left to :func:`check_data_dir`."""
    jumps: list[Jump] = []
    seen: set[int] = set()
    for ep in data.episodes(split):
        if ep.path_id in seen or ep.distance is None:
            continue
        seen.add(ep.path_id)
        try:
            scan = data.scan(ep.scan)
        except DataError:
            continue
        if not all(v in scan.index for v in ep.path):
            continue
        for k, (a, b) in enumerate(zip(ep.path[:-1], ep.path[1:])):
            if scan.edge_slot(scan.index[a], scan.index[b]) < 0:
                jumps.append(Jump(ep.path_id, k, a, b))
    return jumps


def warn_gold_path_jumps(data: DataDir, splits) -> dict[str, int]:
    """Warn (on stderr, once per split) of the gold path steps of these splits that are not edges of the
    graph; returns ``{split: count}``. Such a step makes the path's metrics and the expert's labels disagree
    with the moves the env allows."""
    counts: dict[str, int] = {}
    for split in dict.fromkeys(splits):
        jumps = gold_path_jumps(data, split)
        counts[split] = len(jumps)
        if jumps:
            src = annotation_file(data.root, split) if split not in derived_splits(data.root) else \
                f"split {split!r} of {data.root / 'annotations'}"
            j = jumps[0]
            paths = len({x.path_id for x in jumps})
            many = len(jumps) > 1
            print(f"vlndist: warning: {src}: {len(jumps)} gold path step{'s' if many else ''} (in {paths} "
                  f"path{'s' if paths > 1 else ''}) of split {split!r} {'are not edges' if many else 'is not an edge'} "
                  f"of the graph (first: path_id {j.path_id}, step {j.step}: {j.source!r} -> {j.target!r}); "
                  "vlndist data check lists them", file=sys.stderr, flush=True)
    return counts


def _components(scan) -> int:
    """Connected components among included viewpoints (isolated ones count)."""
    inc = np.flatnonzero(scan.included)
    if not len(inc):
        return 0
    reach = np.isfinite(scan.distances[np.ix_(inc, inc)])
    seen = np.zeros(len(inc), dtype=bool)
    count = 0
    for i in range(len(inc)):
        if not seen[i]:
            count += 1
            seen |= reach[i]
    return count
