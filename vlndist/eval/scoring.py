"""Scoring trajectories of a split: the standard results format and the per-episode records behind it.

Results format (R2R): ``[{"instr_id": ..., "trajectory": [[viewpoint, heading, elevation], ...]}, ...]``.
Every trajectory is scored on graph distances by :mod:`vlndist.metrics`; the split's summary pools the
per-episode records (means of the eight standard metrics, pooled rates for the analyses).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .. import metrics
from ..data import DataDir, DataError, Episode
from ..data.errors import parse_json_array


def episode_record(data: DataDir, episode: Episode, walk: list[int]) -> dict:
    """Standard metrics and analysis counts of one walk (viewpoint indices) on its episode."""
    scan, gold = data.resolve(episode)
    if episode.distance is None:
        raise DataError(data.root, "cannot score a test-split episode (no gold path)", f"instr_id {episode.instr_id}")
    rec = metrics.episode_record(scan.distances, walk, gold)
    rec["instr_id"] = episode.instr_id
    return rec


def parse_results(raw: bytes, source: str) -> dict[str, list[str]]:
    """instr_id -> viewpoint ids of a results file; DataError naming the record and the bad value."""
    data = parse_json_array(raw, source, "results")
    out: dict[str, list[str]] = {}
    for i, rec in enumerate(data):
        where = f"record {i}"
        if not isinstance(rec, dict) or "instr_id" not in rec or "trajectory" not in rec:
            raise DataError(source, "each result needs 'instr_id' and 'trajectory'", where)
        iid = str(rec["instr_id"])
        where = f"record {i} (instr_id {iid})"
        traj = rec["trajectory"]
        if not isinstance(traj, list) or not traj:
            raise DataError(source, "trajectory must be a non-empty list of [viewpoint, heading, elevation]", where)
        vps = []
        for k, step in enumerate(traj):
            vp = step[0] if isinstance(step, (list, tuple)) and step else step
            if not isinstance(vp, str):
                raise DataError(source, f"trajectory step {k} must start with a viewpoint id, got {step!r}", where)
            vps.append(vp)
        if iid in out:
            raise DataError(source, f"duplicate instr_id {iid}", where)
        out[iid] = vps
    return out


def score_results(data: DataDir, split: str, results: dict[str, list[str]], source: str = "results",
                  allow_missing: bool = False) -> tuple[dict, list[dict]]:
    """Score a results mapping on a split: (pooled summary, per-episode records)."""
    episodes = {e.instr_id: e for e in data.episodes(split)}
    unknown = [i for i in results if i not in episodes]
    if unknown:
        raise DataError(source, f"instr_id {unknown[0]!r} is not in split {split!r} ({len(unknown)} unknown)")
    missing = [i for i in episodes if i not in results]
    if missing and not allow_missing:
        raise DataError(source, f"{len(missing)} instructions of split {split!r} have no result "
                                f"(first: {missing[0]}); pass allow_missing to score a subset")
    records = []
    for iid, vps in results.items():
        ep = episodes[iid]
        scan = data.scan(ep.scan)
        walk = []
        for k, vp in enumerate(vps):
            if vp not in scan.index:
                raise DataError(source, f"unknown viewpoint {vp!r} at step {k} (scan {ep.scan})", f"instr_id {iid}")
            j = scan.index[vp]
            if walk and j != walk[-1] and scan.edge_slot(walk[-1], j) < 0:
                raise DataError(source, f"trajectory jumps from {vps[k - 1]!r} to {vp!r} at step {k}, "
                                        "which are not joined by an edge", f"instr_id {iid}")
            walk.append(j)
        if walk[0] != scan.index[ep.start]:
            raise DataError(source, f"trajectory starts at {vps[0]!r}, not at the episode start {ep.start!r}",
                            f"instr_id {iid}")
        records.append(episode_record(data, ep, walk))
    return metrics.pool(records), records


def write_results(path: Path, trajectories: dict[str, list[str]]) -> None:
    """Write the standard results format (heading and elevation 0: graph agents have none to report)."""
    rows = [{"instr_id": iid, "trajectory": [[vp, 0.0, 0.0] for vp in vps]} for iid, vps in trajectories.items()]
    Path(path).write_text(json.dumps(rows))


def json_summary(summary: dict) -> str:
    """One-line JSON of a summary; infinite or NaN values become null so the line is valid JSON."""
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in summary.items()}
    return json.dumps(clean, sort_keys=True)
