"""``vlndist eval`` on a tiny trained run: the files it writes, that eval-file scores its results.json to its
metrics.json, the pictures, the forced-error protocol, MLflow logging, bad inputs, --per-house and
--failure-modes (with the synthetic test split's gold); and the ablation benchmark's cache and resume
(benchmarks/ablations.py --quick)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from vlndist import cli
from vlndist.eval import command as evaluate
from vlndist.eval.report import pick_episodes
from vlndist.metrics import ANALYSIS_KEYS, STANDARD_KEYS

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
LIMIT = 48  # instructions per evaluation: enough for every metric, quick on two cores


def eval_main(argv: list[str]) -> int:
    """``vlndist eval ARGV``, with the command line's error handling."""
    return cli.main(["eval", *argv])


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    from learner.config import load_config
    from learner.local import train

    out = tmp_path_factory.mktemp("eval") / "smoke-run"
    train(load_config(ROOT / "configs" / "smoke.yaml", ["time_budget_s=0"]), out, quiet=True)
    return out


@pytest.fixture(scope="module")
def evaluated(run, tmp_path_factory) -> tuple[Path, str]:
    """One ``vlndist eval --sweep`` of the run (all pictures), shared by the tests that read its files."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("eval-out") / "plain"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = eval_main(["--checkpoint", str(run), "--split", "val_seen", "--limit", str(LIMIT), "--sweep",
                            "--sweep-limit", "16", "--out", str(out)])
    assert rc == 0
    return out, buf.getvalue()


def _png_ok(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG, f"{path.name} is not a PNG"
    assert len(data) > 1000, f"{path.name} is suspiciously small ({len(data)} bytes)"
    # the IHDR chunk: width and height, big-endian, right after the signature and the chunk header
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert w > 100 and h > 100, f"{path.name} is {w}x{h}"


def test_eval_writes_table_and_files(evaluated):
    out, stdout = evaluated
    for name in ("metrics.json", "results.json", "eval.json"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["n"] == LIMIT
    for k in STANDARD_KEYS + ANALYSIS_KEYS:
        assert k in m, k
    assert 0.0 <= m["sr"] <= 1.0 and m["tl"] > 0
    results = json.loads((out / "results.json").read_text())
    assert len(results) == LIMIT and all(r["trajectory"] and len(r["trajectory"][0]) == 3 for r in results)
    # the printed table carries the standard metrics and the analyses
    for head in ("SR", "NE", "SPL", "nDTW", "SDTW", "CLS", "#BT", "Iden.nDTW", "dnDTW", "RepErr%", "GetBack%",
                 "BackPrev%"):
        assert head in stdout, head
    info = json.loads((out / "eval.json").read_text())
    assert info["split"] == "val_seen" and info["env"]["forced_errors"] == 0 and info["mlflow_run_id"]


def test_eval_file_scores_results_to_metrics(evaluated, capsys):
    from vlndist.cli import main as cli_main

    out, _ = evaluated
    info = json.loads((out / "eval.json").read_text())
    rc = cli_main(["eval-file", "--data", info["data"], "--split", "val_seen", "--results", str(out / "results.json"),
                   "--allow-missing", "--json"])
    assert rc == 0
    scored = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    mine = json.loads((out / "metrics.json").read_text())
    for k in STANDARD_KEYS:
        assert scored[k] == pytest.approx(mine[k], abs=1e-9), k
    for k in ("backtracks", "get_back_rate", "repeated_error_rate"):
        assert scored[k] == pytest.approx(mine[k], abs=1e-9), k


def test_pictures_are_pngs(evaluated):
    out, _ = evaluated
    pics = sorted(p.name for p in out.glob("*.png"))
    episodes = [p for p in pics if p.startswith("episode-")]
    assert len(episodes) == 3, pics
    for name in ("learning_curves.png", "forced_errors.png", "tree_k.png"):
        assert name in pics, pics
    for name in pics:
        _png_ok(out / name)
    sweeps = json.loads((out / "eval.json").read_text())["sweeps"]
    assert sweeps["forced_errors"]["k"] == list(evaluate.FORCED_ERROR_KS)
    assert len(sweeps["tree_k"]["sr"]) == len(evaluate.TREE_KS)


def test_pictures_and_metrics_logged_to_the_run(evaluated, run):
    from mlflow import MlflowClient

    out, _ = evaluated
    info = json.loads((out / "eval.json").read_text())
    client = MlflowClient(tracking_uri=f"sqlite:///{run / 'mlflow' / 'mlflow.db'}")
    names = {Path(a.path).name for a in client.list_artifacts(info["mlflow_run_id"], f"eval/{out.name}")}
    assert {"metrics.json", "learning_curves.png", "forced_errors.png"} <= names, names
    logged = client.get_run(info["mlflow_run_id"]).data.metrics
    sr = logged["evalcli/val_seen/tree-k5/sr"]
    assert sr == pytest.approx(json.loads((out / "metrics.json").read_text())["sr"])


def test_forced_errors_change_the_protocol(run, evaluated, tmp_path):
    plain, _ = evaluated
    out = tmp_path / "fe2"
    assert eval_main(["--checkpoint", str(run), "--split", "val_seen", "--limit", str(LIMIT),
                          "--forced-errors", "2", "--pictures", "0", "--out", str(out)]) == 0
    walks = {r["instr_id"]: r["trajectory"] for r in json.loads((out / "results.json").read_text())}
    base = {r["instr_id"]: r["trajectory"] for r in json.loads((plain / "results.json").read_text())}
    assert walks.keys() == base.keys()
    # two forced error steps and two forced returns before the first decision: start, e1, e2, e1, start
    for traj in walks.values():
        vps = [s[0] for s in traj]
        assert len(vps) >= 5 and vps[0] == vps[4] and vps[1] == vps[3] and vps[1] != vps[0]
    assert sum(map(len, walks.values())) > sum(map(len, base.values()))
    info = json.loads((out / "eval.json").read_text())
    assert info["env"]["forced_errors"] == 2 and info["env"]["forced_return"] is True
    assert not list(out.glob("episode-*.png"))


def test_no_forced_return_and_panoramic_space(run, tmp_path):
    out = tmp_path / "noret"
    assert eval_main(["--checkpoint", str(run), "--split", "val_seen", "--limit", "8", "--forced-errors", "1",
                          "--no-forced-return", "--action-space", "panoramic", "--pictures", "1",
                          "--out", str(out)]) == 0
    info = json.loads((out / "eval.json").read_text())
    assert info["env"]["action_space"] == "panoramic" and info["env"]["forced_return"] is False
    assert info["env"]["forced_errors"] == 1
    for r in json.loads((out / "results.json").read_text()):
        vps = [s[0] for s in r["trajectory"]]
        assert len(vps) >= 2 and vps[1] != vps[0]


def test_model_uri_with_data(run, tmp_path):
    """A model URI (here a local artifact directory, as MLflow downloads it) with an explicit --data."""
    model = tmp_path / "model"
    shutil.copytree(run / "policy", model / "policy")
    import yaml

    data_dir = yaml.safe_load((run / "config.yaml").read_text())["data"]
    out = tmp_path / "uri-out"
    assert eval_main(["--model-uri", model.as_uri(), "--data", data_dir, "--split", "val_seen", "--limit", "8",
                          "--pictures", "1", "--out", str(out)]) == 0
    assert json.loads((out / "metrics.json").read_text())["n"] == 8
    assert len(list(out.glob("episode-*.png"))) == 1


def test_bad_inputs_give_clear_errors(run, tmp_path, capsys):
    def err(argv):
        assert eval_main(argv) == 2
        return capsys.readouterr().err

    assert "no such run directory" in err(["--checkpoint", str(tmp_path / "nope"), "--split", "val_seen"])
    msg = err(["--checkpoint", str(run), "--split", "val_nowhere"])
    assert "val_nowhere" in msg and "available" in msg
    model = tmp_path / "bare-model"
    shutil.copytree(run / "policy", model / "policy")  # no config.yaml beside it: no data directory known
    assert "pass --data" in err(["--model-uri", model.as_uri(), "--split", "val_seen"])
    assert "--forced-errors" in err(["--checkpoint", str(run), "--split", "val_seen", "--no-forced-return"])
    empty = tmp_path / "empty-run"
    empty.mkdir()
    assert "no saved policy" in err(["--checkpoint", str(empty), "--split", "val_seen"])
    with pytest.raises(SystemExit):  # argparse: a negative K is refused with a usage message
        eval_main(["--checkpoint", str(run), "--split", "val_seen", "--forced-errors", "-1"])
    assert "expected an int >= 0" in capsys.readouterr().err


def test_eval_parser_wires_into_a_cli():
    import argparse

    p = argparse.ArgumentParser(prog="vlndist")
    evaluate.add_eval_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["eval", "--checkpoint", "R", "--split", "val_seen", "--forced-errors", "2",
                         "--tree-k", "all"])
    assert args.func is evaluate.run_eval and args.forced_errors == 2 and args.tree_k == "all"
    with pytest.raises(SystemExit):  # --checkpoint and --model-uri are exclusive
        p.parse_args(["eval", "--checkpoint", "R", "--model-uri", "models:/x@y", "--split", "s"])


def test_pick_episodes_prefers_backtracks():
    recs = [{"instr_id": f"{i}_0", "backtracks": b, "sr": s} for i, (b, s) in enumerate([(0, 1.0), (3, 0.0),
                                                                                          (1, 0.0), (0, 0.0)])]
    chosen = [r["instr_id"] for r in pick_episodes(recs, 3)]
    assert chosen[0] == "1_0" and "0_0" in chosen and len(set(chosen)) == 3


# --- the ablation benchmark ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_ablations_quick_caches_and_resumes(tmp_path):
    """Two variants of one config (Table 2's full model is Table 3's Tree-nDTW row): one training, a shared
    cache entry, then a second invocation that runs nothing."""
    results = tmp_path / "ablations"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "ablations.py"), "--quick", "--results", str(results),
           "--only", "t2_all", "t3_tree_ndtw", "--seeds", "1"]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-3000:]
    assert sorted(str(p.relative_to(results)) for p in results.glob("*/*.json")) == [
        "t2_all/seed-0.json", "t3_tree_ndtw/seed-0.json"]
    assert "t3_tree_ndtw seed 0: cached" in first.stdout and "shared with t2_all" in first.stdout
    assert len(list(results.glob("*/seed-0-run"))) == 1  # trained once
    rec = json.loads((results / "t2_all" / "seed-0.json").read_text())
    assert rec["variant"] == "t2_all" and 0.0 <= rec["eval"]["val_unseen"]["sr"] <= 1.0 and rec["wall_s"] > 0
    assert rec["forced_errors"]["k"] == [0, 1, 2, 3] and len(rec["forced_errors"]["sr"]) == 4
    assert "env.reward=tree_ndtw" in rec["overrides"] and rec["config"]["env"].get("forced_errors", 0) == 0
    assert "Table 2" in first.stdout and "±" in first.stdout and "(`t2_all`)" in first.stdout
    mtime = (results / "t2_all" / "seed-0.json").stat().st_mtime
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "t2_all seed 0: cached" in again.stdout
    assert (results / "t2_all" / "seed-0.json").stat().st_mtime == mtime  # resumed: nothing re-run
    tables = (results / "TABLES.md").read_text()
    assert "| +tree+action+reward (`t2_all`) | " in tables and "| Tree-nDTW (`t3_tree_ndtw`) | " in tables
    _png_ok(results / "fig1c_forced_errors.png")
    bad = subprocess.run(cmd[:5] + ["--only", "no_such_variant"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no_such_variant" in bad.stderr
    bad = subprocess.run(cmd + ["--first-seed", "1"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--first-seed" in bad.stderr


def test_ablation_cache_key_ignores_the_thread_count_only(tmp_path):
    """--threads changes how fast a variant trains, not what it computes: the cache key stays; any other
    override (here the seed) changes it."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("ablations_mod", ROOT / "benchmarks" / "ablations.py")
    ab = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = ab  # its dataclasses look their module up
    try:
        spec.loader.exec_module(ab)
    finally:
        sys.modules.pop(spec.name, None)
    v = next(x for x in ab.variants(quick=True) if x.name == "t2_all")
    try:
        ab.THREADS[:] = ["torch_threads=1"]
        one = ab.resolved_config(v, 0, quick=True)
        ab.THREADS[:] = ["torch_threads=2"]
        two = ab.resolved_config(v, 0, quick=True)
    finally:
        ab.THREADS[:] = []
    assert one.torch_threads == 1 and two.torch_threads == 2
    assert ab.config_key(one) == ab.config_key(two)
    assert ab.config_key(ab.resolved_config(v, 1, quick=True)) != ab.config_key(two)
    # a phase option at its default (il_weight=0) keeps the key a result was cached under; any other value
    # changes it
    mixed = ab.resolved_config(v, 0, quick=True)
    assert ab.config_key(mixed) == ab.config_key(two)
    mixed.phases[-1].il_weight = 0.2
    assert ab.config_key(mixed) != ab.config_key(two)
    # a result cached before il_weight existed (its stored config has no such field, its stored key was
    # computed over every field) is found by the key of its stored config
    old = two.to_dict()
    for p in old["phases"]:
        del p["il_weight"]
    (tmp_path / "t2_all").mkdir()
    (tmp_path / "t2_all" / "seed-0.json").write_text(json.dumps({"key": "computed-by-older-code", "config": old}))
    assert ab.find_cached(tmp_path, ab.config_key(two), 0, "t2_all")["config"] == old
    assert ab.find_cached(tmp_path, ab.config_key(mixed), 0, "t2_all") is None
    assert ab.main(["--threads", "-1", "--tables-only"]) == 2


# --- the analyses: --per-house and --failure-modes -----------------------------------------------------------
def test_per_house_and_failure_modes_on_the_synthetic_test_split(run, tiny, tmp_path, capsys):
    """``--split test`` on a synthetic world: the gold paths come from world.json (the world untouched), every
    test house gets a row, and both analyses agree with the evaluation's own metrics; real data's test split
    (no world.json) is refused."""
    from vlndist.data import DataDir
    from vlndist.eval.analysis import with_test_gold
    from vlndist.eval.scoring import parse_results, score_results

    world = Path(yaml.safe_load((run / "config.yaml").read_text())["data"])
    before = (world / "annotations" / "R2R_test.json").read_bytes()
    test = DataDir(world).episodes("test")
    assert test and all(e.distance is None for e in test)  # the R2R test format: no gold in the annotations
    out = tmp_path / "test"
    assert eval_main(["--checkpoint", str(run), "--split", "test", "--per-house", "--failure-modes", "--sub-splits",
                      "--pictures", "0", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert (world / "annotations" / "R2R_test.json").read_bytes() == before
    assert "gold paths from world.json" in stdout and json.loads((out / "eval.json").read_text())[
        "test_gold_from_world"] is True
    m = json.loads((out / "metrics.json").read_text())
    assert m["n"] == len(test)
    # results.json scored on the restored gold gives metrics.json: the evaluation used world.json's paths
    gold = DataDir(with_test_gold(world, tmp_path / "gold"))
    summary, _ = score_results(gold, "test", parse_results((out / "results.json").read_bytes(), "results"))
    assert summary["sr"] == pytest.approx(m["sr"]) and summary["ne"] == pytest.approx(m["ne"])

    sub = json.loads((out / "sub_splits.json").read_text())["subsets"]
    assert sub["all"]["n"] == len(test) and sub["all"]["sr"] == pytest.approx(m["sr"])
    assert sub["all"]["tl"] == pytest.approx(m["tl"]) and "| long_instructions |" in stdout
    houses = {e.scan for e in test}
    ph = json.loads((out / "per_house.json").read_text())
    assert {r["scan"] for r in ph["houses"]} == houses and ph["n_houses"] == len(houses) > 1
    assert sum(r["n"] for r in ph["houses"]) == ph["n"] == len(test)
    assert ph["sr"] == pytest.approx(m["sr"])
    assert ph["sr"] == pytest.approx(sum(r["n"] * r["sr"] for r in ph["houses"]) / len(test))
    assert ph["se_of_mean"] == pytest.approx(ph["house_sd"] / len(houses) ** 0.5)
    # the printed table: one row per house with the JSON's figures
    rows = [ln for ln in stdout.splitlines() if ln.startswith("| ") and ln.split(" | ")[0][2:] in houses]
    assert len(rows) == len(houses) and f"{len(test)} instructions in {len(houses)} houses" in stdout
    assert [int(r.split(" | ")[1]) for r in rows] == [r["n"] for r in ph["houses"]]
    assert f"\nSR {ph['sr']:.3f}; a house's SR: SD {ph['house_sd']:.3f}" in stdout

    fm = json.loads((out / "failure_modes.json").read_text())
    assert fm["n"] == len(test) and fm["sr"] == pytest.approx(m["sr"])
    dep = fm["first_departure"]
    assert sum(b["failures"] for b in dep.values()) == fm["failures"] == round(len(test) * (1 - m["sr"]))
    assert sum(b["successes"] for b in dep.values()) == len(test) - fm["failures"]
    assert fm["fail_goal_room"] + fm["fail_other_room"] == pytest.approx(1 - m["sr"])
    move = fm["first_move"]  # every gold path has a first move; it is right unless the walk leaves at move 1
    assert move["episodes"] == len(test)
    assert move["view_shows_another_room"]["episodes"] + move["view_shows_no_other_room"]["episodes"] == len(test)
    assert move["right"] == pytest.approx(1 - (dep["1"]["failures"] + dep["1"]["successes"]) / len(test))
    assert "| first move off the gold path |" in stdout and f"first move right: {move['right']:.3f}" in stdout

    # real data keeps no test gold: refused before any work, nothing written
    refused = tmp_path / "refused"
    assert eval_main(["--checkpoint", str(run), "--data", str(tiny), "--split", "test", "--per-house",
                      "--out", str(refused)]) == 2
    assert "no gold paths" in capsys.readouterr().err and not refused.exists()


def test_per_house_on_a_limited_split(run, tmp_path, capsys):
    """--per-house with --limit: the table covers the instructions scored, not the whole split."""
    out = tmp_path / "vs"
    assert eval_main(["--checkpoint", str(run), "--split", "val_seen", "--limit", "16", "--per-house",
                      "--pictures", "0", "--out", str(out)]) == 0
    ph = json.loads((out / "per_house.json").read_text())
    m = json.loads((out / "metrics.json").read_text())
    assert ph["n"] == m["n"] == 16 and ph["sr"] == pytest.approx(m["sr"])
    assert not (out / "failure_modes.json").exists()  # only the analyses asked for
    assert json.loads((out / "eval.json").read_text())["analyses"] == ["per_house"]
    assert "per house (val_seen): 16 instructions" in capsys.readouterr().out
