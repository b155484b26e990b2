"""The inference engine behind every endpoint: the loaded policy, the navigation graph of every scan in the
data directory and its features (DESIGN principle 1: observations are ids, features are lookups).

:class:`Engine` composes the parts and adds the model's description to every answer:

- :mod:`.batch_forward`: :meth:`Engine.decide`, a batch of :class:`Decision` rows as one policy forward
  (what ``@serve.batch`` and the in-process batcher feed);
- :mod:`.graph_episodes`: ``/v1/navigate`` and ``/v1/act`` on a graph the server knows (the signed state
  is replayed on a fresh env, so any replica can continue any episode);
- :mod:`.robot`: ``/v1/act`` for a client that brings its own features;
- :mod:`.validation`: the checks of instructions, state tokens and client feature arrays.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from ..data import DataDir
from ..data.features import open_features
from ..env.batch import BatchEnv
from ..env.config import EnvConfig
from ..env.world import World
from ..models import InputBuilder, load_policy
from .batch_forward import BatchForward, Decision, DecisionResult
from .errors import ApiError
from .graph_episodes import GraphEpisodes
from .metrics import Metrics
from .robot import RobotEpisodes
from .schemas import ActRequest, NavigateRequest, check_act_shape
from .state_payload import check_state
from .validation import instruction_tokens


def fingerprint(policy_dir: Path) -> str:
    """SHA-256 of the saved weights and description: names the exact model a state was signed for."""
    h = hashlib.sha256()
    for name in ("policy.json", "weights.safetensors"):
        with open(Path(policy_dir) / name, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


def public_source(source: str | None) -> str | None:
    """What ``/v1/model`` shows of where the model came from: a registry or run URI (``models:/...``,
    ``runs:/...``) as given; of a path or any other URI only its last component (no server paths)."""
    if not source or source.startswith(("models:/", "runs:/")):
        return source
    return source.rstrip("/").rsplit("/", 1)[-1] or None


def _without_paths(options):
    """Feature options with a file path (``path``) reduced to the file's name."""
    if isinstance(options, dict) and isinstance(options.get("path"), str):
        return {**options, "path": Path(options["path"]).name}
    return options


class Engine:
    def __init__(self, policy, vocab, meta: dict, data_dir, fingerprint: str, info: dict | None = None,
                 language_cache: int = 4096, live_episodes: int = 512):
        """``language_cache``: encoded instructions kept (LRU); ``live_episodes``: /v1/act episodes whose env
        is kept between calls (LRU; a state whose env is not kept is replayed, with the same result)."""
        self.policy = policy.eval()
        self.vocab, self.meta, self.fingerprint = vocab, meta, fingerprint
        self.info = dict(info or {})
        self.data = DataDir(data_dir)
        self.world = World.from_data(self.data, self.data.scan_names())
        self.features = open_features(self.data.root, meta.get("feature_options"))
        if self.features.dim != policy.feature_dim:
            raise ValueError(f"features of {self.data.root} have dim {self.features.dim}, the policy expects "
                             f"{policy.feature_dim} (feature_options {meta.get('feature_options')})")
        self.inputs = InputBuilder(self.world, self.features)
        self.base_env = EnvConfig.from_kwargs(**(meta.get("env") or {}))
        self.metrics = Metrics()
        self.forward = BatchForward(self.policy, self.inputs, language_cache)
        self.graph = GraphEpisodes(self.data, self.world, self.base_env, self.forward, vocab, live_episodes)
        self.robot = RobotEpisodes(self.forward, vocab, self.base_env)

    @classmethod
    def load(cls, policy_dir, data_dir, info: dict | None = None) -> "Engine":
        """From a directory written by ``Policy.save`` (safetensors + JSON: no pickled code runs)."""
        policy, vocab, meta = load_policy(policy_dir)
        return cls(policy, vocab, meta, data_dir, fingerprint(policy_dir), info)

    def model_info(self, full: bool = False) -> dict:
        out = {"name": self.meta.get("model"), "version": self.info.get("version") or f"update-{self.meta.get('update')}",
               "fingerprint": self.fingerprint}
        if full:
            out.update({"config": self.meta.get("config"), "feature_dim": self.policy.feature_dim,
                        "feature_options": _without_paths(self.meta.get("feature_options")), "env": self.meta.get("env"),
                        "vocab_size": len(self.vocab), "max_instruction_tokens": self.vocab.max_length - 2,
                        "mlflow_run": self.info.get("run_id"), "source": public_source(self.info.get("source")),
                        "data": self.data.root.name, "scans": len(self.world.scans),
                        "default_action_space": self.base_env.action_space, "default_max_steps": self.base_env.max_steps})
        return out

    def decide(self, items: list[Decision]) -> list[DecisionResult]:
        """One policy forward for every row (thread-safe; rows may mix scans, spaces and clients)."""
        res = self.forward(items)
        self.metrics.batch_size(len(items))
        return res

    def tokens(self, text: str | None, field: str = "instruction") -> np.ndarray:
        """Fixed-width token ids of an instruction; 422 when it is missing, empty or too long."""
        return instruction_tokens(self.vocab, text, field)

    def env_config(self, space: str | None, max_steps: int | None) -> EnvConfig:
        return self.graph.env_config(space, max_steps)

    def start(self, scan: str, viewpoint: str, heading: float, config: EnvConfig) -> BatchEnv:
        """A one-slot env at (scan, viewpoint, heading); 422 naming ``scan`` / ``viewpoint`` if unknown."""
        return self.graph.start(scan, viewpoint, heading, config)

    def candidates(self, obs: dict, logits: np.ndarray, tree: bool) -> tuple[int, list[dict]]:
        return self.graph.candidates(obs, logits, tree)

    def walk(self, obs: dict, action: int) -> list[str]:
        return self.graph.walk(obs, action)

    @property
    def _live(self):
        """The kept /v1/act envs (the tests clear it to force a replay)."""
        return self.graph.live

    async def navigate(self, req: NavigateRequest, decide) -> dict:
        """A whole episode, greedy; ``decide`` is an ``async (Decision) -> DecisionResult``."""
        answer = await self.graph.navigate(req, decide)
        answer["model"] = self.model_info()
        return answer

    async def act(self, req: ActRequest, payload: dict | None, decide) -> tuple[dict, dict | None]:
        """One decision; returns (answer, new state payload or None when the episode is over)."""
        check_act_shape(req, later=payload is not None)
        if payload is None:
            episodes = self.robot if req.observation is not None else self.graph
            answer, new = await episodes.act_first(req, decide)
        else:
            payload = check_state(payload, self.vocab, self.policy.feature_dim, self.forward.unpack_state)
            if payload.get("k") == "robot":
                answer, new = await self.robot.act_next(req, payload, decide)
            elif payload.get("k") == "graph":
                answer, new = await self.graph.act_next(req, payload, decide)
            else:
                raise ApiError(422, "bad_state", "state: unknown kind", "state")
        answer["model"] = self.model_info()
        return answer, new
