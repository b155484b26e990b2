"""What a training needs before its loop, the same in every mode: the run directory with its resolved config
and vocabulary, the data and features (a synthetic world generated on first use), the policy and the Learner."""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import torch
import yaml

from actors.rollout import WorkerSpec
from vlndist.data import DataDir
from vlndist.data.check import warn_gold_path_jumps
from vlndist.data.features import FeatureStore, open_features
from vlndist.data.paths import atomic_write_bytes
from vlndist.data.spec import feature_words
from vlndist.data.tokenizer import Vocabulary
from vlndist.models import build_policy

from .config import TrainConfig
from .learner import Learner, resolve_device


def default_run_dir(config: TrainConfig) -> Path:
    root = Path(os.environ.get("VLNDIST_RUNS") or "runs")
    return (root / f"{config.name}-{time.strftime('%Y%m%d-%H%M%S')}").resolve()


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
    worker_spec: WorkerSpec  # the rollout workers' spec (evaluators: ``worker_spec.evaluator(split)``)


def prepare_run(config: TrainConfig, out: Path | None) -> RunSetup:
    """Seeds torch, creates the run directory with its resolved config.yaml and vocab.json, opens the data
    and features (generating the synthetic world on first use) and builds the policy and the Learner."""
    torch.set_num_threads(config.torch_threads)
    torch.manual_seed(config.seed)
    data_dir = config.data_spec.resolve()  # missing data fails before the run directory is made
    run = Path(out).resolve() if out else default_run_dir(config)
    run.mkdir(parents=True, exist_ok=True)
    data = DataDir(data_dir)
    env_config = config.env_config
    cfg_dict = {**config.to_dict(), "data": str(data_dir)}
    atomic_write_bytes(run / "config.yaml", yaml.safe_dump(cfg_dict, sort_keys=False).encode())
    # a gold path step that is no edge: the expert's labels and the path metrics disagree with the env's moves
    warn_gold_path_jumps(data, [config.train_split, config.select_split, *config.eval_splits])
    vocab = Vocabulary.build(e.instruction for e in data.episodes(config.train_split))
    vocab.save(run / "vocab.json")
    feature_options = config.feature_spec.options(data, config.train_split)
    features = open_features(data_dir, feature_options)
    if config.feature_spec.kind != "objects":  # an image file must cover every house the run visits
        features.validate(data.scan(name) for name in _scans_of(data, [config.train_split, config.select_split,
                                                                        *config.eval_splits]))
    policy = build_policy(config.model, config.model_config, len(vocab), features.dim)
    policy.set_feature_words(feature_words(vocab, feature_options, features.dim))
    learner = Learner(policy, data, config.train_split, env_config.replace(shuffle=True), vocab, features,
                      config.batch_episodes, lr=config.lr, grad_clip=config.grad_clip, config=config,
                      ablate=config.ablate, device=resolve_device(config.learner_device),
                      weight_average=config.weight_average, algorithms=tuple(p.algo for p in config.phases),
                      precision=config.learner_precision)
    spec = WorkerSpec.from_config(config, data_dir, vocab, feature_options)
    return RunSetup(run, data_dir, data, env_config, vocab, feature_options, features, policy, learner, spec)


def _scans_of(data: DataDir, splits: list[str]) -> list[str]:
    """The houses of these splits, each once, in order (an image feature file must cover them all)."""
    return list(dict.fromkeys(e.scan for split in dict.fromkeys(splits) for e in data.episodes(split)))
