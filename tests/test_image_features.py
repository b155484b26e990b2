"""Image features end to end: a config's ``features: {kind, path}`` reaches training (local and Ray mode), the
rollout workers, evaluation and serving. Small R2R TSV and HDF5 files (36 x 512 per viewpoint of a tiny
synthetic world) are written here; wrong shapes and missing keys are errors naming the file and the key."""

from __future__ import annotations

import asyncio
import base64
import json
from pathlib import Path

import numpy as np
import pytest

from learner.config import load_config
from learner.local import train
from vlndist.data import DataDir, DataError
from vlndist.data.features import open_features

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
D = 512
TINY = ("synthetic={train_houses: 3, val_unseen_houses: 1, test_houses: 1, train_paths_per_house: 10, "
        "val_seen_paths_per_house: 3, unseen_paths_per_house: 8}")
SHORT = [TINY, "time_budget_s=0", "phases=[{algo: bc, updates: 2}, {algo: reinforce, updates: 1}]", "eval_every=3",
         "eval_limit=8", "eval_splits=[val_seen]", "envs=4", "batch_episodes=4"]


@pytest.fixture(scope="module")
def image_files(tmp_path_factory) -> tuple[Path, Path, Path, dict]:
    """(data dir, TSV file, HDF5 file, {(scan, vp): features}) for every viewpoint of the tiny world."""
    import h5py

    data_dir = load_config(SMOKE, [TINY]).data_spec.resolve()
    data = DataDir(data_dir)
    rng = np.random.default_rng(0)
    feats = {(s, v): rng.standard_normal((36, D)).astype(np.float32)
             for s in data.scan_names() for v in data.scan(s).viewpoint_ids.tolist()}
    out = tmp_path_factory.mktemp("image-features")
    tsv = out / "resnet.tsv"
    with open(tsv, "w") as f:
        for (s, v), x in feats.items():
            f.write(f"{s}\t{v}\t640\t480\t60\t{base64.b64encode(x.tobytes()).decode()}\n")
    h5 = out / "clip.hdf5"
    with h5py.File(h5, "w") as f:
        for (s, v), x in feats.items():
            f.create_dataset(f"{s}_{v}", data=x)
    return data_dir, tsv, h5, feats


@pytest.mark.parametrize("kind", ["tsv", "hdf5", "objects+hdf5"])
def test_a_run_trains_evaluates_and_serves_on_image_features(image_files, kind, tmp_path):
    from vlndist.models import load_policy
    from vlndist.serve.engine import Engine
    from vlndist.serve.loading import load_engine
    from vlndist.serve.schemas import NavigateRequest

    data_dir, tsv, h5, feats = image_files
    path = tsv if kind == "tsv" else h5
    run = tmp_path / "run"
    train(load_config(SMOKE, SHORT + [f"features={{kind: {kind}, path: {path}}}"]), run, quiet=True)
    policy, _, meta = load_policy(run / "policy")
    want_dim = D + (64 if kind.startswith("objects") else 0)  # smoke.yaml's feature_dim is 64
    assert meta["feature_options"]["kind"] == kind and meta["feature_options"]["path"] == str(path)
    assert policy.feature_dim == want_dim
    store = open_features(data_dir, meta["feature_options"])
    (s, v), x = next(iter(feats.items()))
    np.testing.assert_array_equal(store.get(s, v)[:, -D:], x)  # the image part is the file's, unchanged
    assert 0 <= json.loads((run / "eval" / "val_seen" / "metrics.json").read_text())["sr"] <= 1
    engine = load_engine(checkpoint=str(run))
    assert isinstance(engine, Engine) and engine.features.dim == want_dim
    ep = DataDir(data_dir).episodes("val_seen")[0]
    req = NavigateRequest(scan=ep.scan, viewpoint=ep.start, heading=ep.heading, instruction=ep.instruction)

    async def decide(item):
        return engine.decide([item])[0]
    out = asyncio.run(engine.navigate(req, decide))
    assert out["trajectory"][0] == ep.start and out["steps"] >= 1


def test_a_ray_run_trains_on_image_features(image_files, tmp_path, local_ray):
    from learner.distributed import train_distributed

    _, tsv, _, _ = image_files
    run = tmp_path / "ray"
    train_distributed(load_config(SMOKE, SHORT + [f"features={{kind: tsv, path: {tsv}}}", "worker_cpus=0.5",
                                                  "evaluator_cpus=0.5", "torch_threads=1"]), run, quiet=True)
    meta = json.loads((run / "policy" / "policy.json").read_text())
    assert meta["feature_options"] == {"kind": "tsv", "path": str(tsv)} and meta["feature_dim"] == D
    assert (run / "eval" / "val_seen" / "metrics.json").is_file()


def test_wrong_shapes_missing_keys_and_bad_options_are_named(image_files, tmp_path):
    import h5py

    data_dir, tsv, h5, feats = image_files
    keys = list(feats)
    short = tmp_path / "short.tsv"  # one row of (36, 100) among (36, 512) rows
    lines = tsv.read_text().splitlines()
    s, v = keys[1]
    bad = base64.b64encode(np.zeros((36, 100), np.float32).tobytes()).decode()
    short.write_text("\n".join([lines[0], f"{s}\t{v}\t640\t480\t60\t{bad}"] + lines[2:]) + "\n")
    with pytest.raises(DataError, match=rf"short.tsv \[line 2 \({s}_{v}\)\].*\(36, 100\), expected \(36, 512\)"):
        open_features(data_dir, {"kind": "tsv", "path": str(short)})
    missing = tmp_path / "missing.hdf5"  # the start of a training episode left out
    first = DataDir(data_dir).episodes("train")[0]
    gone = (first.scan, first.start)
    with h5py.File(missing, "w") as f:
        for (s, v), x in feats.items():
            if (s, v) != gone:
                f.create_dataset(f"{s}_{v}", data=x)
    with pytest.raises(DataError, match=rf"missing.hdf5 \[{gone[0]}_{gone[1]}\]: missing features"):
        train(load_config(SMOKE, SHORT + [f"features={{kind: hdf5, path: {missing}}}"]), tmp_path / "r1", quiet=True)
    wide = tmp_path / "wide.hdf5"
    with h5py.File(wide, "w") as f:
        f.create_dataset(f"{keys[0][0]}_{keys[0][1]}", data=np.zeros((12, D), np.float32))
    with pytest.raises(DataError, match=rf"wide.hdf5 \[{keys[0][0]}_{keys[0][1]}\]: dataset must have shape \(36, D\)"):
        open_features(data_dir, {"kind": "hdf5", "path": str(wide)})
    with pytest.raises(ValueError, match="config features.kind='resnet' is invalid"):
        load_config(SMOKE, ["features={kind: resnet}"])
    with pytest.raises(ValueError, match=r"unknown key 'features\.file' \(known: kind, path\)"):
        load_config(SMOKE, ["features={kind: tsv, file: x.tsv}"])
    with pytest.raises(FileNotFoundError, match="config features.path: .*nope.tsv is not a file"):
        train(load_config(SMOKE, SHORT + [f"features={{kind: tsv, path: {tmp_path / 'nope.tsv'}}}"]), tmp_path / "r2",
              quiet=True)
