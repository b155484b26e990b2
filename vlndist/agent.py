"""A trained policy acting from Python, one decision at a time, on the Gymnasium env ``vlndist/GraphNav-v0``.

::

    from vlndist.agent import Agent

    agent = Agent.load("runs/quickstart")                 # a run directory (or a saved policy directory)
    env = agent.make_env(split="val_unseen", render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    done = False
    while not done:
        action = agent.act(env)                            # greedy; agent.act(env, sample=True) samples
        obs, reward, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    picture = env.render()                                 # the episode as an (H, W, 3) image

:meth:`Agent.make_env` opens the env with what the policy was trained with (its action space, candidate
padding and step budget, and its vocabulary, so instructions are tokenised as in training). The decision is
the batched forward the server runs (:class:`vlndist.serve.batch_forward.BatchForward`) on the env's own
observation, so a greedy episode here walks the path ``vlndist eval`` and ``/v1/navigate`` walk.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from . import ENV_ID
from .data.features import open_features
from .models import InputBuilder, load_policy
from .serve.batch_forward import BatchForward, Decision, softmax
from .serve.loading import config_data, policy_dir_of


class Agent:
    """A saved policy with its vocabulary and the options of the env it was trained on."""

    def __init__(self, policy, vocab, meta: dict, data_dir: Path | None = None):
        self.policy, self.vocab, self.meta = policy.eval(), vocab, meta
        self.data_dir = Path(data_dir) if data_dir is not None else None
        self.env_options = dict(meta.get("env") or {})
        self._forward: BatchForward | None = None
        self._world = None
        self._state = None
        self._rng = np.random.default_rng(0)

    @classmethod
    def load(cls, path, data: str | Path | None = None) -> "Agent":
        """From a run directory (``vlndist train --out RUN``), one of its phase directories, or a directory
        written by ``Policy.save``; ``data``: the data directory (default: the one the run's config names)."""
        root = Path(path).expanduser().resolve()
        if not root.is_dir():
            raise FileNotFoundError(f"{path}: no such run or policy directory")
        policy_dir = policy_dir_of(root, str(path))
        policy, vocab, meta = load_policy(policy_dir)
        data_dir = Path(data).expanduser() if data else config_data(policy_dir.parent if policy_dir != root else root)
        return cls(policy, vocab, meta, data_dir)

    def make_env(self, split: str = "val_seen", data: str | Path | None = None, **options) -> gym.Env:
        """``gymnasium.make(ENV_ID, ...)`` with the policy's env options and vocabulary; ``options`` are
        GraphNav's own (``render_mode``, ``shuffle``, ``seed``, ``features``, ...) and override the policy's."""
        data_dir = Path(data).expanduser() if data else self.data_dir
        if data_dir is None:
            raise ValueError("no data directory: the run's config names none; pass data=DIR")
        kw = {**self.env_options, **options}
        return gym.make(ENV_ID, data_dir=str(data_dir), split=split, vocab=self.vocab, disable_env_checker=True, **kw)

    def reset(self) -> None:
        """Forget the recurrent state (:meth:`act` also does so at an episode's first decision)."""
        self._state = None

    def seed(self, seed: int) -> None:
        """The random generator of ``act(..., sample=True)``."""
        self._rng = np.random.default_rng(seed)

    def probabilities(self, env: gym.Env) -> np.ndarray:
        """The policy's distribution over the env's actions now (0 for masked ones), and advance the
        recurrent state by this decision; :meth:`act` is this plus the choice."""
        base = env.unwrapped
        obs = base.batch_observation
        if int(obs["steps"][0]) == 0:  # a new episode
            self._state = None
        forward = self._forward_for(base)
        res = forward([Decision(None, obs["instruction"][0], self._state, obs=obs)])[0]
        self._state = res.state
        logits = np.asarray(res.logits, dtype=np.float64)
        probs = np.zeros(base.action_space.n)
        valid = np.isfinite(logits)
        probs[: len(logits)][valid] = softmax(logits[valid])
        return probs

    def act(self, env: gym.Env, sample: bool = False) -> int:
        """The next action on ``env`` (a GraphNav env, made by :meth:`make_env` or with the same options):
        the most probable one, or one drawn from the policy's distribution when ``sample``."""
        probs = self.probabilities(env)
        if sample:
            return int(self._rng.choice(len(probs), p=probs / probs.sum()))
        return int(np.argmax(probs))

    def _forward_for(self, base) -> BatchForward:
        world = base.env.world
        if self._forward is None or self._world is not world:
            features = open_features(base.data.root, self.meta.get("feature_options"))
            if features.dim != self.policy.feature_dim:
                raise ValueError(f"features of {base.data.root} have dim {features.dim}, the policy expects "
                                 f"{self.policy.feature_dim} (feature_options {self.meta.get('feature_options')})")
            self._forward, self._world = BatchForward(self.policy, InputBuilder(world, features)), world
        return self._forward
