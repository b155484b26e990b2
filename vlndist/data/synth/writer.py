"""Writing a world in the R2R directory layout, byte-for-byte reproducibly.

Every file is produced by ``json.dumps`` with sorted keys and fixed separators from lists built in a fixed
order (no set or dict-order leaks, no time stamps, floats rounded before they are written), so one seed
gives identical bytes on every run and machine.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np

from .layout import House

GENERATOR = "vlndist.data.synth"
OUTPUTS = ("connectivity", "annotations", "objects", "world.json")


def _dump(path: Path, obj, compact: bool) -> None:
    if compact:
        text = json.dumps(obj, sort_keys=True, separators=(",", ":"))
    else:
        text = json.dumps(obj, sort_keys=True, indent=1)
    path.write_text(text + "\n", encoding="utf-8")


def is_synth_dir(out: Path) -> bool:
    try:
        meta = json.loads((out / "world.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("generator") == GENERATOR


def prepare_dir(out: Path, overwrite: bool) -> None:
    """Make ``out`` ready: create it, or clear a previous synthetic world from it. A non-empty directory
    that holds no synthetic world is refused unless ``overwrite``; even then only the paths this
    generator writes (connectivity/, annotations/, objects/, world.json) are removed."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"generate_world: {out} exists and is not a directory")
    if out.exists() and any(out.iterdir()):
        if not is_synth_dir(out) and not overwrite:
            raise ValueError(f"generate_world: {out} is not empty and holds no synthetic world (no world.json "
                             f"written by {GENERATOR}); pass overwrite=True to replace its "
                             "connectivity/, annotations/, objects/ and world.json")
        for name in OUTPUTS:
            p = out / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()
    for sub in ("connectivity", "annotations", "objects"):
        (out / sub).mkdir(parents=True, exist_ok=True)


def pose_matrix(position, yaw: float) -> list[float]:
    """4x4 row-major camera-to-world pose of a level camera at ``position`` looking along heading ``yaw``;
    camera axes as in Matterport3D: x right, y down, z forward."""
    right = (math.cos(yaw), -math.sin(yaw), 0.0)
    down = (0.0, 0.0, -1.0)
    fwd = (math.sin(yaw), math.cos(yaw), 0.0)
    rows = [[right[k], down[k], fwd[k], float(position[k])] for k in range(3)]
    flat = [round(v, 6) + 0.0 for row in rows for v in row] + [0.0, 0.0, 0.0, 1.0]
    return flat


def write_connectivity(out: Path, house: House, image_ids: list[str], yaws: np.ndarray,
                       visible: np.ndarray) -> None:
    n = len(image_ids)
    adj = np.zeros((n, n), dtype=bool)
    for i, j in house.edges:
        adj[i, j] = adj[j, i] = True
    rows = []
    for i in range(n):
        rows.append({
            "image_id": image_ids[i],
            "pose": pose_matrix(house.positions[i], float(yaws[i])),
            "included": True,
            "visible": [bool(b) for b in visible[i]],
            "unobstructed": [bool(b) for b in adj[i]],
            "height": float(house.heights[i]),
        })
    _dump(out / "connectivity" / f"{house.scan}_connectivity.json", rows, compact=True)


def write_objects(out: Path, scan: str, viewpoint: str, objects: dict) -> None:
    _dump(out / "objects" / f"{scan}_{viewpoint}.json", {viewpoint: objects}, compact=True)


def write_annotations(out: Path, split: str, episodes: list[dict]) -> None:
    _dump(out / "annotations" / f"R2R_{split}.json", episodes, compact=False)


def write_scans(out: Path, scans: list[str]) -> None:
    (out / "connectivity" / "scans.txt").write_text("".join(s + "\n" for s in scans), encoding="utf-8")


def write_world(out: Path, meta: dict) -> None:
    _dump(out / "world.json", meta, compact=False)
