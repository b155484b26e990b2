"""Experiment configs: YAML files in configs/, overridden with ``--set key=value`` (dotted keys).

Every key is declared once below, with its type and range: a pydantic schema. A config that breaks it is one
ValueError that lists every problem by its dotted key (``phases.1.updates``, ``env.max_steps``,
``model_config.hidden``) with what was expected, and every unknown key with the closest known one. The
sections ``env``, ``synthetic``, ``features`` and ``model_config`` hold the fields of what they configure
(EnvConfig, SynthConfig, FeatureSpec, the chosen model's config class), so a bad model option fails when the
config is loaded, before a run directory exists. Paths may use ``${VAR}`` / ``${VAR:-default}`` (environment
variables), resolved when the config is loaded.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import math
import operator
import os
import re
import types
import typing
from dataclasses import asdict, field, fields
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import (
    AfterValidator,
    ConfigDict,
    Field,
    Strict,
    TypeAdapter,
    ValidationError,
    WrapValidator,
    field_validator,
    model_validator,
)
from pydantic.dataclasses import dataclass

from vlndist.algos import registry as algo_registry
from vlndist.data.features import ROOM_PREFIX, WEIGHTING
from vlndist.data.spec import DataSpec, FeatureSpec
from vlndist.data.synth import SynthConfig
from vlndist.env.config import EnvConfig

# Phase fields an algorithm reads when it lists them in its phase_options (vlndist.algos.base.Algorithm)
ALGORITHM_OPTIONS = ("beta0", "beta_min", "il_weight", "critic_warmup", "label_smoothing")
LR_SCHEDULES = ("constant", "cosine")
PRECISIONS = ("fp32", "bf16")
# what only Ray mode reads: how many actors, their resources, their messages, the lag and failures it accepts
RAY_OPTIONS = ("workers", "worker_cpus", "worker_threads", "evaluator_cpus", "fragment_episodes", "max_policy_lag",
               "max_worker_failures", "sample_timeout_s", "eval_timeout_s")
FEATURE_KEYS = ("kind", "path")  # the FeatureSpec fields the section features sets (the others: feature_* keys)
# SACDiscreteConfig field -> the config key that sets it
SAC_KEYS = {"tau": "sac_tau", "init_alpha": "sac_init_alpha", "target_entropy_scale": "sac_target_entropy",
            "gamma": "gamma", "priority_eta": "replay_priority_eta"}
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")
# extra="forbid": an unknown key is an error; validate_default: the default phases become Phase too;
# coerce_numbers_to_str: a name or split written as a number (--set name=2024) is its text
_SCHEMA = ConfigDict(extra="forbid", validate_default=True, coerce_numbers_to_str=True)


# --- the schema's value types: each words its error as "expected ..." -------------------------------------
class _Problem(ValueError):
    """A problem the schema's validators find, kept by pydantic as its error's ``ctx["error"]``: ``kind``
    invalid (a value and what was expected), rejected (a class's own message about a field) or unknown_key
    (``context``: the closest known key)."""

    def __init__(self, kind: str, message: str, **context):
        super().__init__(message)
        self.kind, self.context = kind, context


def _expect(what, inner: bool = False) -> WrapValidator:
    """A value's errors worded as ``expected {what}`` (``what``: text, or a function giving it: the names of a
    registry that grows at run time). ``inner``: errors inside the value (a phase's own keys) stay its own."""

    def validate(value, handler):
        try:
            return handler(value)
        except ValidationError as e:
            if inner and all(err["loc"] for err in e.errors()):
                raise
            raise _Problem("invalid", f"expected {what() if callable(what) else what}") from None

    return WrapValidator(validate)


def _alternatives(values) -> str:
    values = [str(v) for v in values]
    return values[0] if len(values) == 1 else f"{', '.join(values[:-1])} or {values[-1]}"


_Int = Annotated[int, Strict()]  # not a bool, not a float, not a string
_Number = _Int | Annotated[float, Strict()]  # kept as written: an int stays an int


def _int(what: str, **bounds):
    return Annotated[_Int, Field(**bounds), _expect(what)]


def _number(what: str, **bounds):
    return Annotated[_Number, Field(**bounds), _expect(what)]


def _choice(*values):
    return Annotated[Literal[values], _expect(_alternatives(values))]


def _registered(names):
    """A name of a registry that code may add to (``names()``: its names now)."""

    def check(value: str) -> str:
        if value not in names():
            raise ValueError(value)
        return value

    return Annotated[str, Strict(), AfterValidator(check), _expect(lambda: f"one of {', '.join(names())}")]


def _model_names() -> list[str]:
    from vlndist.models.registry import MODELS

    return sorted(MODELS)


Count = _int("an int >= 1", ge=1)
Count0 = _int("an int >= 0", ge=0)
Probability = _number("a number in [0, 1]", ge=0, le=1)
Fraction = _number("a number in [0, 1)", ge=0, lt=1)
NonNegative = _number("a finite number >= 0", ge=0, lt=math.inf)
Positive = _number("a positive number", gt=0, lt=math.inf)
Finite = _number("a finite number", gt=-math.inf, lt=math.inf)
UnitInterval = _number("a number in (0, 1]", gt=0, le=1)
# null: chosen when the run starts (Ray mode fits the actors to the CPUs the cluster has free)
FittedCPUs = Annotated[Annotated[_Number, Field(gt=0, lt=math.inf)] | None,
                       _expect("a positive number of CPUs, or null (fitted to the cluster)")]
Timeout = Annotated[Annotated[_Number, Field(gt=0, lt=math.inf)] | None,
                    _expect("a positive number of seconds, or null (derived from the work of one call)")]
WeightAverage = _number("a decay in [0, 1) (0: off)", ge=0, lt=1)
Precision = _choice(*PRECISIONS)
Device = Annotated[str, Strict(), Field(pattern=r"^(auto|cpu|cuda(:\d+)?)$"), _expect("auto, cpu, cuda or cuda:N")]
Flag = Annotated[bool, Strict(), _expect("true or false")]
Text = Annotated[str, _expect("a string")]
Texts = Annotated[list[Text], _expect("a list of strings")]
Section = Annotated[dict, Strict(), _expect("a mapping of keys to values")]
Algorithm = _registered(algo_registry.names)
Model = _registered(_model_names)
PhaseLR = _number("a number in [0, 1) (0: the config's lr)", ge=0, lt=1)
LRSchedule = _choice(*LR_SCHEDULES)
FeatureVocab = _choice("train", "hash")
RoomPrefix = _choice(*ROOM_PREFIX)
FeatureWeighting = _choice(*WEIGHTING)
Ablation = _choice("none", "language", "vision")


@dataclass(config=_SCHEMA)
class Phase:
    """One stretch of training with one algorithm: ``updates`` optimiser steps."""

    algo: Algorithm
    updates: Count0
    # DAgger: probability of the teacher's action at the first update. BC: the probability of the teacher's
    # action at every step (1: plain demonstrations; below 1: a random other move instead, still labelled by
    # the teacher: noise injection, actors/rollout.py RolloutWorker._noisy)
    beta0: Probability = 1.0
    beta_min: Probability = 0.0
    lr: PhaseLR = 0.0  # the policy's learning rate in this phase; 0: the config's lr
    # how the learning rate moves over the phase's updates: "constant", or "cosine" (half a cosine from the
    # phase's rate at its first update down to 0 after its last, Loshchilov & Hutter 2017, SGDR, without restarts)
    lr_schedule: LRSchedule = "constant"
    # reinforce / sac: weight of an imitation term added to the loss, the cross-entropy to the oracle's labels
    # along the sampled paths: the "combination of Imitation Learning and Reinforcement Learning" that most R2R
    # agents train with (the report "11-777 Vision Language Navigation R2R" (external memory, contrastive alignment, DAgger) section 3.3, citing EnvDrop,
    # Tan et al. 2019, whose loss is L_RL + il_weight L_IL); 0: pure RL
    il_weight: NonNegative = 0.0
    # sac: the phase's first N updates step the twin Q heads alone (the shared encoder, the actor and the
    # temperature wait), so that the actor starts from Q-values of the policy it fine-tunes rather than from Q
    # heads that the earlier imitation phases never trained
    critic_warmup: Count0 = 0
    # bc / dagger: label smoothing eps of the cross-entropy to the teacher's (the oracle's) labels, spread over
    # each step's valid candidates only (vlndist/algos/bc.py; Szegedy et al. 2016, "Rethinking the Inception
    # Architecture", section 7); 0: plain cross-entropy
    label_smoothing: Fraction = 0.0

    @model_validator(mode="wrap")
    @classmethod
    def _unknown_keys(cls, data, handler):
        return _naming_unknown_keys(cls, data, handler)

    @model_validator(mode="after")
    def _options_of_its_algorithm(self):
        """An option the phase's algorithm does not read is a mistake, not a no-op."""
        defaults = {f.name: f.default for f in fields(Phase)}
        errors = []
        for name in ALGORITHM_OPTIONS:
            if getattr(self, name) != defaults[name] and name not in self.algorithm.phase_options:
                readers = [n for n in algo_registry.names() if name in algo_registry.algorithm(n).phase_options]
                who = f"{', '.join(readers) or 'no algorithm'} read{'s' if len(readers) == 1 else ''} it"
                errors.append(_error("invalid", (name,), getattr(self, name),
                                     f"expected {defaults[name]!r} for algo={self.algo!r} (only {who})"))
        _raise("Phase", errors)
        return self

    @property
    def algorithm(self):
        """The phase's algorithm class (:mod:`vlndist.algos.registry`)."""
        return algo_registry.algorithm(self.algo)

    def learning_rate(self, update: int, base: float) -> float:
        """The policy's learning rate at this phase's ``update`` (0-based): the phase's ``lr`` (or ``base``,
        the config's, where the phase sets none), scaled by the phase's ``lr_schedule``."""
        lr = self.lr or base
        if self.lr_schedule == "cosine":
            lr *= 0.5 * (1.0 + math.cos(math.pi * min(update, self.updates) / max(1, self.updates)))
        return lr

    def learner_options(self, update: int) -> dict:
        """The update options of the phase's algorithm at its ``update`` (0-based), the same in every mode."""
        return self.algorithm.options(self, update)

    def rollout_beta(self, update: int) -> float:
        """The rollouts' probability of the teacher's action at this phase's ``update`` (0-based)."""
        return self.algorithm.rollout_beta(self, update)


Phases = Annotated[list[Annotated[Phase, _expect("a phase: a mapping with algo and updates", inner=True)]],
                   _expect("a list of phases, each a mapping with algo and updates", inner=True)]


def _checked(schema, value, what: str):
    try:
        return TypeAdapter(schema).validate_python(value)
    except ValidationError as e:
        raise ValueError(f"{what}={value!r} is invalid: {e.errors()[0]['ctx']['error']}") from None  # a _Problem


def check_weight_average(value, what: str = "weight_average") -> float:
    """A weight-average decay: a number in [0, 1), 0 meaning off; else ValueError naming ``what``."""
    return float(_checked(WeightAverage, value, what))


def check_precision(value, what: str = "precision") -> str:
    """A learner precision: one of :data:`PRECISIONS`; else ValueError naming ``what``."""
    return _checked(Precision, value, what)


@dataclass(config=_SCHEMA)
class TrainConfig:
    name: Text = "run"
    data: Text = "synthetic"  # a data directory, or "synthetic" (generated under VLNDIST_CACHE)
    synthetic_seed: Count0 = 0
    synthetic: Section = field(default_factory=dict)  # SynthConfig fields of the generated world (default world: {})
    train_split: Text = "train"
    select_split: Text = "val_seen"
    eval_splits: Texts = field(default_factory=lambda: ["val_seen", "val_unseen"])
    env: Section = field(default_factory=dict)  # EnvConfig fields
    model: Model = "tree_transformer"
    model_config: Section = field(default_factory=dict)  # fields of the model's config class (vlndist.models)
    feature_dim: Count = 256
    # objects -> feature index: "train" (vocabulary of the train scans) or "hash"
    feature_vocab: FeatureVocab = "train"
    # "bath#cabinet": room word as its own token ("token"), dropped, or "join"ed
    feature_room_prefix: RoomPrefix = "token"
    # a token's value in a view: "area" (log(1 + 100 x box area)) or "presence"
    feature_weighting: FeatureWeighting = "area"
    # where features come from: {kind: objects | tsv | hdf5 | objects+tsv | objects+hdf5, path: FILE}; an image
    # kind reads R2R TSV (base64 float32 36 x D) or HDF5 (scan_viewpoint -> (36, D)) from path (default: the
    # single such file in the data directory's features/); objects+... puts both side by side
    features: Section = field(default_factory=dict)
    envs: Count = 32
    batch_episodes: Count = 32
    lr: Positive = 3e-4
    grad_clip: Positive = 2.0
    # exponential moving average of the weights for evaluation, selection and the saved policy (0: off; else
    # its decay d; the learner ramps it up as min(d, (1 + n) / (10 + n)), so over the first few thousand
    # updates it averages about the last tenth of them); rollouts act with the live weights
    weight_average: WeightAverage = 0.0
    entropy: Finite = 0.01
    gamma: Probability = 0.95
    phases: Phases = field(default_factory=lambda: [{"algo": "bc", "updates": 200}])
    eval_every: Count = 100
    eval_limit: Count0 = 0  # 0: every instruction of the selection split
    checkpoint_every: Count = 100
    time_budget_s: NonNegative = 0.0  # 0: no limit
    seed: Count0 = 0
    torch_threads: Count = 2
    # where the learner trains: "auto" = the first CUDA GPU torch sees (under Ray, the one given to the job's
    # entrypoint: `ray job submit --entrypoint-num-gpus 1`), else the CPU; or "cpu", "cuda", "cuda:N".
    # Rollout workers and evaluators act on CPU either way (small batches, one torch thread each).
    learner_device: Device = "auto"
    # the learner's forward and loss: "fp32", or "bf16" (mixed precision under torch.autocast; weights,
    # gradients and the optimiser stay fp32). On a CPU with AVX512-BF16 or AMX a quickstart update is about
    # 1.3x faster in bf16 (docs/BENCHMARKS.md, "Learner updates per second"); without them bf16 is emulated
    # and slower
    learner_precision: Precision = "fp32"
    ablate: Ablation = "none"  # "language": instructions replaced by padding; "vision": features by zeros
    replay_capacity: Count = 200_000  # SAC-discrete: steps kept in the recurrent replay
    demo_episodes: Count0 = 0  # SAC-discrete: teacher episodes put in the demonstration store (RECED / R2D3)
    demo_ratio: Probability = 0.0  # ... and their share of each sampled batch
    # recurrent replay (R2D2, Kapturowski et al. 2019) for the algorithms that train on it (sac): windows of
    # this many decisions (0: whole episodes), each after up to replay_burn_in decisions that only rebuild the
    # recurrent state, from the state the rollout worker stored every replay_state_stride decisions (0: none
    # stored; the burn-in starts from the initial state). Prioritized sampling: P(i) ~ p_i^alpha, importance
    # weights (N P(i))^-beta, the priority p = eta max|delta| + (1 - eta) mean|delta| of a sequence's TD errors
    replay_sequence_length: Count0 = 0
    replay_burn_in: Count0 = 0
    replay_state_stride: Count0 = 0
    replay_prioritized: Flag = False
    replay_priority_alpha: NonNegative = 0.6
    replay_priority_beta: Probability = 0.4
    replay_priority_eta: Probability = 0.9
    sac_tau: UnitInterval = 0.005
    # SAC-discrete's temperature: its value at the first update, and the target entropy per state as a share of
    # log |A(s)| (Christodoulou 2019 uses 0.98; a policy fine-tuned after imitation wants far less, or the
    # temperature spreads it towards uniform: docs/TRAINING.md)
    sac_init_alpha: Positive = 1.0
    sac_target_entropy: UnitInterval = 0.98
    register_model: Text = ""  # MLflow registry: register the selected policy under this name ("" = do not)
    register_alias: Text = "champion"  # ... and point this alias at the new version
    # --- distributed training on Ray (learner/distributed.py); local mode refuses them (RAY_OPTIONS) ------
    workers: Count = 2  # rollout worker actors
    # CPUs Ray reserves per rollout worker / per evaluator actor (fractions allowed). null: fitted when the run
    # starts, so that the workers and the evaluators (one per evaluated split) share the CPUs the cluster has
    # free, at most worker_threads each; a number is used as it is. Either way a run whose actors cannot all be
    # placed (or would get under 0.1 CPU each) stops before training, naming the CPUs needed and the cluster's
    worker_cpus: FittedCPUs = None
    worker_threads: Count = 1  # torch threads per rollout worker and evaluator
    evaluator_cpus: FittedCPUs = None
    fragment_episodes: Count0 = 0  # finished episodes per worker message; 0: ceil(batch_episodes / workers)
    max_policy_lag: Count0 = 2  # fragments acted by a policy more than this many versions old are dropped
    max_worker_failures: Count0 = 10  # rollout worker / replay server failures tolerated before the run stops
    # seconds a rollout worker's collect call may run (from when the worker is placed and built); past it the
    # worker is killed, replaced and counted as a failure (max_worker_failures). null: 1 s per batched env step
    # of a fragment (ceil(fragment episodes / envs) x env max_steps), at least 120 s
    sample_timeout_s: Timeout = None
    # seconds one evaluation of a split may run; past it (or when the evaluator dies) the evaluator is replaced
    # and the evaluation retried, 3 tries in all. null: 1 s per batched env step of the split, at least 600 s
    eval_timeout_s: Timeout = None

    @model_validator(mode="wrap")
    @classmethod
    def _unknown_keys(cls, data, handler):
        return _naming_unknown_keys(cls, data, handler)

    @field_validator("env", "synthetic", "features", "model_config")
    @classmethod
    def _section_fields(cls, value: dict, info) -> dict:
        """A section holds fields of what it configures, of their declared types, with values it accepts."""
        from vlndist.models.registry import MODELS

        if info.field_name == "model_config":
            model = info.data.get("model")  # absent when bad: its own error names it
            return _section(MODELS[model][1], value) if model in MODELS else value
        if info.field_name == "features":
            return _section(FeatureSpec, value, FEATURE_KEYS)
        return _section({"env": EnvConfig, "synthetic": SynthConfig}[info.field_name], value)

    @model_validator(mode="after")
    def _consistent(self):
        """What no key decides alone: the replay options against the model and the phases; SAC's options."""
        from vlndist.algos import SACDiscreteConfig
        from vlndist.models.registry import MODELS

        errors = []
        for name in ("replay_burn_in", "replay_state_stride"):
            if not getattr(self, name):
                continue
            if self.replay_sequence_length == 0:
                errors.append(_error("invalid", (name,), getattr(self, name), "expected 0 with "
                                     "replay_sequence_length=0 (whole episodes start from the initial state; set "
                                     "replay_sequence_length)"))
            elif not MODELS[self.model][0].recurrent:
                errors.append(_error("invalid", (name,), getattr(self, name), f"expected 0 for model={self.model!r} "
                                     "(it has no recurrent state: its observation holds the whole history)"))
        if self.replay_sequence_length or self.replay_prioritized:
            key = "replay_sequence_length" if self.replay_sequence_length else "replay_prioritized"
            for p in self.phases:
                if p.algorithm.uses_replay and not p.algorithm.sequence_replay:
                    off = "0" if key == "replay_sequence_length" else "false"
                    errors.append(_error("invalid", (key,), getattr(self, key), f"expected {off} with a {p.algo} phase "
                                         "(its replay is sampled as whole episodes, uniformly; only sac trains on "
                                         "sequences and priorities)"))
                    break
        errors += _construct(SACDiscreteConfig, self._sac_options(), {k: (v,) for k, v in SAC_KEYS.items()})
        _raise("TrainConfig", errors)
        return self

    def _sac_options(self) -> dict:
        return {**{k: getattr(self, v) for k, v in SAC_KEYS.items()}, "demo_coef": 1.0 if self.demo_episodes else 0.0}

    @property
    def sac_config(self):
        """The SAC-discrete loss's options from this config (``sac_*`` keys, ``gamma``; the demonstration term
        on when there are demonstrations)."""
        from vlndist.algos import SACDiscreteConfig

        return SACDiscreteConfig(**self._sac_options())

    @property
    def synth_config(self) -> SynthConfig:
        return SynthConfig(**self.synthetic)

    @property
    def env_config(self) -> EnvConfig:
        return EnvConfig.from_kwargs(**self.env)

    @property
    def data_spec(self) -> DataSpec:
        """Where the config's data is (``data``, ``synthetic_seed``, ``synthetic``)."""
        return DataSpec(self.data, self.synthetic_seed, dict(self.synthetic))

    @property
    def feature_spec(self) -> FeatureSpec:
        """How observations become features (``features`` and the ``feature_*`` keys)."""
        return FeatureSpec(self.feature_dim, self.feature_vocab, self.feature_room_prefix, self.feature_weighting,
                           kind=self.features.get("kind", "objects"), path=str(self.features.get("path") or ""))

    def ray_options_set(self) -> list[str]:
        """The Ray-mode keys (actor placement, fragments, policy lag, failures) this config sets to other than
        their defaults, as ``key=value``: local mode, which runs one worker in its own process, refuses them."""
        defaults = {f.name: f.default for f in fields(TrainConfig) if f.name in RAY_OPTIONS}
        return [f"{k}={getattr(self, k)!r}" for k in RAY_OPTIONS if getattr(self, k) != defaults[k]]

    def to_dict(self) -> dict:
        return asdict(self)


# --- the errors: located, unknown keys named with the closest known one, worded as one message -------------
_UNKNOWN = ("unexpected_keyword_argument", "extra_forbidden", "invalid_key")  # pydantic's types of an unknown key


def _error(kind: str, loc: tuple, value, message: str, **context) -> dict:
    """One error of a ValidationError: a :class:`_Problem` of ``value`` at ``loc`` (the key path inside what is
    being validated)."""
    problem = _Problem(kind, message, **context)
    return {"type": "value_error", "loc": tuple(loc), "input": value, "ctx": {"error": problem}}


def _again(err: dict, loc: tuple | None = None) -> dict:
    """An error of ``ValidationError.errors()`` as one to raise again (at ``loc``)."""
    again = {"type": err["type"], "loc": err["loc"] if loc is None else loc, "input": err["input"]}
    return {**again, "ctx": err["ctx"]} if "ctx" in err else again


def _raise(title: str, errors: list[dict]) -> None:
    if errors:
        raise ValidationError.from_exception_data(title, errors)


def _closest(key, known: list[str]) -> str:
    """The known key ``key`` most likely means: the one its words abbreviate (learning_rate: lr), else the
    closest spelling (difflib); "" when none is close."""
    if not isinstance(key, str):
        return ""
    initials = "".join(w[0] for w in key.split("_") if w)
    if len(initials) > 1 and initials in known:
        return initials
    return next(iter(difflib.get_close_matches(key, known, n=1)), "")


def _unknown(key, known: list[str], owner: str = "") -> dict:
    """An unknown key's error: its closest known key; else the known ones (a small section) or the class
    whose fields they are (``owner``)."""
    return _error("unknown_key", (key,), key, "unknown key", suggestion=_closest(key, known), owner=owner,
                  known=", ".join(known) if len(known) <= 6 else "")


def _naming_unknown_keys(cls, data, handler):
    """``handler(data)`` (a wrap validator's), with the keys ``cls`` has no field for named as unknown keys."""
    try:
        return handler(data)
    except ValidationError as e:
        errors = e.errors()
        if not any(err["type"] in _UNKNOWN and len(err["loc"]) == 1 for err in errors):
            raise
        known = [f.name for f in fields(cls)]
        raise ValidationError.from_exception_data(e.title, [
            _unknown(err["loc"][0], known) if err["type"] in _UNKNOWN and len(err["loc"]) == 1 else _again(err)
            for err in errors]) from None


_SCALARS = {bool: (Annotated[bool, Strict()], "true or false"), int: (_Int, "an int"),
            float: (Annotated[float, Strict()], "a number"), str: (Annotated[str, Strict()], "a string"),
            type(None): (type(None), "null")}


def _strictly(tp):
    """A dataclass field's declared type (a scalar, or a union of scalars) checked strictly (``"64"`` is no
    int), its errors worded as ``expected ...``; any other type: as it is (the class checks it)."""
    members = typing.get_args(tp) if typing.get_origin(tp) in (Union, types.UnionType) else (tp,)
    if not all(m in _SCALARS for m in members):
        return Any
    expected = " or ".join(_SCALARS[m][1] for m in members)
    return Annotated[functools.reduce(operator.or_, (_SCALARS[m][0] for m in members)), _expect(expected)]


@functools.cache
def _field_checks(cls) -> dict[str, TypeAdapter]:
    """name -> a check of its declared type, of each field of the dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    return {f.name: TypeAdapter(_strictly(hints[f.name])) for f in dataclasses.fields(cls) if f.init}


def _section(cls, value: dict, keys: tuple[str, ...] | None = None) -> dict:
    """``value``, a section of the config, when its keys are fields of the dataclass ``cls`` (or ``keys`` of
    them), each of its declared type, and ``cls(**value)`` accepts them; else a ValidationError naming each
    unknown key, each value of the wrong type, or the field ``cls`` rejects."""
    checks = _field_checks(cls)
    if keys is not None:
        checks = {k: checks[k] for k in keys}
    errors = []
    for key, v in value.items():
        if key not in checks:
            errors.append(_unknown(key, list(checks), cls.__name__))
            continue
        try:
            checks[key].validate_python(v)
        except ValidationError as e:
            errors += [_again(err, (key, *err["loc"])) for err in e.errors()]
    _raise(cls.__name__, errors or _construct(cls, value))
    return value


def _construct(cls, kwargs: dict, where: dict[str, tuple] | None = None) -> list[dict]:
    """The error of ``cls(**kwargs)`` (none when it accepts them): its ValueError, located at the field it
    names first (``where[field]``; default: the field itself)."""
    try:
        cls(**kwargs)
        return []
    except ValueError as e:
        message = str(e)
        where = where or {f.name: (f.name,) for f in dataclasses.fields(cls)}
        named = sorted((m.start(), name) for name in where if (m := re.search(rf"\b{re.escape(name)}\b", message)))
        name = named[0][1] if named else None
        return [_error("rejected", where[name] if name else (), kwargs.get(name), message)]


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _describe(err: dict) -> str:
    """One problem of a config, by its dotted key: the bad value and what was expected, or an unknown key."""
    key = ".".join(str(p) for p in err["loc"])
    problem = (err.get("ctx") or {}).get("error")
    if isinstance(problem, _Problem):
        kind, message, context = problem.kind, str(problem), problem.context
    else:  # one of pydantic's own (a missing phase key)
        kind, message, context = err["type"], err["msg"], {}
    if kind == "unknown_key":
        parent = key.rpartition(".")[0]
        if context.get("suggestion"):
            return f"unknown key {key!r} (did you mean {'.'.join(filter(None, (parent, context['suggestion'])))!r}?)"
        if context.get("known"):
            return f"unknown key {key!r} (known: {context['known']})"
        return f"unknown key {key!r}" + (f" (not a field of {context['owner']})" if context.get("owner") else "")
    if kind == "missing":
        return f"{key} is missing"
    if kind == "rejected" or not key:
        return message if not key or key in message else f"{key}: {message}"
    return f"{key}={_shown(err['input'])} is invalid: {message}"


def _config_error(where, e: ValidationError) -> ValueError:
    """The ValueError of a config (read from ``where``) that does not validate: each problem on its own line."""
    problems = list(dict.fromkeys(_describe(err) for err in e.errors()))
    if len(problems) == 1:
        return ValueError(f"{where}: {problems[0]}")
    return ValueError(f"{where}: {len(problems)} problems:\n" + "\n".join(f"  {p}" for p in problems))


def _expand(value):
    if isinstance(value, str):
        return _VAR.sub(lambda m: os.environ.get(m.group(1), m.group(2) or ""), value)
    if isinstance(value, list):
        return [_expand(v) for v in value]
    if isinstance(value, dict):
        return {k: _expand(v) for k, v in value.items()}
    return value


def _parse_value(text: str):
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """``key=value`` overrides with dotted keys into nested dicts (``env.reward=distance``); the value is
    parsed as YAML. Unknown keys are named when the config is validated (:func:`load_config`)."""
    out = copy.deepcopy(raw)
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected key=value")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {key}: {p!r} is not a section")
        node[parts[-1]] = _parse_value(value)
    return out


def config_dir() -> Path:
    """The experiment configs that ship with vlndist: ``vlndist/configs`` of an installed wheel (setup.py maps
    the checkout's top-level ``configs/`` folder there), else that ``configs/`` folder beside the packages (a
    checkout, or an editable install of one)."""
    import vlndist

    package = Path(vlndist.__file__).resolve().parent
    for candidate in (package / "configs", package.parent / "configs"):
        if any(candidate.glob("*.yaml")):
            return candidate
    raise FileNotFoundError(f"no packaged configs: neither {package / 'configs'} nor {package.parent / 'configs'} "
                            "holds *.yaml (a broken install?)")


def config_description(path: Path, width: int = 100) -> str:
    """A config's one-line description: the first sentence of its leading comment block, cut to ``width``
    characters at a word boundary."""
    words = []
    for line in Path(path).read_text().splitlines():
        if not line.startswith("#"):
            break
        words += line.lstrip("#").split()
    text = ""
    for w in words:
        text = f"{text} {w}" if text else w
        if w.endswith(".") and not re.fullmatch(r"(e\.g|i\.e|cf|vs|etc|al)\.", w, re.IGNORECASE):
            break
    if len(text) > width:
        text = text[: width - 1].rsplit(" ", 1)[0].rstrip(",;:") + "\u2026"
    return text


def packaged_configs() -> dict[str, Path]:
    """name -> file of every packaged config (:func:`config_dir`), sorted by name."""
    return {p.stem: p for p in sorted(config_dir().glob("*.yaml"))}


def find_config(name: str | Path) -> Path:
    """A config file: ``name`` itself when it is a file, else the packaged config of that name (``smoke`` or
    ``smoke.yaml``); a ValueError listing the packaged names when neither exists."""
    path = Path(name).expanduser()
    if path.is_file():
        return path
    if path.parent == Path(".") and path.suffix in ("", ".yaml"):
        packaged = packaged_configs()
        if path.stem in packaged:
            return packaged[path.stem]
        raise ValueError(f"config {str(name)!r}: no such file, and no packaged config of that name (packaged: "
                         f"{', '.join(packaged)}; `vlndist configs` lists them)")
    raise ValueError(f"{path}: cannot read the config: no such file")


def load_config(path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
    """The config in ``path`` (a YAML file, or the name of a packaged config: :func:`find_config`) with
    ``overrides`` (``key=value``) applied; one ValueError naming every problem when it does not validate."""
    path = find_config(path)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: cannot read the config: {e}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: a config is a mapping of keys to values")
    raw = _expand(apply_overrides(raw, overrides or []))
    raw.setdefault("name", path.stem)
    try:
        return TypeAdapter(TrainConfig).validate_python(raw)
    except ValidationError as e:
        raise _config_error(path, e) from None
