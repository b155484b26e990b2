"""Trusted files are checked like untrusted input: a NaN, out-of-range or mistyped value in a data file, a saved
policy, a checkpoint or a replay snapshot is an error naming the file and the record or key, never a silent
NaN, a traceback or a wrong value."""

from __future__ import annotations

import errno
import functools
import json
import re
from pathlib import Path

import h5py
import msgpack
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file

from vlndist.cli import main
from vlndist.data import DataDir, DataError
from vlndist.data.check import check_data_dir
from vlndist.data.features import FeatureStore

from test_features import write_objects

ROOT = Path(__file__).resolve().parents[1]


# --- 1. non-finite and out-of-range values ----------------------------------------------------------------
def _saved_policy(tmp_path) -> Path:
    from vlndist.data.tokenizer import Vocabulary
    from vlndist.models import build_policy

    vocab = Vocabulary.build(["walk past the sofa", "stop at the lamp"])
    torch.manual_seed(0)
    policy = build_policy("tree_transformer", {"hidden": 16, "heads": 2, "ffn": 32, "language_layers": 1,
                                               "cross_layers": 1}, len(vocab), 8)
    policy.save(tmp_path / "policy", vocab, {"feature_options": {"dim": 8}})
    return tmp_path / "policy"


def test_a_nan_weight_in_a_saved_policy_is_a_data_error(tmp_path):
    from vlndist.models import load_policy

    path = _saved_policy(tmp_path)
    load_policy(path)
    weights = load_file(str(path / "weights.safetensors"))
    name = sorted(k for k, v in weights.items() if v.is_floating_point() and v.numel() > 1)[0]
    weights[name].view(-1)[1] = float("nan")
    save_file(weights, str(path / "weights.safetensors"))
    with pytest.raises(DataError, match=rf"weights\.safetensors.*{re.escape(name)}.*NaN"):
        load_policy(path)
    weights[name].view(-1)[1] = float("inf")
    save_file(weights, str(path / "weights.safetensors"))
    with pytest.raises(DataError, match="weights.safetensors"):
        load_policy(path)


@pytest.mark.parametrize("box, expected", [
    ("[NaN, 0, 10, 10]", "bbox2d"),
    ("[0, 0, -5, 10]", "bbox2d"),
    ("[0, 0, 1e308, 1e308]", "bbox2d"),
    ("[600, 0, 100, 10]", "640x480"),
    ("[0, 0, 10, Infinity]", "bbox2d"),
    ('[0, 0, "10", 10]', "bbox2d"),
    ("[0, 0, 10]", "bbox2d"),
    ("[0, 0, 1" + "0" * 400 + ", 1]", "bbox2d"),
])
def test_a_bad_bbox2d_is_an_error_of_the_objects_backend_and_of_data_check(tiny, capsys, box, expected):
    good = {"name": "sofa", "visible_pos": [0], "bbox2d": [[0, 0, 320, 240]]}
    write_objects(tiny, {v: ({"1": good} if v == "a" else {}) for v in "abcde"})
    assert check_data_dir(tiny).ok
    path = tiny / "objects" / "tiny_b.json"
    path.write_text('{"b": {"7": {"name": "lamp", "visible_pos": [3], "bbox2d": [%s]}}}' % box)
    with pytest.raises(DataError, match=rf"tiny_b\.json \[tiny_b object 7\].*{expected}"):
        FeatureStore.open(tiny, "objects", dim=16)
    report = check_data_dir(tiny)
    assert not report.ok and any("tiny_b.json" in e and "object 7" in e and expected in e for e in report.errors), \
        report.errors
    assert main(["data", "check", "--data", str(tiny)]) == 1
    assert "tiny_b.json [tiny_b object 7]" in capsys.readouterr().out


def test_data_check_checks_the_feature_files(tiny):
    scan = DataDir(tiny).scan("tiny")
    (tiny / "features").mkdir()
    with h5py.File(tiny / "features" / "clip.hdf5", "w") as f:
        for v in scan.viewpoint_ids.tolist():
            x = np.ones((36, 4), np.float32)
            if v == "c":
                x[5, 2] = np.nan
            f.create_dataset(f"tiny_{v}", data=x)
    report = check_data_dir(tiny)
    assert not report.ok and any("clip.hdf5" in e and "tiny_c" in e and "NaN" in e for e in report.errors), \
        report.errors


# --- 2. checkpoints: checksums, fallback, stray directories --------------------------------------------------
class _Learner:
    """What save_checkpoint reads of a learner."""

    def __init__(self, step):
        self.version, self.updates, self.step = step, step, step

    def weights(self):
        return {"w": torch.arange(256, dtype=torch.float32) * self.step}

    def state(self):
        return {"optimizer": {"state": {}, "param_groups": []}, "moments": torch.arange(512, dtype=torch.float32)}


def _save(run, step):
    from learner.checkpoint import save_checkpoint

    return save_checkpoint(run, step, _Learner(step), {"best": None, "best_sr": 0.5, "run_id": "r1", "episodes": 8 * step,
                                                       "replay": None})


def _flip(path: Path, needle: bytes) -> None:
    data = bytearray(path.read_bytes())
    at = data.find(needle)
    assert at > 0
    data[at] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("file, needle", [
    ("weights.safetensors", (np.arange(256, dtype=np.float32) * 6)[200:204].tobytes()),
    ("optimizer.pt", np.arange(512, dtype=np.float32)[300:304].tobytes()),
])
def test_a_bit_flip_in_a_checkpoint_falls_back_to_the_previous_one(tmp_path, capsys, file, needle):
    from learner.checkpoint import load_checkpoint

    run = tmp_path / "run"
    _save(run, 3)
    newest = _save(run, 6)
    _flip(newest / file, needle)
    d, meta = load_checkpoint(run)
    assert d.name == "step-3" and meta["step"] == 3 and torch.equal(meta["weights"]["w"], _Learner(3).weights()["w"])
    err = capsys.readouterr().err
    assert "warning" in err and str(newest / file) in err, err


def test_stray_and_unverified_checkpoint_directories(tmp_path, capsys):
    from learner.checkpoint import load_checkpoint

    run = tmp_path / "run"
    _save(run, 3)
    (run / "checkpoints" / "step-foo").mkdir()
    (run / "checkpoints" / "step-").mkdir()
    d, meta = load_checkpoint(run)
    assert d.name == "step-3"
    err = capsys.readouterr().err
    assert "step-foo" in err and "ignored" in err, err
    _save(run, 6)  # pruning the oldest leaves the stray directories alone
    _save(run, 9)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-", "step-6", "step-9", "step-foo"]
    # a checkpoint written without a manifest (an older vlndist) still loads, reported as unverified
    (run / "checkpoints" / "step-9" / "manifest.json").unlink()
    d, meta = load_checkpoint(run)
    assert d.name == "step-9"
    assert "unverified" in capsys.readouterr().err
    # a damaged manifest is a corrupt checkpoint
    (run / "checkpoints" / "step-9" / "manifest.json").write_text("{not json")
    d, meta = load_checkpoint(run)
    assert d.name == "step-6"
    assert "manifest.json" in capsys.readouterr().err


def test_a_checkpoint_replaces_a_corrupt_one_of_the_same_step(tmp_path):
    from learner.checkpoint import load_checkpoint

    run = tmp_path / "run"
    _save(run, 3)
    newest = _save(run, 6)
    _flip(newest / "weights.safetensors", (np.arange(256, dtype=np.float32) * 6)[200:204].tobytes())
    assert load_checkpoint(run)[0].name == "step-3"
    _save(run, 6)  # the resumed run writes step 6 again
    d, meta = load_checkpoint(run)
    assert d.name == "step-6" and torch.equal(meta["weights"]["w"], _Learner(6).weights()["w"])


def test_a_full_disk_during_a_checkpoint_is_a_clear_error_and_leaves_no_half_checkpoint(tmp_path, monkeypatch):
    import learner.checkpoint as ckpt

    run = tmp_path / "run"
    _save(run, 3)

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ckpt.torch, "save", full)
    with pytest.raises(OSError, match=r"step-6.*disk may be full") as e:
        _save(run, 6)
    assert e.value.errno == errno.ENOSPC
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["step-3"]  # no temporary directory either
    monkeypatch.undo()
    assert ckpt.load_checkpoint(run)[0].name == "step-3"


# --- 3. mistyped fields are named ----------------------------------------------------------------------------
@pytest.mark.parametrize("key, value, expected", [
    ("height", None, "'height'"),
    ("height", "tall", "'height'"),
    ("height", 10 ** 400, "'height'"),
    ("included", "no", "'included'"),
    ("included", 1, "'included'"),
    ("unobstructed", ["yes"] * 6, "'unobstructed'"),
    ("visible", [1] * 6, "'visible'"),
    ("pose", [True] * 16, "'pose'"),
])
def test_a_mistyped_connectivity_field_names_the_file_record_and_key(tiny, capsys, key, value, expected):
    path = tiny / "connectivity" / "tiny_connectivity.json"
    recs = json.loads(path.read_text())
    recs[2][key] = value
    path.write_text(json.dumps(recs))
    with pytest.raises(DataError, match=rf"tiny_connectivity\.json \[record 2 \(c\)\]: .*{expected}"):
        DataDir(tiny).scan("tiny")
    assert main(["data", "check", "--data", str(tiny)]) == 1
    assert "tiny_connectivity.json [record 2 (c)]" in capsys.readouterr().out


@pytest.mark.parametrize("key", ["vocab", "config", "feature_dim"])
def test_a_policy_json_without_a_key_names_it(tmp_path, capsys, key):
    from vlndist.models import load_policy

    path = _saved_policy(tmp_path)
    meta = json.loads((path / "policy.json").read_text())
    del meta[key]
    (path / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=rf"policy\.json: .*'{key}'"):
        load_policy(path)
    meta[key] = "x"
    (path / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=rf"policy\.json: .*'{key}'"):
        load_policy(path)


def test_a_gold_path_step_off_the_graph_is_reported_per_split(tiny, capsys):
    from vlndist.data.check import gold_path_jumps, warn_gold_path_jumps

    path = tiny / "annotations" / "R2R_train.json"
    recs = json.loads(path.read_text())
    recs[0]["path"] = ["a", "c"]  # a and c are 4 m apart, not joined by an edge
    recs.append({**recs[0], "path_id": 7, "path": ["a", "b", "d", "c"]})
    path.write_text(json.dumps(recs))
    data = DataDir(tiny)
    jumps = gold_path_jumps(data, "train")
    assert [(j.path_id, j.step, j.source, j.target) for j in jumps] == [(1, 0, "a", "c"), (7, 2, "d", "c")]
    assert gold_path_jumps(data, "val_seen") == []
    counts = warn_gold_path_jumps(data, ["train", "val_seen", "train"])
    assert counts == {"train": 2, "val_seen": 0}
    err = capsys.readouterr().err
    assert err.count("warning") == 1 and "R2R_train.json" in err and "2 gold path steps" in err, err
    assert "path_id 1" in err and "'a' -> 'c'" in err
    # what vlndist data check reports for the same file
    report = check_data_dir(tiny)
    assert sum("not joined by an edge" in e for e in report.errors) == 2


def test_training_warns_of_gold_path_steps_off_the_graph(tiny, tmp_path, capsys):
    from learner.config import load_config
    from learner.setup import prepare_run

    good = {"name": "sofa", "visible_pos": [0], "bbox2d": [[0, 0, 320, 240]]}
    write_objects(tiny, {v: {"1": good} for v in "abcde"})
    path = tiny / "annotations" / "R2R_train.json"
    recs = json.loads(path.read_text())
    recs[0]["path"] = ["a", "c"]
    path.write_text(json.dumps(recs))
    config = load_config(ROOT / "configs" / "smoke.yaml", [f"data={tiny}", "select_split=val_seen",
                                                           "eval_splits=[val_seen]"])
    prepare_run(config, tmp_path / "run")
    err = capsys.readouterr().err
    assert "warning" in err and "R2R_train.json" in err and "1 gold path step" in err, err


# --- 4. replay snapshots: any malformed content is a ValueError naming the file ------------------------------
@functools.lru_cache(maxsize=1)
def _body() -> dict:
    """A real snapshot body (a replay of 20 episodes, demonstrations and stored states among them)."""
    from test_replay import filled

    from vlndist.replay.codec import unseal

    return unseal(filled(n=20).snapshot_bytes(), "snapshot", 1)


def _draw_field(data, body):
    """A field of ``body`` (its path and value), drawn level by level: each map key or list entry of a level
    is as likely as the others, so the few top-level fields (config, counters, rng) come up as often as the
    long columns."""
    at, node = (), body
    while isinstance(node, (dict, list)) and node and data.draw(st.integers(0, 9), label="descend"):
        key = data.draw(st.sampled_from(list(node) if isinstance(node, dict) else list(range(len(node)))), label="key")
        at, node = at + (key,), node[key]
    return at, node


_INTS = st.sampled_from([-1, -2 ** 63, 2 ** 31, 2 ** 32, 2 ** 40, 2 ** 63 - 1, 2 ** 63, 2 ** 64 - 1]) \
    | st.integers(-2 ** 63, 2 ** 64 - 1)
_STRINGS = st.sampled_from(["-1", str(2 ** 64), str(2 ** 200), "", "nan", "1e9", "<i8", "|O"]) | st.text(max_size=6)


def _like(node):
    """Hostile values of the same kind as ``node`` (an int for an int ...)."""
    if isinstance(node, bool):
        return st.booleans() | _INTS
    if isinstance(node, int):
        return _INTS | st.booleans() | st.floats()
    if isinstance(node, float):
        return st.floats() | _INTS
    if isinstance(node, str):
        return _STRINGS
    if isinstance(node, bytes):
        return st.binary(max_size=64)
    if isinstance(node, list):
        return st.lists(_LEAVES, max_size=4) | st.just(node[:-1]) | st.just(node + node[-1:])
    return _LEAVES


def _replaced(o, at, value):
    if not at:
        return value
    if isinstance(o, dict):
        return {**o, at[0]: _replaced(o[at[0]], at[1:], value)}
    out = list(o)
    out[at[0]] = _replaced(o[at[0]], at[1:], value)
    return out


def _sealed(payload: bytes) -> bytes:
    import zlib

    from vlndist.replay.codec import MAGIC

    return msgpack.packb({"magic": MAGIC, "kind": "snapshot", "version": 1, "crc32": zlib.crc32(payload),
                          "body": payload}, use_bin_type=True)


_LEAVES = (st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 64 - 1)
           | st.sampled_from([-1, 0, 1, 2, 64, 2 ** 31, 2 ** 32 - 1, 2 ** 40, 2 ** 63 - 1, 2 ** 63, 2 ** 64 - 1])
           | st.floats() | st.text(max_size=6) | st.sampled_from(["-1", "1e9", "99999999999999999999999", "<i4"])
           | st.binary(max_size=24))
_VALUES = st.recursive(_LEAVES, lambda inner: st.lists(inner, max_size=4)
                       | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=12)


def _assert_named_value_error(tmp_path, data: bytes) -> None:
    from vlndist.replay import RecurrentReplay

    path = tmp_path / "replay.msgpack"
    path.write_bytes(data)
    try:
        RecurrentReplay(1).load_snapshot(path)
    except ValueError as e:
        assert str(path) in str(e), e
    try:
        RecurrentReplay.from_snapshot(data)
    except ValueError:
        pass


SETTINGS = settings(max_examples=300, deadline=None, derandomize=True, database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@SETTINGS
@given(data=st.data())
def test_snapshot_bodies_with_a_field_replaced_raise_only_a_named_value_error(tmp_path, data):
    at, node = _draw_field(data, _body())
    value = data.draw(_like(node) | _VALUES, label="value")
    body = _replaced(_body(), at, value)
    if not isinstance(body, dict):
        body = {"body": body}
    _assert_named_value_error(tmp_path, _sealed(msgpack.packb(body, use_bin_type=True)))


@SETTINGS
@given(data=st.data())
def test_snapshot_payloads_with_bytes_changed_raise_only_a_named_value_error(tmp_path, data):
    payload = bytearray(msgpack.packb(_body(), use_bin_type=True))
    for _ in range(data.draw(st.integers(1, 4), label="edits")):
        i = data.draw(st.integers(0, len(payload) - 1), label="at")
        payload[i] = data.draw(st.integers(0, 255), label="byte")
    if data.draw(st.booleans(), label="truncate"):
        payload = payload[:data.draw(st.integers(0, len(payload)), label="length")]
    _assert_named_value_error(tmp_path, _sealed(bytes(payload)))


_KEYS = st.sampled_from(["config", "counters", "next_id", "rng", "agent", "demo"]) | st.text(max_size=4)


@SETTINGS
@given(body=st.dictionaries(_KEYS, _VALUES, max_size=7))
def test_random_snapshot_bodies_raise_only_a_named_value_error(tmp_path, body):
    _assert_named_value_error(tmp_path, _sealed(msgpack.packb(body, use_bin_type=True)))


def test_restore_latest_sets_a_hostile_snapshot_aside_and_restores_the_older_one(tmp_path):
    from test_replay import filled

    from vlndist.replay import RecurrentReplay
    from vlndist.replay.codec import seal

    older = filled(n=10)
    older.save_snapshot_in(tmp_path)
    rp = filled(n=20)
    newest = rp.save_snapshot_in(tmp_path)
    body = dict(_body(), rng=dict(_body()["rng"], state="-1"))  # a well-sealed body, an impossible RNG state
    newest.write_bytes(seal("snapshot", 1, body))
    with pytest.raises(ValueError, match=re.escape(str(newest))):
        RecurrentReplay(1).load_snapshot(newest)
    back = RecurrentReplay(1)
    report = back.restore_latest(tmp_path, allow_fallback=True)
    assert report.path != newest and len(report.corrupt) == 1 and "rng" in report.corrupt[0][1]
    assert list(back.records()) == list(older.records())
