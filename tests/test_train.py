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
    # the model's conventions: a signature of the rows, the trained release pinned, the policy's metrics
    info = mlflow.models.get_model_info(uri)
    signature = str(info.signature.inputs)
    assert all(f"'{field}'" in signature for field in ("scan", "viewpoint", "heading", "instruction")), signature
    from importlib import metadata
    reqs = (local / "requirements.txt").read_text()
    assert f"vlndist=={metadata.version('vlndist')}" in reqs
    metrics = {m.key: m.value for m in mlflow.get_logged_model(info.model_id).metrics}
    results = __import__("json").loads((out / "eval" / "val_seen" / "metrics.json").read_text())
    results = results.get("summary", results)
    assert abs(metrics["val_seen/sr"] - results["sr"]) < 1e-9


def test_progress_bar_shows_updates_and_figures():
    import io

    from learner.progress import Progress

    buf = io.StringIO()
    p = Progress(100, stream=buf, every=50)
    for i in range(1, 101):
        p.update(i, "bc", bc_loss=1.0 / i)
    lines = buf.getvalue().splitlines()  # not a terminal: one plain line every 50 updates
    assert len(lines) == 2 and lines[0].startswith("bc:  50%") and " 50/100 " in lines[0], lines
    assert "bc_loss 0.020" in lines[0] and "100/100" in lines[1] and "bc_loss 0.010" in lines[1]


def test_bad_config_values_are_named(tmp_path):
    with pytest.raises(ValueError, match=r"unknown key 'lerning_rate' \(did you mean 'lr'\?\)"):
        load_config(ROOT / "configs" / "smoke.yaml", ["lerning_rate=0.1"])
    with pytest.raises(ValueError, match="env option reward='dist' is invalid"):
        load_config(ROOT / "configs" / "smoke.yaml", ["env.reward=dist"])
    with pytest.raises(ValueError, match=r"phases\.0\.algo='ppo' is invalid: expected one of bc, "):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: ppo, updates: 3}]"])
    with pytest.raises(ValueError, match="feature_room_prefix='strip' is invalid: expected token, drop or join"):
        load_config(ROOT / "configs" / "smoke.yaml", ["feature_room_prefix=strip"])
    with pytest.raises(ValueError, match="feature_weighting='count' is invalid: expected area or presence"):
        load_config(ROOT / "configs" / "smoke.yaml", ["feature_weighting=count"])


def test_a_phase_may_set_its_own_learning_rate(tmp_path):
    import torch

    with pytest.raises(ValueError, match=r"phases\.0\.lr=-0\.1 is invalid: expected a number in \[0, 1\)"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: bc, updates: 3, lr: -0.1}]"])
    config = load_config(ROOT / "configs" / "smoke.yaml", [
        "phases=[{algo: bc, updates: 2, lr: 0.02}, {algo: reinforce, updates: 1}]", "checkpoint_every=1",
        "eval_every=3", "eval_splits=[]", "time_budget_s=0"])
    train(config, tmp_path / "run", quiet=True)
    def lr(step):
        path = tmp_path / "run" / "checkpoints" / f"step-{step}" / "optimizer.pt"
        return torch.load(path, weights_only=True)["optimizer"]["param_groups"][0]["lr"]

    assert lr(2) == 0.02 and lr(3) == config.lr == 0.001


def test_object_feature_options_follow_the_config(default_world):
    from vlndist.data import DataDir

    data = DataDir(default_world[0])
    plain = load_config(ROOT / "configs" / "smoke.yaml").feature_spec.options(data, "train")
    assert set(plain) == {"dim", "vocab"}  # the defaults are not written, so older policies read the same
    opts = load_config(ROOT / "configs" / "smoke.yaml", [
        "feature_room_prefix=drop", "feature_weighting=presence"]).feature_spec.options(data, "train")
    assert opts["room_prefix"] == "drop" and opts["weighting"] == "presence"
    assert not any("#" in t for t in opts["vocab"]) and len(opts["vocab"]) <= len(plain["vocab"])


def test_ablations_blank_the_instructions_or_the_features(default_world):
    import numpy as np

    from actors.rollout import RolloutWorker, WorkerSpec
    from vlndist.data import DataDir
    from vlndist.data.tokenizer import Vocabulary
    from vlndist.env.config import EnvConfig

    data = DataDir(default_world[0])
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    spec = WorkerSpec(str(data.root), "val_seen", 4, EnvConfig(action_space="panoramic"), "avast",
                      {"tracker": "ast", "hidden": 16}, vocab, {"dim": 32})
    lang = RolloutWorker(spec.replace(ablate="language"))
    assert (lang.env.ep_tokens[:, 0] == vocab.cls_id).all() and (lang.env.ep_tokens[:, 1] == vocab.eos_id).all()
    assert not lang.env.ep_tokens[:, 2:].any()
    vision = RolloutWorker(spec.replace(ablate="vision"))
    x = vision.inputs(vision.env.reset(seed=0))
    assert not x.pano.any() and not x.cand_feat.any() and x.cand_angle.any()
    full = RolloutWorker(spec)
    assert full.inputs(full.env.reset(seed=0)).pano.any() and np.count_nonzero(full.env.ep_tokens[:, 2:]) > 0
    with pytest.raises(ValueError, match="ablate='sound' is invalid: expected none, language or vision"):
        load_config(ROOT / "configs" / "smoke.yaml", ["ablate=sound"])


def test_learner_device_is_resolved_and_checked():
    import torch

    from learner.learner import resolve_device

    with pytest.raises(ValueError, match="learner_device='gpu' is invalid: expected auto, cpu, cuda or cuda:N"):
        load_config(ROOT / "configs" / "smoke.yaml", ["learner_device=gpu"])
    assert resolve_device("cpu") == torch.device("cpu")
    if torch.cuda.is_available():
        assert resolve_device("auto").type == "cuda"
    else:
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(ValueError, match="torch sees no CUDA GPU.*--entrypoint-num-gpus"):
            resolve_device("cuda")


def _learner_on(device, default_world, model_config, mode="teacher", **learner_options):
    import torch

    from actors.rollout import RolloutWorker, WorkerSpec
    from learner.learner import Learner
    from vlndist.data import DataDir
    from vlndist.data.features import FeatureStore
    from vlndist.data.tokenizer import Vocabulary
    from vlndist.env.config import EnvConfig
    from vlndist.models import build_policy

    data = DataDir(default_world[0])
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    env = EnvConfig(action_space="tree")
    torch.manual_seed(0)
    policy = build_policy("tree_transformer", model_config, len(vocab), 32)
    worker = RolloutWorker(WorkerSpec(str(data.root), "train", 4, env, "tree_transformer", model_config, vocab,
                                      {"dim": 32}, seed=0))
    records = [e.record for e in worker.run(4, mode)]
    learner = Learner(policy, data, "train", env, vocab, FeatureStore.open(data.root, "objects", dim=32), 4,
                      lr=1e-3, device=device, **learner_options)
    return learner, records


def test_learner_trains_on_its_device_and_publishes_cpu_weights(default_world):
    """The learner's device holds the policy; weights() are CPU copies a CPU rollout worker loads. On a
    machine with a GPU the same update runs there and gives the CPU's loss."""
    import torch

    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32}
    cpu, records = _learner_on("cpu", default_world, mc)
    stats = cpu.update(records, "bc")
    w = cpu.weights()
    assert all(v.device.type == "cpu" for v in w.values())
    assert all(torch.equal(w[k], v) for k, v in cpu.policy.state_dict().items())
    if torch.cuda.is_available():
        gpu, records = _learner_on("cuda", default_world, mc)
        assert next(gpu.policy.parameters()).device.type == "cuda"
        g = gpu.update(records, "bc")
        assert abs(g["train/bc_loss"] - stats["train/bc_loss"]) < 1e-3
        assert all(v.device.type == "cpu" for v in gpu.weights().values())


def test_bf16_learner_precision_keeps_fp32_weights_and_gives_about_the_fp32_loss(default_world):
    """learner_precision bf16 runs the forward and loss under autocast: the loss is close to fp32's on the
    same episodes and weights, the weights and the optimiser's state stay fp32, and a bad value is named."""
    import torch

    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32}
    fp32, records = _learner_on("cpu", default_world, mc)
    bf16, _ = _learner_on("cpu", default_world, mc, precision="bf16")
    bf16.policy.load_state_dict(fp32.policy.state_dict())
    a, b = fp32.update(records, "bc"), bf16.update(records, "bc")
    assert abs(a["train/bc_loss"] - b["train/bc_loss"]) < 0.05 * abs(a["train/bc_loss"])
    assert a["train/bc_loss"] != b["train/bc_loss"]  # the forward did run in bfloat16
    assert all(p.dtype == torch.float32 for p in bf16.policy.parameters())
    assert all(v.dtype == torch.float32 for st in bf16.optimizer.state.values() for k, v in st.items() if k != "step")
    with pytest.raises(ValueError, match="learner_precision='fp16' is invalid: expected fp32 or bf16"):
        load_config(ROOT / "configs" / "smoke.yaml", ["learner_precision=fp16"])


def test_il_weight_adds_that_multiple_of_the_imitation_gradient(default_world):
    """A reinforce phase with ``il_weight`` w takes the gradient of L_RL + w L_IL, with L_IL the behaviour
    cloning loss to the oracle labels stored along the sampled paths: its gradient minus pure REINFORCE's
    equals w times a BC update's on the same episodes, parameter by parameter. Other phases refuse it."""
    import torch

    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32}
    grads, stats = {}, {}
    for name, algo, w in (("rl", "reinforce", 0.0), ("mix", "reinforce", 0.3), ("bc", "bc", 0.0)):
        learner, records = _learner_on("cpu", default_world, mc, mode="sample")
        learner.grad_clip = float("inf")
        stats[name] = learner.update(records, algo, **({"il_weight": w} if algo == "reinforce" else {}))
        grads[name] = {k: p.grad.clone() for k, p in learner.policy.named_parameters() if p.grad is not None}
    assert abs(stats["mix"]["train/il_loss"] - stats["bc"]["train/bc_loss"]) < 1e-6
    assert "train/il_loss" not in stats["rl"]
    assert grads["mix"].keys() == grads["rl"].keys()
    moved = 0.0
    for k, g in grads["mix"].items():
        torch.testing.assert_close(g - grads["rl"][k], 0.3 * grads["bc"].get(k, torch.zeros_like(g)),
                                   atol=1e-6, rtol=1e-4)
        moved += float((g - grads["rl"][k]).abs().sum())
    assert moved > 1e-3  # the imitation term does change the gradient
    with pytest.raises(ValueError, match=r"option il_weight is not one of bc's update options \(label_smoothing\)"):
        learner.update(records, "bc", il_weight=0.3)
    with pytest.raises(ValueError, match=r"phases\.0\.il_weight=0\.2 is invalid: expected 0\.0 for algo='dagger' \(only reinforce, sac read it\)"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: dagger, updates: 3, il_weight: 0.2}]"])
    with pytest.raises(ValueError, match=r"phases\.0\.il_weight=-1 is invalid: expected a finite number >= 0"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: reinforce, updates: 3, il_weight: -1}]"])
    config = load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: reinforce, updates: 3, il_weight: 0.2}]"])
    assert config.phases[0].il_weight == 0.2


def test_sac_phase_syncs_its_target_at_the_start_and_warms_up_the_critics_alone(default_world):
    """A SAC phase after imitation: its first update copies the policy into the target network (the target
    made with the learner is the untrained policy), then soft-updates it; during ``critic_warmup`` only the
    twin Q heads move (not the shared encoder, the actor's score head or the temperature). Phase.learner_options
    drives both."""
    import torch

    from learner.config import Phase

    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32}
    learner, records = _learner_on("cpu", default_world, mc, mode="sample", algorithms=("bc", "sac"))
    sac = learner.algorithm("sac")
    for _ in range(3):
        learner.update(records, "bc")
    tau = sac.config.tau
    before = {k: v.clone() for k, v in learner.policy.state_dict().items()}
    stale = max(float((sac.target.state_dict()[k] - v).abs().max()) for k, v in before.items()
                if v.is_floating_point())
    assert stale > 1e-3  # BC moved the policy away from the target made at the start

    phase = Phase(algo="sac", updates=5, critic_warmup=2)
    none = {"il_weight": 0.0}
    assert [phase.learner_options(u) for u in (0, 1, 2)] == [
        {**none, "sync_target": True, "critic_only": True},
        {**none, "sync_target": False, "critic_only": True},
        {**none, "sync_target": False, "critic_only": False}]
    assert Phase(algo="bc", updates=5).learner_options(0) == {"label_smoothing": 0.0}
    alpha0 = float(sac.log_alpha.detach())
    stats = learner.update(records, "sac", **phase.learner_options(0))
    after = {k: v.clone() for k, v in learner.policy.state_dict().items()}
    for k, v in sac.target.state_dict().items():  # target = lerp(policy before, policy after, tau)
        if v.is_floating_point():
            torch.testing.assert_close(v, torch.lerp(before[k], after[k], tau), atol=1e-6, rtol=1e-5)
    critic = {k for k, _ in learner.policy.named_parameters() if learner.policy.critic_parameter(k)}
    assert critic and all(k.startswith(("q1_head.", "q2_head.")) for k in critic)
    for k, v in after.items():
        if k not in critic:
            assert torch.equal(v, before[k]), f"{k} moved during the critic warm-up"
    assert all(not torch.equal(after[k], before[k]) for k in critic if k.endswith("weight"))
    assert float(sac.log_alpha.detach()) == alpha0 and "train/sac_critic" in stats
    learner.update(records, "sac", **phase.learner_options(2))  # after the warm-up the actor moves too
    assert any(not torch.equal(v, after[k]) for k, v in learner.policy.state_dict().items() if k.startswith("score."))
    assert float(sac.log_alpha.detach()) != alpha0
    with pytest.raises(ValueError, match="option critic_only is not one of bc's update options"):
        learner.update(records, "bc", critic_only=True)
    with pytest.raises(ValueError, match=r"phases\.0\.critic_warmup=3 is invalid: expected 0 for algo='dagger'"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: dagger, updates: 5, critic_warmup: 3}]"])
    with pytest.raises(ValueError, match=r"phases\.0\.critic_warmup=-1 is invalid: expected an int >= 0"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: sac, updates: 5, critic_warmup: -1}]"])


def test_reinforce_critic_warmup_steps_the_value_head_alone_then_everything(default_world):
    """A reinforce phase's first ``critic_warmup`` updates fit the value head alone to the returns (the
    value loss falls, no other parameter moves); after them the policy moves too."""
    import torch

    from learner.config import Phase

    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32}
    learner, records = _learner_on("cpu", default_world, mc, mode="sample", algorithms=("reinforce",))
    phase = Phase(algo="reinforce", updates=8, critic_warmup=6)
    assert [phase.learner_options(u)["critic_only"] for u in (0, 5, 6)] == [True, True, False]
    before = {k: v.clone() for k, v in learner.policy.state_dict().items()}
    values = [learner.update(records, "reinforce", **phase.learner_options(u))["train/reinforce_value"] for u in range(6)]
    assert values[-1] < values[0]
    after = {k: v.clone() for k, v in learner.policy.state_dict().items()}
    head = {k for k, _ in learner.policy.named_parameters() if learner.policy.value_parameter(k)}
    assert head and all(k.startswith("value_head.") for k in head)
    for k, v in after.items():
        assert torch.equal(v, before[k]) == (k not in head), k
    learner.update(records, "reinforce", **phase.learner_options(6))
    assert not torch.equal(learner.policy.state_dict()["score.0.weight"], after["score.0.weight"])


def test_sac_temperature_options_reach_the_loss_and_bad_values_name_the_key():
    config = load_config(ROOT / "configs" / "smoke.yaml", ["sac_init_alpha=0.02", "sac_target_entropy=0.3",
                                                           "demo_episodes=4"])
    sac = config.sac_config
    assert (sac.init_alpha, sac.target_entropy_scale, sac.tau, sac.demo_coef) == (0.02, 0.3, config.sac_tau, 1.0)
    for key, value, why in (("sac_init_alpha", "0", "a positive number"),
                            ("sac_target_entropy", "1.5", r"a number in \(0, 1\]"), ("sac_tau", "-0.1", r"a number in \(0, 1\]")):
        with pytest.raises(ValueError, match=f"{key}={value} is invalid: expected {why}"):
            load_config(ROOT / "configs" / "smoke.yaml", [f"{key}={value}"])


def test_object_words_share_the_instruction_embedding(default_world):
    """object_words: a feature index whose token is an instruction word enters through that word's
    embedding (the feature_words buffer, saved and published with the weights); the ids are checked."""
    import numpy as np
    import torch

    from vlndist.data.spec import feature_words
    from vlndist.data import DataDir
    from vlndist.data.features import object_vocabulary
    from vlndist.data.tokenizer import Vocabulary

    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32, "object_words": True}
    learner, records = _learner_on("cpu", default_world, mc)
    policy = learner.policy
    data = DataDir(default_world[0])
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    fvocab = object_vocabulary(data.root / "objects", sorted({e.scan for e in data.episodes("train")}), 32)
    words = feature_words(vocab, {"dim": 32, "vocab": fvocab})
    assert words.shape == (32,) and words[fvocab["toilet"]] == vocab.stoi["toilet"] and words[31] == 0
    assert policy.set_feature_words(words) and torch.equal(policy.feature_words, torch.as_tensor(words))
    assert torch.equal(learner.weights()["feature_words"], torch.as_tensor(words))
    with pytest.raises(ValueError, match="feature_words must be"):
        policy.set_feature_words(np.zeros(5, dtype=np.int64))
    f = torch.zeros(1, 32)
    f[0, fvocab["toilet"]] = 1.0
    assert not torch.allclose(policy._features(f), policy.feat[1](policy.feat[0](f)))
    policy.zero_grad()
    (policy._features(f) * torch.randn(1, 16)).sum().backward()
    grad = policy.word.weight.grad
    assert grad[vocab.stoi["toilet"]].abs().sum() > 0 and grad[vocab.stoi["kitchen"]].abs().sum() == 0
    stats = learner.update(records, "bc")
    assert np.isfinite(stats["train/bc_loss"])
    # without the option the model has no buffer and ignores the call
    plain = _learner_on("cpu", default_world, {k: v for k, v in mc.items() if k != "object_words"})[0].policy
    assert not plain.set_feature_words(words) and not hasattr(plain, "feature_words")


def test_noisy_demonstrations_take_other_moves_and_keep_the_teachers_labels(default_world):
    """A bc phase with beta0 < 1 (DART noise injection): some executed moves are not the teacher's, every
    step is still labelled by the teacher, whose labels then lead back (the episodes still reach the goal
    far more often than chance), and beta0 = 1 is the plain teacher, draw for draw."""
    import numpy as np

    from actors.rollout import RolloutWorker, WorkerSpec
    from vlndist.data import DataDir
    from vlndist.data.tokenizer import Vocabulary
    from vlndist.env.config import EnvConfig

    data = DataDir(default_world[0])
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    for space in ("tree", "panoramic"):
        spec = WorkerSpec(str(data.root), "train", 8, EnvConfig(action_space=space), "tree_transformer",
                          {"hidden": 16, "heads": 2, "ffn": 16}, vocab, {"dim": 32}, seed=0)
        plain = RolloutWorker(spec).run(48, "teacher")
        again = RolloutWorker(spec).run(48, "teacher", 1.0)
        assert [e.record.actions.tolist() for e in plain] == [e.record.actions.tolist() for e in again]
        assert all((e.record.actions == e.record.oracle_actions).all() and e.metrics["sr"] == 1.0 for e in plain)
        noisy = RolloutWorker(spec).run(48, "teacher", 0.6)
        acts = np.concatenate([e.record.actions for e in noisy])
        labels = np.concatenate([e.record.oracle_actions for e in noisy])
        assert 0.15 < np.mean(acts != labels) < 0.5  # 40% of the teacher's moves, fewer once STOP is due
        assert np.mean([e.metrics["sr"] for e in noisy]) > 0.6
        assert np.mean([len(e.record.actions) for e in noisy]) > np.mean([len(e.record.actions) for e in plain])
    bc, dagger, rl = load_config(ROOT / "configs" / "smoke.yaml", [
        "phases=[{algo: bc, updates: 4, beta0: 0.8}, {algo: dagger, updates: 4, beta0: 0.5, beta_min: 0.1}, "
        "{algo: reinforce, updates: 4}]"]).phases
    assert [bc.rollout_beta(u) for u in (0, 3)] == [0.8, 0.8] and rl.rollout_beta(0) == 0.0
    assert [dagger.rollout_beta(u) for u in (0, 2, 4)] == pytest.approx([0.5, 0.3, 0.1])  # DAgger's linear schedule
    with pytest.raises(ValueError, match=r"phases\.0\.beta0=1\.5 is invalid: expected a number in \[0, 1\]"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: bc, updates: 3, beta0: 1.5}]"])
    with pytest.raises(ValueError, match=r"phases\.0\.beta_min=0\.2 is invalid: expected 0\.0 for algo='bc'"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: bc, updates: 3, beta0: 0.8, beta_min: 0.2}]"])


def test_weight_average_follows_its_recursion_and_is_what_is_evaluated_and_saved(default_world, tmp_path):
    """``weight_average`` d keeps avg <- d_n avg + (1 - d_n) theta_n after update n, d_n = min(d, (1 + n) /
    (10 + n)); eval_weights() is that average (the live weights stay the rollouts'), it survives a
    state() / load_state() round trip, and a training saves it as the selected policy."""
    import torch
    from safetensors.torch import load_file

    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32}
    learner, records = _learner_on("cpu", default_world, mc, weight_average=0.9)
    avg = learner.weights()
    for n in range(4):
        learner.update(records, "bc")
        d = min(0.9, (1 + n) / (10 + n))
        avg = {k: d * v + (1 - d) * learner.weights()[k] if v.is_floating_point() else v for k, v in avg.items()}
    got, live = learner.eval_weights(), learner.weights()
    for k, v in avg.items():
        torch.testing.assert_close(got[k], v, atol=1e-6, rtol=1e-5)
    assert max(float((got[k] - live[k]).abs().max()) for k in live if live[k].is_floating_point()) > 1e-4
    assert learner.eval_policy is learner.average
    state = learner.state()
    other, _ = _learner_on("cpu", default_world, mc, weight_average=0.9)
    other.load_state(state)
    assert all(torch.equal(other.eval_weights()[k], got[k]) for k in got)
    plain, _ = _learner_on("cpu", default_world, mc)
    assert plain.eval_policy is plain.policy and "average" not in plain.state()
    with pytest.raises(ValueError, match="checkpoint has no weight average"):
        other.load_state(plain.state())
    with pytest.raises(ValueError, match=r"weight_average=1\.0 is invalid: expected a decay in"):
        _learner_on("cpu", default_world, mc, weight_average=1.0)
    for bad, shown in (("1.0", "1.0"), ("-0.1", "-0.1"), ("true", "True")):
        with pytest.raises(ValueError, match=f"weight_average={shown} is invalid: expected a decay in"):
            load_config(ROOT / "configs" / "smoke.yaml", [f"weight_average={bad}"])
    # a training selects and saves the average: at the last update (checkpointed there) policy/ holds it
    config = load_config(ROOT / "configs" / "smoke.yaml", [
        "time_budget_s=0", "weight_average=0.9", "phases=[{algo: bc, updates: 6}]", "eval_every=100",
        "checkpoint_every=6", "eval_splits=[val_seen]"])
    run = tmp_path / "avg"
    train(config, run, quiet=True)
    saved = load_file(str(run / "policy" / "weights.safetensors"))
    ckpt = torch.load(run / "checkpoints" / "step-6" / "optimizer.pt", weights_only=True)["average"]
    raw = load_file(str(run / "checkpoints" / "step-6" / "weights.safetensors"))
    assert saved.keys() == ckpt.keys() and all(torch.equal(saved[k], ckpt[k]) for k in saved)
    assert any(not torch.equal(saved[k], raw[k]) for k in saved)


def test_the_final_table_evaluates_the_selected_average_not_the_latest(tmp_path, monkeypatch):
    """With a weight average, when an earlier evaluation is the best, policy/ holds that evaluation's average
    and the final evaluation of every split runs with exactly those weights (not the average at the end)."""
    import torch
    from safetensors.torch import load_file

    import learner.local as local  # its evaluators score through this name

    calls = []
    real = local.evaluate_split

    def fake(worker, limit=0):  # the first selection evaluation scores best, later ones worst
        calls.append({k: v.clone() for k, v in worker.policy.state_dict().items()})
        summary, traj = real(worker, limit if limit else 0)
        return {**summary, "sr": 1.0 if len(calls) == 1 else 0.0}, traj

    monkeypatch.setattr(local, "evaluate_split", fake)
    config = load_config(ROOT / "configs" / "smoke.yaml", [
        "time_budget_s=0", "weight_average=0.9", "phases=[{algo: bc, updates: 6}]", "eval_every=2",
        "eval_limit=8", "eval_splits=[val_seen]"])
    run = tmp_path / "sel"
    train(config, run, quiet=True)
    assert len(calls) == 5  # selections at updates 2, 4, 6, the phase's end (6), then the final val_seen table
    saved = load_file(str(run / "policy" / "weights.safetensors"))
    assert all(torch.equal(saved[k], calls[0][k]) for k in saved)
    assert all(torch.equal(calls[4][k], calls[0][k]) for k in saved)
    assert any(not torch.equal(calls[2][k], calls[0][k]) for k in saved)  # the average did move on
    assert all(torch.equal(calls[3][k], calls[2][k]) for k in saved)  # the phase is kept as it ended


def test_cosine_learning_rate_schedule_runs_from_the_phases_rate_to_zero():
    bc, rl = load_config(ROOT / "configs" / "smoke.yaml", [
        "phases=[{algo: bc, updates: 4, lr_schedule: cosine}, {algo: reinforce, updates: 4, lr: 0.0001}]"]).phases
    assert [bc.learning_rate(u, 1e-3) for u in range(5)] == pytest.approx(
        [1e-3, 1e-3 * (2 + 2 ** 0.5) / 4, 5e-4, 1e-3 * (2 - 2 ** 0.5) / 4, 0.0])
    assert [rl.learning_rate(u, 1e-3) for u in (0, 3, 10)] == [1e-4] * 3  # constant: the phase's own rate
    with pytest.raises(ValueError, match=r"phases\.0\.lr_schedule='linear' is invalid: expected constant or cosine"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: bc, updates: 3, lr_schedule: linear}]"])


def test_every_shipped_config_loads_and_names_its_own_file():
    paths = sorted((ROOT / "configs").glob("*.yaml"))
    assert len(paths) >= 8
    for path in paths:
        config = load_config(path, [])  # an unknown key or a bad value raises, naming it
        assert config.name == path.stem, path
        assert config.phases and all(p.updates > 0 for p in config.phases), path


def test_a_phases_label_smoothing_reaches_the_bc_and_dagger_losses_and_bad_values_name_the_key(default_world):
    import numpy as np
    import torch

    from learner.config import Phase
    from vlndist import algos

    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32}
    learner, records = _learner_on("cpu", default_world, mc, mode="teacher")
    learner.set_lr(0.0)  # the weights stay put, so each loss below is of the same policy
    phase = Phase(algo="bc", updates=5, label_smoothing=0.2)
    assert phase.learner_options(0)["label_smoothing"] == 0.2
    plain = learner.update(records, "bc")["train/bc_loss"]
    smooth = learner.update(records, "bc", **phase.learner_options(0))["train/bc_loss"]
    dagger = learner.update(records, "dagger", label_smoothing=0.2)["train/dagger_loss"]
    # the same loss computed outside the learner (this model has no dropout, so train and eval mode agree)
    learner.policy.eval()
    with torch.no_grad():
        batch = learner.batch(records, ("oracle_actions",))
        out = learner.policy.evaluate(batch.language(learner.policy), batch.inputs, batch.valid)
        want = algos.bc_loss(out.logits, batch.mask, batch.fields["oracle_actions"], batch.valid,
                             algos.BCConfig(0.2))["loss"]
    assert smooth != pytest.approx(plain, abs=1e-4)  # smoothing changes the loss
    assert smooth == pytest.approx(float(want), abs=1e-5) and dagger == pytest.approx(float(want), abs=1e-5)
    with pytest.raises(ValueError, match=r"phases\.0\.label_smoothing=1\.0 is invalid: expected a number in"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: bc, updates: 5, label_smoothing: 1.0}]"])
    with pytest.raises(ValueError, match=r"phases\.0\.label_smoothing=0\.1 is invalid: expected 0\.0 for algo='sac'"):
        load_config(ROOT / "configs" / "smoke.yaml", ["phases=[{algo: sac, updates: 5, label_smoothing: 0.1}]"])
    with pytest.raises(ValueError, match="option label_smoothing is not one of reinforce's update options"):
        learner.update(records, "reinforce", label_smoothing=0.1)


def test_the_on_track_loss_labels_each_decision_by_its_distance_to_the_gold_path_and_trains_its_head(default_world):
    import numpy as np
    import torch

    from vlndist import algos

    mc = {"hidden": 16, "heads": 2, "language_layers": 1, "cross_layers": 1, "ffn": 32, "on_track_weight": 0.5}
    learner, records = _learner_on("cpu", default_world, mc, mode="sample")  # sampled walks leave the path
    env = learner.env
    with torch.no_grad():
        batch = learner.batch(records)
        out = learner.policy.evaluate(batch.language(learner.policy), batch.inputs, batch.valid)
        targets, labelled = algos.OnTrackTerm.labels(batch)
        obs, valid = batch.obs, batch.valid
    # the labels, one decision at a time: the geodesic distance from the viewpoint the decision is taken at
    # to the nearest viewpoint of the record's gold path
    n_on = n_off = 0
    for i, r in enumerate(records):
        gold = env.episodes[r.episode].path
        scan = env.world.scan_of(int(obs["viewpoint"][i, 0]))
        for t in range(r.steps):
            g = int(obs["viewpoint"][i, t])
            d = min(float(env.world.dist(g, env.world.global_index(scan.name, p))) for p in gold)
            assert bool(labelled[i, t]) == (d <= 0.5 or d > 2.0), (r.instr_id, t, d)
            if labelled[i, t]:
                assert float(targets[i, t]) == float(d <= 0.5)
                n_on, n_off = n_on + (d <= 0.5), n_off + (d > 2.0)
        assert not bool(labelled[i, r.steps:].any())  # padding steps carry no label
    assert n_on and n_off, "the sampled walks should hold both on- and off-track decisions"
    assert out.aux["on_track"].shape == valid.shape
    before = {k: v.clone() for k, v in learner.policy.track_head.state_dict().items()}
    stats = learner.update(records, "bc")
    assert stats["train/on_track_loss"] > 0 and 0.0 <= stats["train/on_track_accuracy"] <= 1.0
    assert any(not torch.equal(before[k], v) for k, v in learner.policy.track_head.state_dict().items())
    want = algos.on_track_loss(out.aux["on_track"], targets, labelled)["loss"]  # the weights before the update
    assert float(want) == pytest.approx(stats["train/on_track_loss"], abs=1e-5)
    # without the weight there is no head and no term
    plain, records = _learner_on("cpu", default_world, {**mc, "on_track_weight": 0.0}, mode="sample")
    assert plain.policy.track_head is None and "train/on_track_loss" not in plain.update(records, "bc")


def test_the_final_table_reuses_the_phase_evaluation_when_the_selected_weights_are_the_last(tmp_path, monkeypatch):
    """When the selection picks the weights of the update the last phase ends at, the final tables are that
    phase's evaluations (the same weights), not evaluated again."""
    import json

    import learner.local as local

    calls = []
    real = local.evaluate_split

    def fake(worker, limit=0):  # the selections score 0.1, 0.2, 0.3: the last is the best
        calls.append(limit)
        summary, traj = real(worker, limit)
        return {**summary, "sr": 0.1 * len(calls)} if len(calls) <= 3 else summary, traj

    monkeypatch.setattr(local, "evaluate_split", fake)
    config = load_config(ROOT / "configs" / "smoke.yaml", [
        "time_budget_s=0", "phases=[{algo: bc, updates: 6}]", "eval_every=2", "eval_limit=8",
        "eval_splits=[val_seen]"])
    run = tmp_path / "reuse"
    results = train(config, run, quiet=True)
    assert calls == [8, 8, 8, 0]  # three selections, the phase's end on all of val_seen, and nothing more
    phase = json.loads((run / "phases" / "01-bc" / "eval" / "val_seen" / "metrics.json").read_text())
    assert results["val_seen"]["sr"] == phase["sr"] and results["val_seen"]["n"] == phase["n"] == 384
