"""The data layer on hand-built files: scans, caching, episodes, splits, tokenizer, data check errors."""

from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest

from vlndist.cli import main
from vlndist.data import DataDir, DataError, Scan
from vlndist.data import geometry
from vlndist.data.check import check_data_dir
from vlndist.data.paths import cache_dir
from vlndist.data.tokenizer import Vocabulary, tokenize


def test_scan_arrays_and_geometry(tiny):
    scan = DataDir(tiny).scan("tiny")
    a, b, c, d, e, f = (scan.index[v] for v in "abcdef")
    assert scan.num_viewpoints == 6 and scan.num_edges == 6  # three undirected edges
    assert sorted(scan.neighbours(b).tolist()) == sorted([a, c, d])
    assert scan.distances[a, c] == pytest.approx(4.0)
    assert scan.distances[a, d] == pytest.approx(2 + math.sqrt(5))  # 3-D edge length
    # isolated and excluded viewpoints: infinite distances and no next hop, never a crash
    assert math.isinf(scan.distances[a, e]) and scan.next_hop[a, e] == -1
    assert scan.shortest_path(a, e) == [] and scan.shortest_path(a, d) == [a, b, d]
    assert scan.next_hop[a, a] == a and scan.distances[e, e] == 0
    assert not scan.included[f] and len(scan.neighbours(f)) == 0
    # heading 0 faces +y; d is to the right of b (+x): heading pi/2, elevation atan2(1, 2)
    row = scan.neighbours(b).tolist()
    k = scan.nbr_ptr[b] + row.index(d)
    assert scan.nbr_heading[k] == pytest.approx(math.pi / 2)
    assert scan.nbr_elevation[k] == pytest.approx(math.atan2(1, 2))
    assert scan.nbr_view[k] == 12 + 3 + 12  # heading col 3, elevation 26.6 deg -> upper row
    # nearest_view order at b: c (view 12, ahead), d (view 27), a (view 18, behind)... sorted by view index
    views = scan.nbr_view[scan.nbr_ptr[b]:scan.nbr_ptr[b + 1]].tolist()
    assert views == sorted(views)
    # avast order: by |heading wrapped to [-pi, pi]|: c (0), d (pi/2), a (pi)
    assert scan.avast_order(b).tolist() == [c, d, a]


def test_geometry_conventions():
    assert geometry.view_heading(13) == pytest.approx(math.radians(30))
    assert geometry.view_elevation(5) == pytest.approx(math.radians(-30))
    assert geometry.view_elevation(30) == pytest.approx(math.radians(30))
    h, e = geometry.heading_elevation(np.zeros(3), np.array([-1.0, 0.0, 0.0]))
    assert h == pytest.approx(3 * math.pi / 2) and e == 0  # left of +y is heading 270 deg
    assert geometry.nearest_view(math.radians(350), 0.0) == 12  # wraps to column 0
    f = geometry.angle_feature(math.pi / 2, 0.0)
    assert f.shape == (128,) and f[:4].tolist() == pytest.approx([1, 0, 0, 1], abs=1e-6)
    assert np.array_equal(f[:4], f[124:])


def test_scan_cache_is_outside_the_data_dir_and_keyed_by_content(tiny, monkeypatch, tmp_path):
    monkeypatch.setenv("VLNDIST_CACHE", str(tmp_path / "cache"))
    path = tiny / "connectivity" / "tiny_connectivity.json"
    # the data directory may be read-only
    for p in (path, path.parent, tiny):
        os.chmod(p, stat.S_IRUSR | stat.S_IXUSR | (stat.S_IRUSR if p == path else 0))
    try:
        first = Scan.load(path)
        entries = list((tmp_path / "cache" / "scans").glob("tiny-*.npz"))
        assert len(entries) == 1
        second = Scan.load(path)
        assert np.array_equal(first.distances, second.distances) and second.index == first.index
    finally:
        for p in (tiny, path.parent, path):
            os.chmod(p, 0o755 if p.is_dir() else 0o644)
    assert sorted(os.listdir(tiny / "connectivity")) == ["tiny_connectivity.json"]
    # new content -> a new key (the old entry is not reused)
    recs = json.loads(path.read_text())
    recs[2]["pose"][7] = 5.0  # move c
    path.write_text(json.dumps(recs))
    moved = Scan.load(path)
    assert len(list((tmp_path / "cache" / "scans").glob("tiny-*.npz"))) == 2
    assert moved.distances[moved.index["a"], moved.index["c"]] == pytest.approx(5.0)


def test_damaged_cache_entry_is_rebuilt(tiny):
    path = tiny / "connectivity" / "tiny_connectivity.json"
    Scan.load(path)
    for entry in cache_dir("scans").glob("tiny-*.npz"):
        entry.write_bytes(b"not an npz")
    again = Scan.load(path)
    assert again.distances[again.index["a"], again.index["c"]] == pytest.approx(4.0)


def test_episodes_one_record_per_instruction_and_test_format(tiny):
    data = DataDir(tiny)
    train = data.episodes("train")
    assert [e.instr_id for e in train] == ["1_0", "1_1"]
    assert train[0].path == ("a", "b", "c") and train[0].distance == 4.0 and train[0].goal == "c"
    test = data.episodes("test")
    assert test[0].distance is None and test[0].path == ("c",) and test[0].goal is None
    assert set(data.splits()) == {"train", "val_seen", "test"}


def test_derived_splits_from_scan_list(tiny):
    (tiny / "splits").mkdir()
    (tiny / "splits" / "dev_unseen_scans.txt").write_text("tiny\n")
    data = DataDir(tiny)
    assert {e.instr_id for e in data.episodes("dev_unseen")} == {"1_0", "1_1", "2_0", "2_1", "2_2"}
    assert data.episodes("train_rest") == [] and data.episodes("val_seen_rest") == []
    assert len(data.episodes("train")) == 2  # 'train' still means the whole file
    with pytest.raises(DataError, match="no annotation file for split 'val_unseen'"):
        data.episodes("val_unseen")


def test_tokenizer_vocabulary_round_trip(tmp_path):
    texts = ["Walk past the sofa, then stop.", "walk to the sofa", "Stop at the bed!"]
    assert tokenize(texts[0]) == ["walk", "past", "the", "sofa", ",", "then", "stop", "."]
    vocab = Vocabulary.build(texts, min_count=2)
    assert vocab.itos[:4] == ["[PAD]", "[UNK]", "[CLS]", "[EOS]"]
    assert set(vocab.itos[4:]) == {"walk", "the", "sofa", "stop"}
    ids, n = vocab.encode("walk to the kitchen", max_length=6)
    assert n == 6 and ids[0] == vocab.cls_id and ids[-1] == vocab.eos_id and vocab.unk_id in ids
    short, n2 = vocab.encode("stop", max_length=6)
    assert n2 == 3 and short.tolist()[3:] == [0, 0, 0]
    vocab.save(tmp_path / "vocab.json")
    again = Vocabulary.load(tmp_path / "vocab.json")
    assert again.itos == vocab.itos and again.max_length == vocab.max_length
    (tmp_path / "bad.json").write_text('{"words": ["x"]}')
    with pytest.raises(DataError, match="not a vlndist vocabulary"):
        Vocabulary.load(tmp_path / "bad.json")


def test_data_check_passes_and_counts(tiny, capsys):
    report = check_data_dir(tiny)
    assert report.ok, report.errors
    assert report.scans["scans"] == 1 and report.scans["isolated"] == 1 and report.scans["edges"] == 3
    assert report.scans["disconnected_scans"] == 1
    assert report.splits["val_seen"] == {"episodes": 1, "instructions": 3, "scans": 1}
    assert main(["data", "check", "--data", str(tiny)]) == 0
    assert "OK" in capsys.readouterr().out


@pytest.mark.parametrize("mutate, expected", [
    (lambda t: t[:-7], "R2R_val_seen.json: not valid JSON"),
    (lambda t: t.replace('"d"]', '"zz"]'), "[path_id 2]: unknown viewpoint 'zz'"),
    (lambda t: t.replace('["a", "b", "d"]', '["a", "d"]'), "[path_id 2]: path jumps from 'a' to 'd'"),
    (lambda t: t.replace('"distance": 4.24', '"distance": 4.5'), "[path_id 2]: distance 4.5 differs"),
    (lambda t: t.replace('"heading": 1.0', '"heading": "north"'), "[record 0 (path_id 2)]: heading must be a finite number"),
    (lambda t: t.replace('"scan": "tiny", ', ''), "[record 0]: missing field 'scan'"),
])
def test_data_check_names_what_is_wrong(tiny, capsys, mutate, expected):
    path = tiny / "annotations" / "R2R_val_seen.json"
    path.write_text(mutate(path.read_text()))
    assert main(["data", "check", "--data", str(tiny)]) == 1
    out = capsys.readouterr().out
    assert expected in out, out


def test_bad_connectivity_is_named(tiny, capsys):
    path = tiny / "connectivity" / "tiny_connectivity.json"
    recs = json.loads(path.read_text())
    del recs[3]["pose"]
    path.write_text(json.dumps(recs))
    assert main(["data", "check", "--data", str(tiny)]) == 1
    assert "tiny_connectivity.json [record 3]: missing field 'pose'" in capsys.readouterr().out
    with pytest.raises(DataError, match="missing field 'pose'"):
        DataDir(tiny).scan("tiny")


def test_not_a_data_dir(tmp_path, capsys):
    assert main(["data", "check", "--data", str(tmp_path)]) == 1
    assert "no connectivity/ folder" in capsys.readouterr().out
