"""Shared fixtures: an isolated cache directory, the real R2R sample (skipped with a message when absent),
and a tiny hand-built data directory in the R2R layout."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from vlndist.data.paths import r2r_dir


@pytest.fixture(autouse=True, scope="session")
def _isolated_cache(tmp_path_factory):
    """Tests never write to the user's ~/.cache: one cache directory for the whole session."""
    if not os.environ.get("VLNDIST_CACHE"):
        os.environ["VLNDIST_CACHE"] = str(tmp_path_factory.mktemp("vlndist-cache"))
    yield


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray with two CPUs for the tests of one module (``ray.init(num_cpus=2)``)."""
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def r2r() -> Path:
    path = r2r_dir()
    if path is None or not (path / "connectivity").is_dir():
        pytest.skip("real R2R sample not found: set VLNDIST_R2R_DIR or place it at ../shared/data/r2r")
    return path


def pose_at(x: float, y: float, z: float) -> list[float]:
    return [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]


def write_world(root: Path, scan: str, positions: dict, edges, splits: dict) -> Path:
    """A data directory with one scan: ``positions`` viewpoint -> (x, y, z) camera position, ``edges``
    pairs of viewpoints, ``splits`` split name -> list of annotation records."""
    names = list(positions)
    edges = {tuple(e) for e in edges}
    recs = []
    for v in names:
        unob = [((v, w) in edges or (w, v) in edges) for w in names]
        recs.append({"image_id": v, "pose": pose_at(*positions[v]), "included": True, "visible": unob,
                     "unobstructed": unob, "height": 1.5})
    (root / "connectivity").mkdir(parents=True, exist_ok=True)
    (root / "connectivity" / f"{scan}_connectivity.json").write_text(json.dumps(recs))
    (root / "annotations").mkdir(exist_ok=True)
    for name, data in splits.items():
        (root / "annotations" / f"R2R_{name}.json").write_text(json.dumps(data))
    return root


def write_tiny_world(root: Path) -> Path:
    """Scan ``tiny``: a-b-c in a line along +y (2 m apart), d off b to the right (+x, 1 m up a step),
    e included but with no edge, f not included. One train path a-b-c, one val_seen path a-b-d."""
    vps = {"a": (0, 0, 1.5), "b": (0, 2, 1.5), "c": (0, 4, 1.5), "d": (2, 2, 2.5), "e": (9, 9, 1.5), "f": (5, 5, 1.5)}
    names = list(vps)
    edges = {("a", "b"), ("b", "c"), ("b", "d")}
    recs = []
    for v in names:
        unob = [((v, w) in edges or (w, v) in edges) for w in names]
        recs.append({"image_id": v, "pose": pose_at(*vps[v]), "included": v != "f", "visible": unob,
                     "unobstructed": unob, "height": 1.5})
    (root / "connectivity").mkdir(parents=True)
    (root / "connectivity" / "tiny_connectivity.json").write_text(json.dumps(recs))
    (root / "annotations").mkdir()
    d_bd = (4 + 1) ** 0.5
    train = [{"distance": 4.0, "scan": "tiny", "path_id": 1, "path": ["a", "b", "c"], "heading": 0.0,
              "instructions": ["walk straight past the sofa and stop at the lamp", "go forward twice"]}]
    val = [{"distance": round(2 + d_bd, 2), "scan": "tiny", "path_id": 2, "path": ["a", "b", "d"], "heading": 1.0,
            "instructions": ["walk forward then turn right up the step", "go right", "stop at the bed"]}]
    test = [{"scan": "tiny", "path_id": 3, "path": ["c"], "heading": 0.5, "instructions": ["find the kitchen"]}]
    for name, data in (("train", train), ("val_seen", val), ("test", test)):
        (root / "annotations" / f"R2R_{name}.json").write_text(json.dumps(data))
    return root


@pytest.fixture(scope="session")
def default_world(tmp_path_factory) -> tuple[Path, dict]:
    """The default synthetic world (seed 0), generated once per test session, and its statistics."""
    from vlndist.data.synth import generate_world

    out = tmp_path_factory.mktemp("synth_default") / "world"
    return out, generate_world(out, seed=0)


@pytest.fixture
def tiny(tmp_path) -> Path:
    return write_tiny_world(tmp_path / "tiny")
