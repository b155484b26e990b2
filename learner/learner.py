"""Learner: trains the policy on stored episodes (ids), re-simulated into model inputs.

A plain class (DESIGN principle 2). ``update(episodes, algo)`` rebuilds the observations of the episodes
(:func:`vlndist.replay.resimulate`), re-evaluates every step with gradients (``Policy.evaluate``) and applies
one optimiser step of the algorithm's loss (a :class:`vlndist.algos.Algorithm` from the registry) plus the
policy's auxiliary losses. It never asks which algorithm it runs.

Given ``windows`` (R2D2 sequences, :meth:`vlndist.replay.SequenceBatch.windows`), the episodes are still
re-simulated from their start (the env only replays from there), then each row of the batch is cut to its
window's decisions, and its recurrent state is rebuilt from the stored state (or the initial one) through
the burn-in steps before them, without gradient (:class:`vlndist.algos.base.BurnIn`). Whole episodes are the
windows ``(0, T, 0, -1)``: one code path.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from vlndist import algos
from vlndist.algos.base import BurnIn, pad_field
from vlndist.data import DataDir
from vlndist.data.features import FeatureStore
from vlndist.env.batch import BatchEnv
from vlndist.env.config import EnvConfig
from vlndist.models import InputBuilder, Policy
from vlndist.replay import EpisodeRecord, resimulate, whole_windows

from .config import check_precision, check_weight_average

def resolve_device(name: str = "auto") -> torch.device:
    """The config's ``learner_device`` as a torch device: "auto" is the first CUDA GPU torch sees (under
    Ray, the GPU given to the job's entrypoint), else the CPU. Asking for a GPU that is not there is an error
    saying how to get one."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        import os

        if not torch.cuda.is_available():
            raise ValueError(f"config learner_device={name!r}, but torch sees no CUDA GPU (torch {torch.__version__}, "
                             f"CUDA build {torch.version.cuda}, CUDA_VISIBLE_DEVICES="
                             f"{os.environ.get('CUDA_VISIBLE_DEVICES', 'unset')}); under Ray give the job's "
                             "entrypoint one (`ray job submit --entrypoint-num-gpus 1`) or set learner_device=cpu")
        if (device.index or 0) >= torch.cuda.device_count():
            raise ValueError(f"config learner_device={name!r}, but torch sees {torch.cuda.device_count()} GPU(s)")
    return device


class Learner:
    def __init__(self, policy: Policy, data: DataDir, split: str, env_config: EnvConfig, vocab,
                 features: FeatureStore, batch_episodes: int, lr: float = 1e-4, grad_clip: float = 2.0,
                 config=None, ablate: str = "none", device: str | torch.device = "cpu",
                 weight_average: float = 0.0, algorithms: tuple = (), precision: str = "fp32"):
        """``device``: where the policy trains (the inputs are built on the CPU and moved there once per
        update); :meth:`weights` are always CPU tensors, for rollout workers and checkpoints.
        ``config``: the training config the algorithms read their settings from (``gamma``, ``entropy``,
        ``sac_*``, ...; None: each algorithm's defaults). ``algorithms``: the names a run will use, built now
        (others are built on first use). ``weight_average`` (0 = off, else a decay in (0, 1)): keep an
        exponential moving average of the weights (Polyak and Juditsky 1992; :meth:`eval_weights`), which is
        what evaluation, selection and the saved policy use; rollouts still act with the live weights.
        ``precision``: "fp32", or "bf16" for the forward and the loss under ``torch.autocast`` (mixed
        precision: the weights, their gradients and the optimiser stay fp32; matmuls run in bfloat16, which
        CPUs with AVX512-BF16 or AMX and recent GPUs do natively)."""
        self.device = torch.device(device)
        self.precision = check_precision(precision)
        self.policy = policy.to(self.device)
        env = BatchEnv(data, split, batch_episodes, env_config, vocab=vocab, autoreset=False)
        self.env = env
        if ablate == "language":
            env.blank_instructions()
        self.inputs = InputBuilder(env.world, features, zero_features=ablate == "vision")
        self.optimizer = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=0.0)
        self.grad_clip = grad_clip
        self.config = config
        self.algorithms: dict[str, algos.Algorithm] = {}
        for name in algorithms:
            self.algorithm(name)
        self.auxiliaries = algos.auxiliary_terms(policy)
        self.weight_average = check_weight_average(weight_average)
        self.average = copy.deepcopy(policy).eval().requires_grad_(False) if weight_average else None
        self.version = 0
        self.updates = 0
        self.priorities = None  # the last update's per-sample replay priorities (sequence_replay algorithms)

    def algorithm(self, algo) -> "algos.Algorithm":
        """The run's object of algorithm ``algo`` (a registered name), built on first use."""
        if algo not in self.algorithms:
            self.algorithms[algo] = algos.algorithm(algo)(self.policy, self.config, self.device)
        return self.algorithms[algo]

    def batch(self, records: list[EpisodeRecord], fields: tuple = (), demo=None, bootstrap: bool = False,
              windows=None, weights=None) -> algos.Batch:
        """The records re-simulated into model inputs on the device, with ``fields`` padded to (B, T); with
        ``bootstrap``, also the state each truncated episode (or window cut before its episode's end) was cut
        off in (``Batch.bootstrap``). ``windows`` (B, 4) int: each row's ``start, end, burn_in_start,
        state_row`` (None: whole episodes); ``weights`` (B,): importance weights (``Batch.weights``)."""
        steps, valid = resimulate(self.env, records, final=bootstrap)
        n, rows = len(records), np.arange(len(records))
        obs = {k: np.stack([o[k][:n] for o in steps], axis=1) for k in steps[0]}
        T = np.array([r.steps for r in records])
        start, end, burn_start, state_row = (whole_windows(T) if windows is None else np.asarray(windows, np.int64)).T
        if not ((0 <= burn_start) & (burn_start <= start) & (start < end) & (end <= T)).all():
            raise ValueError("Learner.batch: windows must satisfy 0 <= burn_in_start <= start < end <= the episode's steps")
        length = end - start
        width = int(length.max()) + int(bootstrap)

        def cut(first: np.ndarray, w: int) -> dict:  # columns first .. first + w - 1 of every row (clipped)
            cols = np.minimum(first[:, None] + np.arange(w), len(steps) - 1)
            return {k: v[rows[:, None], cols] for k, v in obs.items()}

        window_obs = cut(start, width)
        valid = np.arange(width)[None, :] < length[:, None]
        boot = None
        if bootstrap:
            last_stop = obs["stop_index"][rows, T - 1]
            truncated = np.array([int(r.actions[-1]) for r in records]) != last_stop
            boot_np = np.zeros((n, width), dtype=bool)
            boot_np[rows, length] = truncated | (end < T)  # a window cut early goes on from its next state
            boot = torch.from_numpy(boot_np).to(self.device)
        valid_t = torch.from_numpy(np.ascontiguousarray(valid)).to(self.device)
        tokens = torch.from_numpy(self.env.ep_tokens[np.asarray([r.episode for r in records])]).long().to(self.device)
        tokens = tokens[:, : max(1, int((tokens != 0).sum(1).max()))]
        demo_t = None if demo is None else torch.as_tensor(np.array(demo, dtype=bool), device=self.device)
        weights_t = None if weights is None else torch.as_tensor(np.asarray(weights, np.float32), device=self.device)
        burn_steps = start - burn_start
        burn_in = self._burn_in(records, burn_steps, state_row, cut(burn_start, int(burn_steps.max())))
        return algos.Batch(records, valid_t, self.inputs(window_obs).to(self.device), window_obs, tokens, self.env,
                           {f: pad_field(records, f, width, self.device, start) for f in dict.fromkeys(fields)},
                           demo_t, boot, burn_in, weights_t, self.inputs)

    def _burn_in(self, records: list, steps: np.ndarray, state_row: np.ndarray, burn_obs: dict) -> BurnIn | None:
        """Where each window's recurrent state starts: None when every row starts at its episode's start
        from the initial state (whole episodes; and always for a policy without recurrent state, whose
        observation holds its whole history)."""
        if not self.policy.recurrent or not (steps.any() or (state_row >= 0).any()):
            return None
        has = state_row >= 0
        width = next((r.recurrent_state.shape[1] for r, h in zip(records, has) if h), 1)
        stored = np.zeros((len(records), width), dtype=np.float32)
        for i in np.flatnonzero(has):
            stored[i] = records[i].recurrent_state[state_row[i]]
        t = lambda a: torch.from_numpy(a).to(self.device)  # noqa: E731
        burn = self.inputs(burn_obs).to(self.device) if steps.any() else None
        return BurnIn(t(stored), t(has), burn, t(steps))

    def state(self) -> dict:
        """What a checkpoint needs beyond the weights: the optimiser's state, each algorithm's own state, the
        weight average."""
        state = {"optimizer": self.optimizer.state_dict(),
                 "algorithms": {name: a.state_dict() for name, a in self.algorithms.items()}}
        if self.average is not None:
            state["average"] = _cpu(self.average.state_dict())
        return state

    def load_state(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        if "algorithms" not in state and "target" in state:  # a checkpoint from before algorithm objects
            state = {**state, "algorithms": {"sac": {k: state[k] for k in ("alpha_optimizer", "log_alpha", "target")}}
                     if "sac" in self.algorithms else {}}
        for name, algo_state in state.get("algorithms", {}).items():
            self.algorithm(name).load_state_dict(algo_state)
        if self.average is not None:
            if "average" not in state:
                raise ValueError("the checkpoint has no weight average, but the config sets weight_average")
            self.average.load_state_dict(state["average"])

    def update(self, episodes: list[EpisodeRecord], algo: str, demo: np.ndarray | None = None, weights=None,
               windows=None, **options) -> dict:
        """One optimiser step on these episodes with the named algorithm; returns the named losses.
        ``demo`` (bool per episode): expert demonstrations (SAC-discrete's demonstration term). ``weights``
        and ``windows``: prioritized replay's importance weights and the R2D2 windows of the episodes
        (:meth:`batch`), for an algorithm with ``sequence_replay``; its new priorities of the samples are
        then in :attr:`priorities`. ``options``: the algorithm's update options
        (``Algorithm.update_options``; ``Algorithm.options(phase, update)`` gives them for a config phase);
        one it does not take is an error, raised before any work."""
        algorithm = self.algorithm(algo)
        algorithm.check_options(options)
        if (weights is not None or windows is not None) and not algorithm.sequence_replay:
            raise ValueError(f"{algo} trains on whole episodes, uniformly sampled: it takes no weights or windows")
        algorithm.begin(self.policy, **options)
        aux = self.auxiliaries if algorithm.with_auxiliaries(**options) else []
        self.policy.train()
        fields = algorithm.fields + tuple(f for term in aux for f in term.fields)
        batch = self.batch(episodes, fields, demo, bootstrap=algorithm.bootstrap, windows=windows, weights=weights)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            out = batch.evaluate(self.policy)
            loss, stats = algorithm.loss(batch, out, self.policy, **options)
            self.priorities = algorithm.priorities
            for term in aux:
                extra, term_stats = term(batch, out, self.policy)
                loss = loss + extra
                stats.update(term_stats)
        loss = loss.float()
        stats = {f"train/{k}": v for k, v in algos.base.scalars(stats).items()}
        self.optimizer.zero_grad(set_to_none=True)
        algorithm.zero_grad()
        loss.backward()
        algorithm.after_backward(self.policy, **options)
        stats["train/grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.grad_clip))
        self.optimizer.step()
        algorithm.after_step(self.policy, **options)
        if self.average is not None:
            # the decay ramps up as (1 + n) / (10 + n) (as TensorFlow's ExponentialMovingAverage with
            # num_updates), so the first updates are not averaged with the initial weights for long
            n = self.updates
            algos.soft_update(self.average, self.policy, 1.0 - min(self.weight_average, (1 + n) / (10 + n)))
        self.updates += 1
        self.version += 1
        self.policy.eval()
        return stats

    def set_lr(self, lr: float) -> None:
        """The policy optimiser's learning rate from now on (a phase may set its own)."""
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def weights(self) -> dict:
        """The policy's state dict as CPU tensors (copies)."""
        return _cpu(self.policy.state_dict())

    @property
    def eval_policy(self) -> Policy:
        """The module evaluation, selection and the saved policy use: the weight average when there is one."""
        return self.policy if self.average is None else self.average

    def eval_weights(self) -> dict:
        """:attr:`eval_policy`'s state dict as CPU tensors (copies)."""
        return _cpu(self.eval_policy.state_dict())


def _cpu(state: dict) -> dict:
    return {k: v.detach().to("cpu", copy=True) for k, v in state.items()}
