"""Local single-process training: the rollout worker, the learner and the evaluators as plain objects.

``train(config, out)`` runs the config's phases (behaviour cloning with the teacher, DAgger, REINFORCE),
evaluates greedily on the selection split every ``eval_every`` updates and keeps the best policy in
``RUN/policy/``, checkpoints atomically to ``RUN/checkpoints/``, logs to MLflow (SQLite in ``RUN/mlflow``
unless a tracking URI is given) and ends with the evaluation table of every configured split
(``RUN/eval/<split>/metrics.json`` and ``results.json``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from actors.evaluator import evaluate_split
from actors.rollout import RolloutWorker
from vlndist import metrics
from vlndist.algos import REINFORCEConfig
from vlndist.data import DataDir
from vlndist.data.features import FeatureStore, object_vocabulary
from vlndist.data.paths import atomic_write_bytes, bytes_digest, cache_dir
from vlndist.data.tokenizer import Vocabulary
from vlndist.evaluation import json_summary, write_results
from vlndist.models import build_policy
from vlndist.replay import RecurrentReplay

from .config import TrainConfig
from .learner import Learner, resolve_device
from .progress import Progress


class _Null:
    def write(self, text):
        pass

    def flush(self):
        pass

MODE = {"bc": "teacher", "dagger": "dagger", "reinforce": "sample", "sac": "sample"}
# algorithms that train on samples of the recurrent replay rather than on the newest rollouts alone:
# SAC-discrete (off-policy), and DAgger, whose aggregated dataset D <- D u D_i (Ross et al. 2011, Alg. 3.1)
# is the replay of every oracle-labelled episode so far (FIFO at replay_capacity steps)
REPLAYED = ("sac", "dagger")


def resolve_data(config: TrainConfig) -> Path:
    """The config's data directory; ``synthetic`` is generated under the cache directory on first use;
    ``r2r`` is the real R2R-format directory (``$VLNDIST_R2R_DIR``, else ``../shared/data/r2r``)."""
    if config.data == "r2r":
        from vlndist.data.paths import r2r_dir

        path = r2r_dir()
        if path is None or not (path / "connectivity").is_dir():
            raise FileNotFoundError("config data: r2r needs an R2R-format directory: set VLNDIST_R2R_DIR (now "
                                    f"{os.environ.get('VLNDIST_R2R_DIR') or 'unset'}; ../shared/data/r2r beside the "
                                    "checkout is the default)")
        return path
    if config.data != "synthetic":
        path = Path(config.data).expanduser().resolve()
        if not (path / "connectivity").is_dir():
            raise FileNotFoundError(f"data directory {path} (config key 'data') has no connectivity/ folder")
        return path
    from vlndist.data.synth import generate_world

    name = f"synthetic-seed{config.synthetic_seed}"
    if config.synthetic:  # a non-default world: its own directory, named by its options
        name += "-" + bytes_digest(json.dumps(config.synthetic, sort_keys=True).encode())[:12]
    path = cache_dir("worlds") / name
    if not (path / "world.json").is_file():
        generate_world(path, config.synth_config, seed=config.synthetic_seed, overwrite=True)
    return path


def object_feature_options(config: TrainConfig, data: DataDir) -> dict:
    """Options of the ``objects`` feature back-end: its size and, unless hashing, the token vocabulary of
    the training split's houses (saved with the policy, so other data directories map tokens the same way);
    room_prefix and weighting only where they differ from the defaults, so older policies read the same."""
    options = {"dim": config.feature_dim}
    if config.feature_room_prefix != "token":
        options["room_prefix"] = config.feature_room_prefix
    if config.feature_weighting != "area":
        options["weighting"] = config.feature_weighting
    if config.feature_vocab == "train":
        scans = sorted({e.scan for e in data.episodes(config.train_split)})
        options["vocab"] = object_vocabulary(data.root / "objects", scans, config.feature_dim,
                                             config.feature_room_prefix)
    return options


def feature_words(vocab: Vocabulary, feature_options: dict) -> np.ndarray:
    """(feature_dim,) instruction-vocabulary id of each object-feature index's token (0 where the token is
    not an instruction word, and for hashed features, whose indices stand for no single token)."""
    words = np.zeros(feature_options["dim"], dtype=np.int64)
    for token, d in (feature_options.get("vocab") or {}).items():
        words[d] = vocab.stoi.get(token, 0)
    return words


def default_run_dir(config: TrainConfig) -> Path:
    root = Path(os.environ.get("VLNDIST_RUNS") or "runs")
    return (root / f"{config.name}-{time.strftime('%Y%m%d-%H%M%S')}").resolve()


class Tracker:
    """MLflow run of a training (SQLite store in the run directory unless a URI is given)."""

    def __init__(self, run_dir: Path, config: TrainConfig, uri: str | None, run_id: str | None = None):
        import mlflow

        self.mlflow = mlflow
        # mlflow.set_tracking_uri also sets MLFLOW_TRACKING_URI; end() puts it back, so a second training
        # in the same process does not log into this run's store
        self._env_uri = os.environ.get("MLFLOW_TRACKING_URI")
        uri = uri or os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{run_dir / 'mlflow' / 'mlflow.db'}"
        (run_dir / "mlflow").mkdir(parents=True, exist_ok=True)
        mlflow.set_tracking_uri(uri)
        exp = mlflow.get_experiment_by_name(config.name)
        exp_id = exp.experiment_id if exp else mlflow.create_experiment(
            config.name, artifact_location=(run_dir / "mlflow" / "artifacts").as_uri())
        if run_id is not None:  # a resumed training continues its MLflow run
            self.run = mlflow.start_run(run_id=run_id)
            return
        self.run = mlflow.start_run(experiment_id=exp_id, run_name=run_dir.name)
        flat = {}

        def walk(prefix, value):
            if isinstance(value, dict):
                for k, v in value.items():
                    walk(f"{prefix}{k}.", v)
            else:
                flat[prefix[:-1]] = str(value)[:500]
        walk("", config.to_dict())
        mlflow.log_params(flat)

    def log(self, values: dict, step: int) -> None:
        clean = {k: float(v) for k, v in values.items() if v is not None and np.isfinite(v)}
        if clean:
            self.mlflow.log_metrics(clean, step=step)

    def artifact(self, path: Path, sub: str | None = None) -> None:
        self.mlflow.log_artifact(str(path), sub)

    def log_policy(self, run_dir: Path, register: str = "", alias: str = "") -> str:
        """The selected policy (``RUN/policy``) as an MLflow models-from-code pyfunc (weights: the safetensors
        artifact, so loading runs no pickled code); registered as ``register`` with ``alias`` when asked.
        Returns the model URI."""
        from vlndist.serve import mlflow_model

        info = self.mlflow.pyfunc.log_model(
            name="policy", python_model=mlflow_model.__file__,
            artifacts={"policy": str(run_dir / "policy"), "config": str(run_dir / "config.yaml")},
            pip_requirements=["vlndist"], registered_model_name=register or None)
        if register:
            version = info.registered_model_version
            if alias:
                self.mlflow.MlflowClient().set_registered_model_alias(register, alias, version)
            return f"models:/{register}@{alias}" if alias else f"models:/{register}/{version}"
        return info.model_uri

    def end(self, status: str = "FINISHED") -> None:
        self.mlflow.end_run(status=status)
        if self._env_uri is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = self._env_uri


def _eval_metrics(prefix: str, summary: dict) -> dict:
    keys = metrics.STANDARD_KEYS + ("backtracks", "identified_ndtw", "delta_ndtw", "repeated_error_rate",
                                    "get_back_rate", "back_to_previous_rate")
    return {f"{prefix}/{k}": summary.get(k) for k in keys}


def record_evaluation(run: Path, split: str, summary: dict, trajectories: dict, tracker: Tracker, step: int) -> None:
    """A final evaluation: RUN/eval/<split>/metrics.json and results.json, its metrics and artifact in MLflow."""
    d = run / "eval" / split
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(d / "metrics.json", json_summary(summary).encode())
    write_results(d / "results.json", trajectories)
    tracker.log(_eval_metrics(f"eval/{split}", summary), step)
    tracker.artifact(d / "metrics.json", f"eval/{split}")


CHECKPOINT_FORMAT = "vlndist-checkpoint-1"


def _boundary(worker: RolloutWorker, config: TrainConfig, step: int) -> None:
    """At every checkpoint boundary the rollout stream restarts from a seed derived from (seed, step), in
    the uninterrupted run and in a resumed one alike: what follows a checkpoint depends only on what the
    checkpoint holds, which is what makes ``--resume`` exact. Episodes in flight at the boundary are
    dropped (in both runs)."""
    seed = int(np.random.SeedSequence([config.seed, step]).generate_state(1)[0])
    worker.rng = np.random.default_rng([config.seed, step, 1])
    worker.torch_rng.manual_seed(seed)
    torch.manual_seed(seed)
    worker.reset(seed=seed % (2 ** 31))


def save_checkpoint(run: Path, step: int, learner: Learner, state: dict, keep: int = 2) -> Path:
    """``RUN/checkpoints/step-<n>/``: weights (safetensors), optimiser state, best policy, counters. Written
    into a temporary directory, then renamed: a checkpoint directory is complete or absent."""
    from safetensors.torch import save_file

    root = run / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".step-{step}.tmp"
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    tmp.mkdir()
    save_file({k: v.contiguous() for k, v in learner.weights().items()}, str(tmp / "weights.safetensors"))
    if state.get("best") is not None:
        save_file({k: v.contiguous() for k, v in state["best"].items()}, str(tmp / "best.safetensors"))
    torch.save(learner.state(), tmp / "optimizer.pt")
    if state.get("replay") is not None:  # the replay snapshot taken at the same update
        state["replay"].save_snapshot(tmp / "replay.msgpack")
    meta = {"format": CHECKPOINT_FORMAT, "step": step, "version": learner.version, "updates": learner.updates,
            "best_sr": state["best_sr"], "mlflow_run_id": state["run_id"], "episodes": state["episodes"]}
    (tmp / "state.json").write_text(json.dumps(meta))
    final = root / f"step-{step}"
    os.replace(tmp, final)
    for old in sorted(root.glob("step-*"), key=lambda p: int(p.name.split("-")[1]))[:-keep]:
        import shutil

        shutil.rmtree(old)
    return final


def load_checkpoint(run: Path) -> tuple[Path, dict]:
    """The newest readable checkpoint of a run (a corrupt one is reported and the previous one used);
    FileNotFoundError when there is none."""
    from safetensors.torch import load_file

    root = run / "checkpoints"
    dirs = sorted(root.glob("step-*"), key=lambda p: int(p.name.split("-")[1]), reverse=True) if root.is_dir() else []
    problems = []
    for d in dirs:
        try:
            meta = json.loads((d / "state.json").read_text())
            if meta.get("format") != CHECKPOINT_FORMAT:
                raise ValueError(f"not a {CHECKPOINT_FORMAT} checkpoint")
            meta["weights"] = load_file(str(d / "weights.safetensors"))
            meta["best"] = load_file(str(d / "best.safetensors")) if (d / "best.safetensors").exists() else None
            meta["optimizer"] = torch.load(d / "optimizer.pt", weights_only=True)
            meta["replay"] = None
            if (d / "replay.msgpack").exists():
                meta["replay"] = RecurrentReplay(1)
                meta["replay"].load_snapshot(d / "replay.msgpack")
            for p in problems:
                print(f"vlndist: warning: skipped corrupt checkpoint {p}", flush=True)
            return d, meta
        except Exception as e:  # any unreadable file in it: report, fall back to the previous checkpoint
            problems.append(f"{d}: {type(e).__name__}: {e}")
    raise FileNotFoundError(f"no readable checkpoint in {root}" + (f" ({'; '.join(problems)})" if problems else ""))


@dataclasses.dataclass
class RunSetup:
    """What a training needs before its loop, the same in local and Ray mode (:func:`prepare_run`)."""

    run: Path
    data_dir: Path
    data: DataDir
    env_config: object
    vocab: Vocabulary
    feature_options: dict
    features: FeatureStore
    policy: object
    learner: Learner


def prepare_run(config: TrainConfig, out: Path | None) -> RunSetup:
    """Seeds torch, creates the run directory with its resolved config.yaml and vocab.json, opens the data
    and features (generating the synthetic world on first use) and builds the policy and the Learner."""
    torch.set_num_threads(config.torch_threads)
    torch.manual_seed(config.seed)
    run = Path(out).resolve() if out else default_run_dir(config)
    run.mkdir(parents=True, exist_ok=True)
    data_dir = resolve_data(config)
    data = DataDir(data_dir)
    env_config = config.env_config
    cfg_dict = {**config.to_dict(), "data": str(data_dir)}
    atomic_write_bytes(run / "config.yaml", __import__("yaml").safe_dump(cfg_dict, sort_keys=False).encode())
    vocab = Vocabulary.build(e.instruction for e in data.episodes(config.train_split))
    vocab.save(run / "vocab.json")
    feature_options = object_feature_options(config, data)
    features = FeatureStore.open(data_dir, "objects", **feature_options)
    policy = build_policy(config.model, config.model_config, len(vocab), features.dim)
    policy.set_feature_words(feature_words(vocab, feature_options))
    learner = Learner(policy, data, config.train_split, env_config.replace(shuffle=True), vocab, features,
                      config.batch_episodes, lr=config.lr, grad_clip=config.grad_clip,
                      reinforce=REINFORCEConfig(gamma=config.gamma, ent_coef=config.entropy), ablate=config.ablate,
                      sac=config.sac_config,
                      device=resolve_device(config.learner_device), weight_average=config.weight_average)
    return RunSetup(run, data_dir, data, env_config, vocab, feature_options, features, policy, learner)


def train(config: TrainConfig, out: Path | None = None, tracking_uri: str | None = None, quiet: bool = False,
          resume: bool = False) -> dict:
    """Train as the config says; returns {split: summary} of the final evaluation. With ``resume``, continue
    the run in ``out`` from its newest good checkpoint (weights, optimiser, counters, best policy, MLflow run)."""
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    setup = prepare_run(config, out)
    run, data_dir, env_config = setup.run, setup.data_dir, setup.env_config
    vocab, feature_options = setup.vocab, setup.feature_options
    policy, learner = setup.policy, setup.learner
    worker = RolloutWorker(data_dir, config.train_split, config.envs, env_config.replace(shuffle=True),
                           config.model, config.model_config, vocab, feature_options, seed=config.seed,
                           ablate=config.ablate)
    replay = None
    eval_config = env_config.replace(full_metrics=True, shuffle=False)
    evaluators: dict[str, RolloutWorker] = {}

    def evaluator(split: str) -> RolloutWorker:
        if split not in evaluators:
            evaluators[split] = RolloutWorker(data_dir, split, 64, eval_config, config.model, config.model_config,
                                              vocab, feature_options, seed=config.seed + 1, ablate=config.ablate)
        evaluators[split].set_weights(learner.eval_weights(), learner.version)
        return evaluators[split]

    resumed = load_checkpoint(run) if resume else None
    tracker = Tracker(run, config, tracking_uri, run_id=resumed[1]["mlflow_run_id"] if resumed else None)
    atomic_write_bytes(run / "mlflow_run_id.txt", (tracker.run.info.run_id + "\n").encode())
    say(f"run directory: {run}\ndata: {data_dir}  model: {config.model} "
        f"({sum(p.numel() for p in policy.parameters()):,} parameters)  action space: {env_config.action_space}  "
        f"learner on {learner.device}")
    t0 = time.time()
    best, best_sr, step = None, -1.0, 0
    if resumed:
        ckpt, meta = resumed
        policy.load_state_dict(meta["weights"])
        learner.load_state(meta["optimizer"])
        replay = meta["replay"]
        learner.version, learner.updates, step = meta["version"], meta["updates"], meta["step"]
        best, best_sr = meta["best"], meta["best_sr"]
        worker.episodes_done = meta["episodes"]
        say(f"resumed from {ckpt} (update {step})")
        worker.set_weights(learner.weights(), learner.version)
        _boundary(worker, config, step)
    worker.set_weights(learner.weights(), learner.version)
    schedule = [(phase, u) for phase in config.phases for u in range(phase.updates)]
    progress = Progress(len(schedule), config.time_budget_s, stream=_Null() if quiet else None)
    try:
        for i, (phase, u) in enumerate(schedule):
            if i < step:
                continue  # done before the checkpoint this run resumed from
            if config.time_budget_s and time.time() - t0 > config.time_budget_s:
                break
            beta = phase.rollout_beta(u)
            learner.set_lr(phase.learning_rate(u, config.lr))
            t_roll = time.time()
            episodes = worker.run(config.batch_episodes, MODE[phase.algo], beta=beta)[: config.batch_episodes]
            t_learn = time.time()
            if phase.algo in REPLAYED:
                if replay is None:
                    replay = RecurrentReplay(config.replay_capacity, demo_capacity_steps=config.replay_capacity,
                                             demo_ratio=config.demo_ratio if config.demo_episodes else 0.0,
                                             seed=config.seed)
                    demos = worker.run(config.demo_episodes, "teacher") if config.demo_episodes else []
                    for demo in demos[: config.demo_episodes]:
                        replay.add(dataclasses.replace(demo.record, is_demo=True))
                replay.extend([e.record for e in episodes])
                batch = replay.sample_episodes(config.batch_episodes)
                stats = learner.update(batch.records, phase.algo, demo=batch.is_demo, **phase.learner_options(u))
                stats["replay/size"] = replay.size.steps
            else:
                stats = learner.update([e.record for e in episodes], phase.algo, **phase.learner_options(u))
            worker.set_weights(learner.weights(), learner.version)
            step += 1
            progress.update(step, phase.algo, **{k.split("/")[-1]: v for k, v in stats.items()
                                                if k.endswith(("_loss", "_accuracy"))})
            if step % 10 == 0:
                stats.update({"rollout/steps_per_s": sum(e.record.steps for e in episodes) / max(1e-9, t_learn - t_roll),
                              "rollout/episodes": worker.episodes_done, "env/candidates_dropped": worker.env.dropped_candidates,
                              "train/sr": float(np.mean([e.metrics["sr"] for e in episodes]))})
                if phase.algo == "dagger":
                    stats["train/beta"] = beta
                tracker.log(stats, step)
            if step % config.eval_every == 0:
                summary, _ = evaluate_split(evaluator(config.select_split), config.eval_limit)
                tracker.log(_eval_metrics(f"eval/{config.select_split}", summary), step)
                say(f"[{time.time() - t0:6.0f}s] update {step:5d} {phase.algo:9s} "
                    f"{config.select_split} SR {summary['sr']:.3f} SPL {summary['spl']:.3f} "
                    f"nDTW {summary['ndtw']:.3f}")
                progress.figures[f"{config.select_split}_sr"] = summary["sr"]
                if summary["sr"] > best_sr:
                    best_sr, best = summary["sr"], learner.eval_weights()
                    learner.eval_policy.save(run / "policy", vocab, {"feature_options": feature_options,
                                                        "env": config.env, "update": step})
            if step % config.checkpoint_every == 0:
                _boundary(worker, config, step)
                save_checkpoint(run, step, learner, {"best": best, "best_sr": best_sr,
                                                     "run_id": tracker.run.info.run_id,
                                                     "episodes": worker.episodes_done, "replay": replay})
        progress.close()
        if best is None or step % config.eval_every:
            summary, _ = evaluate_split(evaluator(config.select_split), config.eval_limit)
            if summary["sr"] > best_sr:
                best_sr, best = summary["sr"], learner.eval_weights()
                learner.eval_policy.save(run / "policy", vocab, {"feature_options": feature_options, "env": config.env,
                                                    "update": step})
        learner.eval_policy.load_state_dict(best)  # what the evaluators load: the selected weights
        results = {}
        for split in config.eval_splits:
            summary, trajectories = evaluate_split(evaluator(split))
            results[split] = summary
            record_evaluation(run, split, summary, trajectories, tracker, step)
        tracker.artifact(run / "config.yaml")
        tracker.artifact(run / "vocab.json")
        model_uri = tracker.log_policy(run, config.register_model, config.register_alias)
        atomic_write_bytes(run / "model_uri.txt", (model_uri + "\n").encode())
        rows = [(split, s) for split, s in results.items()]
        say(f"\n== {config.name}: best policy (selected on {config.select_split}), {step} updates, "
            f"{time.time() - t0:.0f} s")
        say(metrics.format_rows(rows))
        tracker.end("FINISHED")
        return results
    except BaseException:
        tracker.end("FAILED")
        raise
