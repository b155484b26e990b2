"""One training loop, two transports: ``configs/smoke.yaml`` trained in local mode and on a local Ray
(``ray.init(num_cpus=2)``) leaves the same files, logs the same MLflow metric names and registers the
selected policy with its alias in both; and an algorithm registered here, inside the test, trains through
the normal loop in both modes, with nothing else to change."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

ray = pytest.importorskip("ray")

from learner.config import load_config  # noqa: E402
from learner.distributed import train_distributed  # noqa: E402
from learner.local import train  # noqa: E402
from vlndist.algos import Algorithm, registry  # noqa: E402
from vlndist.algos.bc import cross_entropy  # noqa: E402
from vlndist.algos.common import masked_mean  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
RAY_FIT = ["worker_cpus=0.5", "evaluator_cpus=0.5", "workers=2", "torch_threads=1"]  # 2 x 0.5 + 0.5 <= 2 CPUs
# RUN/replay/ holds the replay server's own snapshots, which it restores when Ray restarts it; a local
# replay lives in the learner's process and has only the checkpoints' copy
RAY_ONLY = ("replay/",)


def run_files(run: Path) -> set[str]:
    """The run directory's files, except the inside of the MLflow store (named by run and model ids)."""
    out = set()
    for p in run.rglob("*"):
        rel = p.relative_to(run).as_posix()
        if p.is_file() and not rel.startswith("mlflow/artifacts/") and not rel.startswith("mlflow/.trash"):
            out.add(rel)
    return out


def mlflow_run(run: Path):
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{run / 'mlflow' / 'mlflow.db'}")
    rid = (run / "mlflow_run_id.txt").read_text().strip()
    return client, client.get_run(rid)


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory, local_ray):
    root = tmp_path_factory.mktemp("modes")
    overrides = ["register_model=smoke-policy", "time_budget_s=0"]
    local = root / "local"
    train(load_config(SMOKE, overrides), local, quiet=True)
    distributed = root / "ray"
    train_distributed(load_config(SMOKE, overrides + RAY_FIT), distributed, quiet=True)
    return local, distributed


def test_both_modes_leave_the_same_run_directory(smoke_runs):
    local, distributed = smoke_runs
    a, b = run_files(local), run_files(distributed)
    for want in ("config.yaml", "vocab.json", "policy/policy.json", "policy/weights.safetensors", "model_uri.txt",
                 "mlflow_run_id.txt", "mlflow/mlflow.db", "eval/val_seen/metrics.json", "eval/val_seen/results.json"):
        assert want in a and want in b, want
    assert a == {f for f in b if not f.startswith(RAY_ONLY)}, (sorted(a - b), sorted(b - a))


def test_both_modes_log_the_same_metric_names_and_register_the_selected_policy(smoke_runs):
    names, registered = [], []
    for run in smoke_runs:
        client, mrun = mlflow_run(run)
        assert mrun.info.status == "FINISHED"
        names.append(set(mrun.data.metrics))
        version = client.get_model_version_by_alias("smoke-policy", "champion")
        assert version.run_id == mrun.info.run_id  # the alias points at this run's selected policy
        assert (run / "model_uri.txt").read_text().strip() == "models:/smoke-policy@champion"
        registered.append(version)
    assert names[0] == names[1], (sorted(names[0] - names[1]), sorted(names[1] - names[0]))
    for key in ("eval/val_seen/sr", "eval/val_seen/repeated_error_rate", "train/reinforce_loss", "train/sr",
                "rollout/steps_per_s", "workers/restarts", "replay/restarts", "lag/mean"):
        assert key in names[0], key


class CountingImitation(Algorithm):
    """A toy algorithm: the cross-entropy to the oracle's labels on the replay's samples, counting its updates."""

    name = "counting_imitation"
    rollout_mode = "teacher"
    uses_replay = True
    fields = ("oracle_actions",)
    phase_options = ("beta0",)
    calls: list = []

    def __init__(self, policy, config=None, device="cpu"):
        super().__init__(policy, config, device)
        self.updates = 0

    def loss(self, batch, out, policy):
        ce = cross_entropy(out.logits, batch.mask, batch.fields["oracle_actions"], batch.valid)
        self.updates += 1
        type(self).calls.append(len(batch.records))
        loss = masked_mean(ce, batch.valid)
        return loss, {"counting_imitation_loss": loss}

    def state_dict(self) -> dict:
        return {"updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.updates = state["updates"]


@pytest.fixture
def toy_algorithm():
    registry.register(CountingImitation)
    CountingImitation.calls = []
    yield CountingImitation
    registry.unregister(CountingImitation.name)


@pytest.mark.parametrize("mode", ["local", "ray"])
def test_an_algorithm_registered_outside_the_package_trains_through_the_loop(mode, toy_algorithm, tmp_path, request):
    overrides = ["phases=[{algo: counting_imitation, updates: 10, beta0: 0.8}]", "eval_every=10",
                 "checkpoint_every=10", "time_budget_s=0", "eval_splits=[val_seen]"]
    run = tmp_path / mode
    if mode == "local":
        train(load_config(SMOKE, overrides), run, quiet=True)
    else:
        request.getfixturevalue("local_ray")
        train_distributed(load_config(SMOKE, overrides + RAY_FIT), run, quiet=True)
    assert toy_algorithm.calls == [8] * 10  # ten updates, each on batch_episodes samples of the replay
    state = torch.load(run / "checkpoints" / "step-10" / "optimizer.pt", weights_only=True)
    assert state["algorithms"]["counting_imitation"] == {"updates": 10}  # its own state is checkpointed
    assert (run / "checkpoints" / "step-10" / "replay.msgpack").is_file()
    _, mrun = mlflow_run(run)
    assert mrun.info.status == "FINISHED" and mrun.data.metrics["train/counting_imitation_loss"] > 0
    assert 0 <= mrun.data.metrics["eval/val_seen/sr"] <= 1
    with pytest.raises(ValueError, match=r"phases\.0\.beta_min=0\.1 is invalid: expected 0\.0 for algo='counting_imitation'"):
        load_config(SMOKE, ["phases=[{algo: counting_imitation, updates: 5, beta_min: 0.1}]"])


def test_local_mode_refuses_what_only_ray_mode_does(tmp_path):
    for key in ("workers=4", "max_policy_lag=0", "worker_cpus=0.5"):
        with pytest.raises(ValueError, match=f"config {key}: Ray-mode options.*--address"):
            train(load_config(SMOKE, [key]), tmp_path / "run", quiet=True)
        assert not (tmp_path / "run").exists()  # refused before anything is written


def test_each_phase_keeps_its_policy_and_evaluation(smoke_runs, tmp_path):
    import json

    from vlndist import cli

    for run in smoke_runs:
        phases = sorted(p.name for p in (run / "phases").iterdir())
        assert phases == ["01-bc", "02-dagger", "03-reinforce"]
        for name in phases:
            d = run / "phases" / name
            assert (d / "policy" / "weights.safetensors").is_file() and (d / "config.yaml").is_file()
            assert 0 <= json.loads((d / "eval" / "val_seen" / "metrics.json").read_text())["sr"] <= 1
        client, mrun = mlflow_run(run)
        # the BC phase ends at update 6, where the selection evaluated the same weights on all of val_seen
        [selected] = [m.value for m in client.get_metric_history(mrun.info.run_id, "eval/val_seen/sr") if m.step == 6]
        bc = json.loads((run / "phases" / "01-bc" / "eval" / "val_seen" / "metrics.json").read_text())
        assert bc["sr"] == pytest.approx(selected)
        assert mrun.data.metrics["phases/03-reinforce/val_seen/sr"] >= 0
    out = tmp_path / "eval-bc"
    assert cli.main(["eval", "--checkpoint", str(smoke_runs[0] / "phases" / "01-bc"), "--split", "val_seen",
                     "--limit", "8", "--pictures", "0", "--out", str(out)]) == 0
    assert json.loads((out / "metrics.json").read_text())["n"] == 8
