"""FeatureStore back-ends on files the tests make: objects, R2R TSV, HDF5; and their errors."""

from __future__ import annotations

import base64
import json

import h5py
import numpy as np
import pytest

from vlndist.data import DataDir, DataError
from vlndist.data.features import AREA_SCALE, FeatureStore, object_tokens, object_vocabulary, token_bucket


def write_objects(root, boxes_by_vp):
    (root / "objects").mkdir(exist_ok=True)
    for vp, objs in boxes_by_vp.items():
        (root / "objects" / f"tiny_{vp}.json").write_text(json.dumps({vp: objs}))


def test_object_tokens_normalisation():
    assert object_tokens("Bath#Cabinet") == ["bath", "cabinet"]
    assert object_tokens("bath#cabinet", "drop") == ["cabinet"]
    assert object_tokens("bath#cabinet", "join") == ["bath#cabinet"]
    assert object_tokens("sofa", "drop") == ["sofa"]
    assert token_bucket("sofa", 256) == token_bucket("sofa", 256) < 256


def test_objects_backend_weights_by_box_area(tiny):
    sofa = {"name": "sofa", "visible_pos": [0, 13], "bbox2d": [[0, 0, 320, 240], [10, 10, 64, 48]]}
    cab = {"name": "bath#cabinet", "visible_pos": [13], "bbox2d": [[0, 0, 640, 480]]}
    write_objects(tiny, {v: ({"1": sofa, "2": cab} if v == "a" else {}) for v in "abcde"})
    store = FeatureStore.open(tiny, "objects", dim=64)
    scan = DataDir(tiny).scan("tiny")
    store.validate([scan])
    f = store.get("tiny", "a")
    assert f.shape == (36, 64) and f.dtype == np.float32
    s, b, c = token_bucket("sofa", 64), token_bucket("bath", 64), token_bucket("cabinet", 64)
    value = lambda area: np.log1p(AREA_SCALE * area)  # noqa: E731
    assert f[0, s] == pytest.approx(value(0.25), rel=1e-6)  # a quarter of the image
    assert f[13, s] == pytest.approx(value(0.01), rel=1e-6)
    assert f[13, b] == pytest.approx(value(1.0 + (0.01 if b == s else 0)), rel=1e-6) and f[13, c] >= value(1.0) - 1e-5
    assert store.gather(scan, [scan.index["b"]]).sum() == 0
    # cached: the second open memory-maps the same file
    again = FeatureStore.open(tiny, "objects", dim=64)
    assert isinstance(again.array, np.memmap) and np.array_equal(again.get("tiny", "a"), f)


def test_objects_presence_weighting_and_room_prefix_options(tiny):
    sofa = {"name": "sofa", "visible_pos": [0, 13], "bbox2d": [[0, 0, 320, 240], [10, 10, 64, 48]]}
    cab = {"name": "bath#cabinet", "visible_pos": [13], "bbox2d": [[0, 0, 640, 480]]}
    write_objects(tiny, {v: ({"1": sofa, "2": cab} if v == "a" else {}) for v in "abcde"})
    vocab = object_vocabulary(tiny / "objects", ["tiny"], dim=8, room_prefix="drop")
    assert vocab == {"cabinet": 0, "sofa": 1}  # "bath" is gone with its prefix (ties: alphabetical)
    f = FeatureStore.open(tiny, "objects", dim=8, vocab=vocab, room_prefix="drop", weighting="presence").get("tiny", "a")
    assert f[0, 1] == f[13, 1] == 1.0 and f[13, 0] == 1.0  # seen: 1 whatever the box size
    assert f[0, 0] == 0.0 and f.sum() == 3.0  # unseen: 0; nothing else set (no unknown bucket used)
    area = FeatureStore.open(tiny, "objects", dim=8, vocab=vocab, room_prefix="drop").get("tiny", "a")
    assert area[13, 1] < area[0, 1] < area[13, 0]  # the default weighs by area: a different cached array
    with pytest.raises(ValueError, match="weighting must be one of"):
        FeatureStore.open(tiny, "objects", dim=8, weighting="count")


def test_objects_vocabulary_from_train_scans_has_no_collisions_and_an_unknown_bucket(tiny):
    sofa = {"name": "sofa", "visible_pos": [0], "bbox2d": [[0, 0, 320, 240]]}
    cab = {"name": "bath#cabinet", "visible_pos": [13], "bbox2d": [[0, 0, 640, 480]]}
    write_objects(tiny, {v: ({"1": sofa, "2": cab} if v == "a" else {"1": sofa}) for v in "abcde"})
    vocab = object_vocabulary(tiny / "objects", ["tiny"], dim=3)
    assert vocab == {"sofa": 0, "bath": 1}  # most frequent first, capped at dim - 1; "cabinet" left out
    assert object_vocabulary(tiny / "objects", ["other"], dim=8) == {}  # only the named scans count
    f = FeatureStore.open(tiny, "objects", dim=3, vocab=vocab).get("tiny", "a")
    assert f[0, 0] == pytest.approx(np.log1p(AREA_SCALE * 0.25), rel=1e-6)
    assert f[13, 1] == pytest.approx(np.log1p(AREA_SCALE), rel=1e-6) and f[13, 2] == f[13, 1]  # cabinet: unknown
    with pytest.raises(ValueError, match="unknown bucket"):
        FeatureStore.open(tiny, "objects", dim=3, vocab={"sofa": 2})


def test_objects_backend_missing_viewpoint_and_bad_record(tiny):
    write_objects(tiny, {v: {} for v in "abcd"})  # e is included but has no file
    store = FeatureStore.open(tiny, "objects", dim=16)
    with pytest.raises(DataError, match=r"objects \[tiny_e\]: missing features of an included viewpoint"):
        store.validate([DataDir(tiny).scan("tiny")])
    write_objects(tiny, {"e": {"9": {"name": "lamp", "visible_pos": [40], "bbox2d": [[0, 0, 1, 1]]}}})
    with pytest.raises(DataError, match=r"tiny_e\.json \[tiny_e object 9\]: bad object annotation: view index 40"):
        FeatureStore.open(tiny, "objects", dim=16)


def _tsv_row(scan, vp, feats):
    return "\t".join([scan, vp, "640", "480", "60", base64.b64encode(feats.astype(np.float32).tobytes()).decode()])


def test_tsv_backend_round_trip_and_corrupt_rows(tmp_path):
    rng = np.random.default_rng(0)
    feats = {v: rng.normal(size=(36, 8)).astype(np.float32) for v in "abc"}
    path = tmp_path / "f.tsv"
    path.write_text("\n".join(_tsv_row("tiny", v, x) for v, x in feats.items()) + "\n")
    store = FeatureStore.open(None, "tsv", path=path)
    assert store.dim == 8 and np.array_equal(store.get("tiny", "b"), feats["b"])
    bad = tmp_path / "bad.tsv"
    bad.write_text(_tsv_row("tiny", "a", feats["a"]) + "\n" + _tsv_row("tiny", "b", feats["b"][:, :4]) + "\n")
    with pytest.raises(DataError, match=r"bad\.tsv \[line 2 \(tiny_b\)\]: features have shape \(36, 4\)"):
        FeatureStore.from_tsv(bad)
    bad.write_text("tiny\tc\t640\t480\t60\t!!notbase64!!\n")
    with pytest.raises(DataError, match=r"\[line 1 \(tiny_c\)\]: features are not valid base64"):
        FeatureStore.from_tsv(bad)
    nan = feats["a"].copy()
    nan[3, 3] = np.nan
    bad.write_text(_tsv_row("tiny", "n", nan) + "\n")
    with pytest.raises(DataError, match=r"\[tiny_n\]: features hold NaN"):
        FeatureStore.from_tsv(bad)


def test_hdf5_backend_lazy_and_shape_errors(tiny):
    (tiny / "features").mkdir()
    path = tiny / "features" / "vit.hdf5"
    with h5py.File(path, "w") as f:
        for v in "abcde":
            f[f"tiny_{v}"] = np.full((36, 4), ord(v), dtype=np.float32)
        f["tiny_bad"] = np.zeros((36, 5), dtype=np.float32)
    store = FeatureStore.open(tiny, "hdf5")
    scan = DataDir(tiny).scan("tiny")
    store.validate([scan])
    got = store.gather(scan, np.array([[scan.index["a"], scan.index["c"]]]))
    assert got.shape == (1, 2, 36, 4) and got[0, 1, 0, 0] == ord("c")
    with pytest.raises(DataError, match=r"vit\.hdf5 \[tiny_bad\]: dataset has shape \(36, 5\), expected \(36, 4\)"):
        store.get("tiny", "bad")
    with pytest.raises(KeyError, match="no features for tiny_zz"):
        store.get("tiny", "zz")


def test_unknown_backend_is_named(tiny):
    with pytest.raises(ValueError, match="unknown feature back-end 'resnet'"):
        FeatureStore.open(tiny, "resnet")
