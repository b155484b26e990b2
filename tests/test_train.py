"""Local training end to end on the smoke config: the run directory, MLflow, and config errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from learner.config import load_config
from learner.local import train
from vlndist.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "smoke"
    config = load_config(ROOT / "configs" / "smoke.yaml", ["time_budget_s=0", "register_model=smoke-policy"])
    results = train(config, out, quiet=True)
    return out, results


def test_run_directory_layout(smoke_run):
    out, results = smoke_run
    for rel in ("config.yaml", "vocab.json", "policy/policy.json", "policy/weights.safetensors",
                "eval/val_seen/metrics.json", "eval/val_seen/results.json", "mlflow/mlflow.db"):
        assert (out / rel).is_file(), rel
    saved = json.loads((out / "eval" / "val_seen" / "metrics.json").read_text())
    assert {"sr", "ne", "tl", "spl", "osr", "ndtw", "sdtw", "cls", "n"} <= set(saved)
    assert saved["sr"] == pytest.approx(results["val_seen"]["sr"]) and saved["n"] == 384


def test_results_file_scores_the_same_as_metrics_json(smoke_run, capsys):
    out, _ = smoke_run
    data = __import__("yaml").safe_load((out / "config.yaml").read_text())["data"]
    assert main(["eval-file", "--data", data, "--split", "val_seen", "--results",
                 str(out / "eval" / "val_seen" / "results.json"), "--json"]) == 0
    scored = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    saved = json.loads((out / "eval" / "val_seen" / "metrics.json").read_text())
    for k in ("sr", "ne", "tl", "spl", "osr", "ndtw", "sdtw", "cls"):
        assert scored[k] == pytest.approx(saved[k]), k


def test_mlflow_holds_one_finished_run_with_fixed_metric_names(smoke_run):
    import mlflow

    out, _ = smoke_run
    client = mlflow.tracking.MlflowClient(f"sqlite:///{out / 'mlflow' / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("smoke").experiment_id])
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    keys = set(runs[0].data.metrics)
    assert {"eval/val_seen/sr", "eval/val_seen/spl", "train/reinforce_loss", "train/grad_norm", "rollout/steps_per_s"} <= keys


def test_selected_policy_is_a_registered_pyfunc_model_that_runs_episodes(smoke_run):
    import mlflow

    from vlndist.data import DataDir
    from vlndist.serve.loading import load_engine

    out, _ = smoke_run
    uri = (out / "model_uri.txt").read_text().strip()
    assert uri == "models:/smoke-policy@champion"
    mlflow.set_tracking_uri(f"sqlite:///{out / 'mlflow' / 'mlflow.db'}")
    model = mlflow.pyfunc.load_model(uri)
    data = DataDir(__import__("yaml").safe_load((out / "config.yaml").read_text())["data"])
    ep = data.episodes("val_seen")[0]
    [answer] = model.predict([{"scan": ep.scan, "viewpoint": ep.path[0], "heading": ep.heading,
                               "instruction": ep.instruction}])
    assert answer["trajectory"][0] == ep.path[0] and answer["steps"] >= 1
    # the same weights as the run's policy/: the HTTP server loads the registered model to the same fingerprint
    assert load_engine(model_uri=uri).fingerprint == load_engine(checkpoint=str(out)).fingerprint
    # no pickle in the logged model: the weights are the safetensors artifact
    local = Path(mlflow.artifacts.download_artifacts(uri))
    assert (local / "artifacts" / "policy" / "weights.safetensors").is_file()
    assert not list(local.rglob("*.pkl"))


def test_progress_bar_shows_updates_and_figures():
    import io

    from learner.progress import Progress

    buf = io.StringIO()
    p = Progress(100, stream=buf, every=50)
    for i in range(1, 101):
        p.update(i, "bc", bc_loss=1.0 / i)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("[" + "#" * 12 + "." * 12 + "] 50/100 bc bc_loss 0.020")
    assert "100/100" in lines[1] and "eta    0s" in lines[1]


def test_bad_config_values_are_named(tmp_path):
    with pytest.raises(ValueError, match="unknown config key 'lerning_rate'"):
        load_config(ROOT / "configs" / "smoke.yaml", ["lerning_rate=0.1"])
    with pytest.raises(ValueError, match="env option reward='dist' is invalid"):
        load_config(ROOT / "configs" / "smoke.yaml", ["env.reward=dist"])
    with pytest.raises(ValueError, match="phase algo='ppo' is invalid"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: ppo, updates: 3}]"])


def test_ablations_blank_the_instructions_or_the_features(default_world):
    import numpy as np

    from actors.rollout import RolloutWorker
    from vlndist.data import DataDir
    from vlndist.data.tokenizer import Vocabulary
    from vlndist.env.config import EnvConfig

    data = DataDir(default_world[0])
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    kw = dict(model="avast", model_config={"tracker": "ast", "hidden": 16}, vocab=vocab, feature_options={"dim": 32})
    lang = RolloutWorker(data.root, "val_seen", 4, EnvConfig(action_space="panoramic"), ablate="language", **kw)
    assert (lang.env.ep_tokens[:, 0] == vocab.cls_id).all() and (lang.env.ep_tokens[:, 1] == vocab.eos_id).all()
    assert not lang.env.ep_tokens[:, 2:].any()
    vision = RolloutWorker(data.root, "val_seen", 4, EnvConfig(action_space="panoramic"), ablate="vision", **kw)
    x = vision.inputs(vision.env.reset(seed=0))
    assert not x.pano.any() and not x.cand_feat.any() and x.cand_angle.any()
    full = RolloutWorker(data.root, "val_seen", 4, EnvConfig(action_space="panoramic"), **kw)
    assert full.inputs(full.env.reset(seed=0)).pano.any() and np.count_nonzero(full.env.ep_tokens[:, 2:]) > 0
    with pytest.raises(ValueError, match="config ablate='sound' is invalid"):
        load_config(ROOT / "configs" / "smoke.yaml", ["ablate=sound"])
