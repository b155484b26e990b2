"""Learner: trains the policy on stored episodes (ids), re-simulated into model inputs.

A plain class (DESIGN principle 2). ``update(episodes, algo)`` rebuilds the observations of the episodes
with a :class:`Resimulator`, re-evaluates every step with gradients (``Policy.evaluate``) and applies one
optimiser step of the named algorithm's loss (:mod:`vlndist.algos`).
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from vlndist import algos
from vlndist.data import DataDir
from vlndist.data.features import FeatureStore
from vlndist.env.batch import BatchEnv
from vlndist.env.config import EnvConfig
from vlndist.models import InputBuilder, Policy
from vlndist.replay import NO_ORACLE, EpisodeRecord, resimulate

from .config import check_weight_average

ALGOS = ("bc", "dagger", "reinforce", "sac")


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
                 reinforce: "algos.REINFORCEConfig | None" = None, ablate: str = "none",
                 sac: "algos.SACDiscreteConfig | None" = None, device: str | torch.device = "cpu",
                 weight_average: float = 0.0):
        """``device``: where the policy trains (the inputs are built on the CPU and moved there once per
        update); :meth:`weights` are always CPU tensors, for rollout workers and checkpoints.
        ``weight_average`` (0 = off, else a decay in (0, 1)): keep an exponential moving average of the
        weights (Polyak and Juditsky 1992; :meth:`eval_weights`), which is what evaluation, selection and the
        saved policy use; rollouts still act with the live weights."""
        self.device = torch.device(device)
        self.policy = policy.to(self.device)
        env = BatchEnv(data, split, batch_episodes, env_config, vocab=vocab, autoreset=False)
        self.env = env
        if ablate == "language":
            env.blank_instructions()
        self.inputs = InputBuilder(env.world, features, zero_features=ablate == "vision")
        self.optimizer = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=0.0)
        self.grad_clip = grad_clip
        self.reinforce = reinforce or algos.REINFORCEConfig()
        # SAC-discrete: a target copy of the policy (its Q heads give the TD targets) and the temperature
        self.sac = sac or algos.SACDiscreteConfig()
        self.target = copy.deepcopy(policy).eval().requires_grad_(False)
        alpha = algos.init_log_alpha(self.sac)
        self.log_alpha = torch.nn.Parameter(alpha.detach().to(self.device), requires_grad=alpha.requires_grad)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=lr)
        self.weight_average = check_weight_average(weight_average)
        self.average = copy.deepcopy(policy).eval().requires_grad_(False) if weight_average else None
        self.version = 0
        self.updates = 0

    def _forward(self, records: list[EpisodeRecord]):
        ids = [r.episode for r in records]
        steps, valid = resimulate(self.env, records)
        n = len(records)
        obs = {k: np.stack([o[k][:n] for o in steps], axis=1) for k in steps[0]}
        valid = np.ascontiguousarray(valid.T)
        x = self.inputs(obs).to(self.device)
        lang = self._language(records, self.policy)
        valid_t = torch.from_numpy(valid).to(self.device)
        out = self.policy.evaluate(lang, x, valid_t)
        return out, x, valid_t, obs

    def _on_track(self, obs: dict, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Targets and labelled steps (B, T) of the on-track loss: each decision's viewpoint against its
        episode's gold path (``algos.on_track_labels``)."""
        env = self.env
        vp = np.asarray(obs["viewpoint"])
        gold = env.ep_gold[np.asarray(obs["episode"])]  # (B, T, R), padded with the goal
        targets, labelled = algos.on_track_labels(env.world.dist(vp[..., None], gold).min(axis=-1))
        return (torch.from_numpy(targets).to(self.device),
                torch.from_numpy(labelled).to(self.device) & valid.bool())

    def _language(self, records, policy):
        tokens = torch.from_numpy(self.env.ep_tokens[np.asarray([r.episode for r in records])]).long().to(self.device)
        tokens = tokens[:, : max(1, int((tokens != 0).sum(1).max()))]
        return policy.encode_language(tokens, (tokens != 0).sum(1).clamp(min=1))

    def state(self) -> dict:
        """What a checkpoint needs beyond the weights: optimiser states, the SAC target and temperature."""
        state = {"optimizer": self.optimizer.state_dict(), "alpha_optimizer": self.alpha_optimizer.state_dict(),
                 "log_alpha": self.log_alpha.detach().cpu().clone(),
                 "target": _cpu(self.target.state_dict())}
        if self.average is not None:
            state["average"] = _cpu(self.average.state_dict())
        return state

    def load_state(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.target.load_state_dict(state["target"])
        if self.average is not None:
            if "average" not in state:
                raise ValueError("the checkpoint has no weight average, but the config sets weight_average")
            self.average.load_state_dict(state["average"])

    def _pad(self, episodes, field: str, T: int, dtype) -> torch.Tensor:
        out = np.zeros((len(episodes), T), dtype=dtype)
        for i, e in enumerate(episodes):
            v = getattr(e, field)
            out[i, : len(v)] = v
        return torch.from_numpy(out).to(self.device)

    def update(self, episodes: list[EpisodeRecord], algo: str, demo: np.ndarray | None = None,
               il_weight: float = 0.0, sync_target: bool = False, critic_only: bool = False,
               label_smoothing: float = 0.0) -> dict:
        """One optimiser step on these episodes with the named algorithm; returns the named losses.
        ``demo`` (bool per episode): expert demonstrations, for SAC-discrete's demonstration term.
        ``il_weight`` (reinforce / sac): adds ``il_weight x`` the cross-entropy to the stored oracle labels
        along the episodes' own paths (steps without a label left out), the IL + RL mixture (Phase).
        SAC-discrete only: ``sync_target`` first copies the policy into the target network (a SAC phase after
        imitation starts its TD targets from the policy it fine-tunes); ``critic_only`` steps the twin Q heads
        alone, on the critic and demonstration terms (the shared encoder, the actor and the temperature wait:
        ``Phase.critic_warmup``), so the warm-up leaves the policy's decisions as the earlier phases left them.
        ``label_smoothing`` (bc / dagger): eps of the smoothed cross-entropy (``BCConfig``).
        ``Phase.learner_options`` gives all four."""
        if algo not in ALGOS:
            raise ValueError(f"unknown algorithm {algo!r}; expected one of {', '.join(ALGOS)}")
        if il_weight and algo not in ("reinforce", "sac"):  # checked before any work is done
            raise ValueError(f"il_weight={il_weight!r} mixes imitation into reinforce or sac, not {algo!r}")
        if (sync_target or critic_only) and algo != "sac":
            raise ValueError(f"sync_target / critic_only are SAC-discrete's, not {algo!r}'s")
        if label_smoothing and algo not in ("bc", "dagger"):
            raise ValueError(f"label_smoothing={label_smoothing!r} smooths bc or dagger labels, not {algo!r}'s")
        if sync_target:
            algos.soft_update(self.target, self.policy, 1.0)
        self.policy.train()
        out, x, valid, obs = self._forward(episodes)
        T = valid.shape[1]
        mask = x.cand_mask
        if algo == "bc":
            labels = self._pad(episodes, "oracle_actions", T, np.int64)
            losses = algos.bc_loss(out.logits, mask, labels, valid, algos.BCConfig(label_smoothing))
        elif algo == "dagger":
            labels = self._pad(episodes, "oracle_actions", T, np.int64)
            losses = algos.dagger_loss(out.logits, mask, labels, valid,
                                       algos.DAggerConfig(label_smoothing=label_smoothing))
        elif algo == "sac":
            actions = self._pad(episodes, "actions", T, np.int64)
            rewards = self._pad(episodes, "rewards", T, np.float32)
            with torch.no_grad():
                tout = self.target.evaluate(self._language(episodes, self.target), x, valid)
            demo_t = None if demo is None else torch.as_tensor(np.array(demo, dtype=bool), device=self.device)
            losses = algos.sac_discrete_loss(out.logits, mask, out.q1, out.q2, tout.q1, tout.q2, actions, rewards,
                                             valid, self.log_alpha, self.sac, demo=demo_t)
        else:
            actions = self._pad(episodes, "actions", T, np.int64)
            rewards = self._pad(episodes, "rewards", T, np.float32)
            behaviour = self._pad(episodes, "behaviour_logp", T, np.float32)
            losses = algos.reinforce_loss(out.logits, mask, out.value, actions, rewards, valid, self.reinforce,
                                          behaviour_logp=behaviour)
        loss = losses["loss"]
        if critic_only:
            loss = losses["critic"] + self.sac.demo_coef * losses["demo"]
        stats = {f"train/{algo}_{k}": float(v.detach() if torch.is_tensor(v) else v) for k, v in losses.items()}
        if il_weight:
            labels = self._pad(episodes, "oracle_actions", T, np.int64)
            labelled = valid & (labels != NO_ORACLE)
            il = algos.bc_loss(out.logits, mask, labels.masked_fill(~labelled, 0), labelled, algos.BCConfig())
            loss = loss + il_weight * il["loss"]
            stats["train/il_loss"] = float(il["loss"].detach())
            stats["train/il_accuracy"] = float(il["accuracy"])
        if hasattr(self.policy, "elbo_terms") and getattr(self.policy.config, "elbo_weight", 0):
            # the AVAST ELBO (Eq. 16) as an auxiliary loss on the taken actions
            actions = self._pad(episodes, "actions", T, np.int64)
            terms = self.policy.elbo_terms(out, actions, valid)
            cfg = algos.ELBOConfig(weight=self.policy.config.elbo_weight / self.policy.observation_size,
                                   kl_weight=self.policy.config.kl_weight)
            elbo = algos.elbo_loss(terms["kl"], terms["recon"], valid, cfg)
            loss = loss + elbo
            stats["train/elbo"] = float(elbo)
        track_weight = getattr(self.policy.config, "on_track_weight", 0)
        if track_weight and not critic_only:
            track = algos.on_track_loss(out.aux["on_track"], *self._on_track(obs, valid))
            loss = loss + track_weight * track["loss"]
            stats.update({f"train/on_track_{k}": float(v.detach()) for k, v in track.items()})
        self.optimizer.zero_grad(set_to_none=True)
        self.alpha_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if critic_only:
            for name, p in self.policy.named_parameters():
                if not self.policy.critic_parameter(name):
                    p.grad = None
        stats["train/grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.grad_clip))
        self.optimizer.step()
        if algo == "sac":
            if self.sac.learn_alpha and not critic_only:
                self.alpha_optimizer.step()
            algos.soft_update(self.target, self.policy, self.sac.tau)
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
