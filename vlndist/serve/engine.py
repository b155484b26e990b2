"""The inference engine behind every endpoint: the loaded policy, the navigation graph of every scan in the
data directory and its features (DESIGN principle 1: observations are ids, features are lookups).

- :meth:`Engine.decide` runs a batch of :class:`Decision` rows (each one observation, one instruction, one
  recurrent state) as **one** policy forward: the rows' inputs are padded to common candidate / tree /
  history sizes, instructions come from an LRU cache of encoded rows (encoded in one batched call when
  missing), recurrent states are stacked. This is what ``@serve.batch`` and the in-process batcher feed.
- ``/v1/navigate`` (:meth:`Engine.navigate`) runs a whole episode on a one-slot :class:`BatchEnv` (the same
  env, action spaces and trajectory tree as training), one batched decision per step.
- ``/v1/act`` (:meth:`Engine.act`) keeps the episode in the client's signed state. For a graph the server
  knows, the state holds the start, the instruction and the decisions so far; each call replays them on a
  fresh env (cheap numpy, no model) so any replica reproduces the exact observation, tree and candidates,
  then decides once. For a client that brings its own features (a robot), the state holds the trajectory
  tree with each node's pooled feature, and the inputs are built from the request.

Greedy decisions throughout (argmax of the masked logits): ``/v1/act`` step by step gives the trajectory
``/v1/navigate`` gives for the same episode.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from ..data import DataDir, Episode
from ..data.features import FeatureStore
from ..data.tokenizer import tokenize
from ..env.batch import BatchEnv
from ..env.config import EnvConfig
from ..env.world import World
from ..models import InputBuilder, Language, StepInputs, load_policy
from ..models.inputs import candidate_width
from .errors import ApiError, invalid
from .metrics import Metrics
from .schemas import ActRequest, NavigateRequest

TWO_PI = 2 * math.pi
# StepInputs fields with a padded dim 1 (candidates, tree nodes, history) and their pad values
_PAD = {"cand_feat": 0.0, "cand_angle": 0.0, "cand_mask": False, "stop_mask": False, "cand_node": 0,
        "node_feat": 0.0, "node_angle": 0.0, "node_heading": 0.0, "tree_parent": -1, "tree_depth": 0, "node_mask": False,
        "history": 0, "history_mask": False}
_VIEW = np.arange(36)
_VIEW_HEADING = (_VIEW % 12) * (np.pi / 6)
_VIEW_ELEVATION = (_VIEW // 12 - 1) * (np.pi / 6)


@dataclass
class Decision:
    """One row of a batched forward: ``inputs`` (lead (1,)), or the env observation ``obs`` (lead (1,)) they
    are built from inside the batch (rows with observations of one shape share one InputBuilder call);
    ``tokens`` (vocab.max_length,) ids and the row's recurrent state (``None``: the policy's initial state)."""

    inputs: StepInputs | None
    tokens: np.ndarray
    state: object = None
    obs: dict | None = None


@dataclass
class DecisionResult:
    logits: np.ndarray  # (C,) this row's own candidates (masked entries -inf)
    state: object


def concat_inputs(rows: list[StepInputs]) -> StepInputs:
    """Rows (each lead (1,)) -> one batch, padding candidates, tree nodes and history to the widest row."""
    out = {}
    for f in fields(StepInputs):
        ts = [getattr(r, f.name) for r in rows]
        if f.name not in _PAD or len({t.shape[1] for t in ts}) == 1:
            out[f.name] = torch.cat(ts, 0)
            continue
        width = max(t.shape[1] for t in ts)
        full = torch.full((len(ts), width) + tuple(ts[0].shape[2:]), _PAD[f.name], dtype=ts[0].dtype)
        for i, t in enumerate(ts):
            full[i, : t.shape[1]] = t[0]
        out[f.name] = full
    return StepInputs(**out)


def _cat_state(states: list):
    first = states[0]
    if first is None:
        return None
    if isinstance(first, torch.Tensor):
        return torch.cat(states, 0)
    if isinstance(first, (tuple, list)):
        return type(first)(_cat_state([s[i] for s in states]) for i in range(len(first)))
    if isinstance(first, dict):
        return {k: _cat_state([s[k] for s in states]) for k in first}
    raise TypeError(f"cannot batch recurrent state of type {type(first).__name__}")


def _pad_language(lang: Language, width: int) -> Language:
    """One cached row (lead 1) padded along the word axis to ``width``: zeros, mask False; ``extra``
    tensors of shape (1, words, ...) (at least 3 dims, dim 1 the row's word axis) are padded the same way."""
    n = lang.tokens.shape[1]
    if n == width:
        return lang

    def pad(t: torch.Tensor, value=0, min_dim: int = 3) -> torch.Tensor:
        if t.dim() < min_dim or t.shape[1] != n:
            return t
        return torch.cat([t, torch.full((t.shape[0], width - n, *t.shape[2:]), value, dtype=t.dtype)], 1)
    return Language(pad(lang.tokens), pad(lang.mask, False, 2), lang.summary, {k: pad(v) for k, v in lang.extra.items()})


def _row_state(state, i: int):
    if state is None:
        return None
    if isinstance(state, torch.Tensor):
        return state[i:i + 1].clone()
    if isinstance(state, (tuple, list)):
        return type(state)(_row_state(s, i) for s in state)
    return {k: _row_state(v, i) for k, v in state.items()}


def pack_state(state):
    """A row's recurrent state -> msgpack-able (tensors as float32 bytes with their shape)."""
    if state is None:
        return None
    if isinstance(state, torch.Tensor):
        return {"shape": list(state.shape), "f32": state.detach().to(torch.float32).contiguous().numpy().tobytes()}
    if isinstance(state, (tuple, list)):
        return [pack_state(s) for s in state]
    return {"dict": {k: pack_state(v) for k, v in state.items()}}


def unpack_state(obj, template):
    """Inverse of :func:`pack_state`, checked against the policy's initial state (structure, shapes)."""
    if template is None:
        if obj is not None:
            raise ValueError("recurrent state given for a stateless model")
        return None
    if isinstance(template, torch.Tensor):
        if not isinstance(obj, dict) or list(obj.get("shape", ())) != list(template.shape):
            raise ValueError("recurrent state has the wrong shape")
        arr = np.frombuffer(obj["f32"], dtype=np.float32).reshape(template.shape)
        return torch.from_numpy(arr.copy()).to(template.dtype)
    if isinstance(template, (tuple, list)):
        if not isinstance(obj, list) or len(obj) != len(template):
            raise ValueError("recurrent state has the wrong structure")
        return type(template)(unpack_state(o, t) for o, t in zip(obj, template))
    if not isinstance(obj, dict) or set(obj.get("dict", {})) != set(template):
        raise ValueError("recurrent state has the wrong keys")
    return {k: unpack_state(obj["dict"][k], v) for k, v in template.items()}


def fingerprint(policy_dir: Path) -> str:
    """SHA-256 of the saved weights and description: names the exact model a state was signed for."""
    h = hashlib.sha256()
    for name in ("policy.json", "weights.safetensors"):
        with open(Path(policy_dir) / name, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


def _softmax(x: np.ndarray) -> np.ndarray:
    z = np.exp(x - x.max())
    return z / z.sum()


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _episode_key(payload: dict) -> bytes:
    """Digest of what determines a graph episode's env position: start, space, budget and decisions so far
    (the instruction and recurrent state do not move the agent)."""
    head = f"{payload['scan']}|{payload['start']}|{payload['h']!r}|{payload['sp']}|{payload['ms']}|"
    return hashlib.blake2b((head + ",".join(map(str, payload["a"]))).encode(), digest_size=16).digest()


class Engine:
    def __init__(self, policy, vocab, meta: dict, data_dir, fingerprint: str, info: dict | None = None,
                 language_cache: int = 4096, live_episodes: int = 512):
        """``live_episodes``: how many /v1/act episodes keep their env between calls (LRU); a state whose env
        is not kept (another replica's, or evicted) is replayed from its decisions, with the same result."""
        self.policy = policy.eval()
        self._live: OrderedDict = OrderedDict()
        self.live_episodes = live_episodes
        self.vocab, self.meta, self.fingerprint = vocab, meta, fingerprint
        self.info = dict(info or {})
        self.data = DataDir(data_dir)
        self.world = World.from_data(self.data, self.data.scan_names())
        self.features = FeatureStore.open(self.data.root, "objects", **(meta.get("feature_options") or {}))
        if self.features.dim != policy.feature_dim:
            raise ValueError(f"features of {self.data.root} have dim {self.features.dim}, the policy expects "
                             f"{policy.feature_dim} (feature_options {meta.get('feature_options')})")
        self.inputs = InputBuilder(self.world, self.features)
        self.base_env = EnvConfig.from_kwargs(**(meta.get("env") or {}))
        self.metrics = Metrics()
        self._lock = threading.Lock()
        self._lang: OrderedDict[bytes, Language] = OrderedDict()
        self._lang_cap = int(language_cache)

    @classmethod
    def load(cls, policy_dir, data_dir, info: dict | None = None) -> "Engine":
        """From a directory written by ``Policy.save`` (safetensors + JSON: no pickled code runs)."""
        policy, vocab, meta = load_policy(policy_dir)
        return cls(policy, vocab, meta, data_dir, fingerprint(policy_dir), info)

    # --- description ----------------------------------------------------------------------------------
    def model_info(self, full: bool = False) -> dict:
        out = {"name": self.meta.get("model"), "version": self.info.get("version") or f"update-{self.meta.get('update')}",
               "fingerprint": self.fingerprint}
        if full:
            out.update({"config": self.meta.get("config"), "feature_dim": self.policy.feature_dim,
                        "feature_options": self.meta.get("feature_options"), "env": self.meta.get("env"),
                        "vocab_size": len(self.vocab), "max_instruction_tokens": self.vocab.max_length - 2,
                        "mlflow_run": self.info.get("run_id"), "source": self.info.get("source"),
                        "data": str(self.data.root), "scans": len(self.world.scans),
                        "default_action_space": self.base_env.action_space, "default_max_steps": self.base_env.max_steps})
        return out

    # --- the batched forward --------------------------------------------------------------------------
    def _language(self, token_rows: list[np.ndarray]) -> Language:
        keys = [t.tobytes() for t in token_rows]
        missing = list(dict.fromkeys(k for k in keys if k not in self._lang))
        if missing:
            rows = {k: t for k, t in zip(keys, token_rows)}
            tokens = torch.from_numpy(np.stack([rows[k] for k in missing]).astype(np.int64))
            enc = self.policy.encode_language(tokens, (tokens != 0).sum(1).clamp(min=1))
            for j, k in enumerate(missing):
                r = enc.select(slice(j, j + 1))
                self._lang[k] = Language(r.tokens.clone(), r.mask.clone(), r.summary.clone(),
                                         {n: v.clone() for n, v in r.extra.items()})
        for k in keys:
            self._lang.move_to_end(k)
        langs = [self._lang[k] for k in keys]
        while len(self._lang) > self._lang_cap:
            self._lang.popitem(last=False)
        width = max(x.tokens.shape[1] for x in langs)
        if any(x.tokens.shape[1] != width for x in langs):
            # rows encoded in different batches can have different (batch-trimmed) lengths: pad them to the
            # widest with masked-out positions (a mismatch here was a 500 under concurrent /v1/act load)
            langs = [_pad_language(x, width) for x in langs]
        return Language(torch.cat([x.tokens for x in langs]), torch.cat([x.mask for x in langs]),
                        torch.cat([x.summary for x in langs]),
                        {n: torch.cat([x.extra[n] for x in langs]) for n in langs[0].extra})

    def decide(self, items: list[Decision]) -> list[DecisionResult]:
        """One policy forward for every row (thread-safe; rows may mix scans, spaces and clients)."""
        with self._lock, torch.inference_mode():
            lang = self._language([it.tokens for it in items])
            states = [it.state if it.state is not None else self.policy.initial_state(lang.select(slice(i, i + 1)))
                      for i, it in enumerate(items)]
            out = self.policy.act(lang, _cat_state(states), self._batch_inputs(items), only_logits=True)
            logits = out.logits.float().numpy()
            width = [it.inputs.cand_mask.shape[1] if it.inputs is not None else candidate_width(it.obs["action_mask"])
                     for it in items]
            res = [DecisionResult(logits[i, : width[i]].copy(), _row_state(out.state, i)) for i in range(len(items))]
        self.metrics.batch_size(len(items))
        return res

    def _batch_inputs(self, items: list[Decision]) -> StepInputs:
        """The batch's StepInputs in item order: rows given as observations are built together, one
        InputBuilder call per observation shape (per action space and max_steps)."""
        groups: dict = {}
        for i, it in enumerate(items):
            key = None if it.obs is None else tuple((k, np.shape(v)) for k, v in it.obs.items())
            groups.setdefault(key, []).append(i)
        if len(groups) == 1 and None not in groups:
            return self.inputs({k: np.concatenate([it.obs[k] for it in items]) for k in items[0].obs})
        rows: list = [None] * len(items)
        for key, idx in groups.items():
            if key is None:
                for i in idx:
                    rows[i] = items[i].inputs
                continue
            x = self.inputs({k: np.concatenate([items[i].obs[k] for i in idx]) for k in items[idx[0]].obs})
            for j, i in enumerate(idx):
                rows[i] = x.select(slice(j, j + 1))
        return concat_inputs(rows)

    # --- request pieces -------------------------------------------------------------------------------
    def tokens(self, text: str | None, field: str = "instruction") -> np.ndarray:
        """Fixed-width token ids of an instruction; 422 when it is missing, empty or too long."""
        if text is None:
            raise invalid(field, "required on the first call")
        words = tokenize(text)
        if not text.strip() or not words:
            raise invalid(field, "must contain at least one word")
        cap = self.vocab.max_length - 2
        if len(words) > cap:
            raise invalid(field, f"{len(words)} tokens, the model reads at most {cap}", "instruction_too_long")
        return self.vocab.encode(text)[0]

    def env_config(self, space: str | None, max_steps: int | None) -> EnvConfig:
        base = self.base_env
        space = space or base.action_space
        kw = dict(action_space=space, max_steps=max_steps or base.max_steps, shuffle=False, forced_errors=0,
                  full_metrics=False, reward="distance")
        if space != base.action_space:
            kw["max_candidates"] = None  # the other space's default padding
        return base.replace(**kw)

    def start(self, scan: str, viewpoint: str, heading: float, config: EnvConfig) -> BatchEnv:
        """A one-slot env at (scan, viewpoint, heading); 422 naming ``scan`` / ``viewpoint`` if unknown."""
        if scan not in self.world.scan_index:
            raise invalid("scan", f"unknown scan {scan[:80]!r} ({len(self.world.scans)} scans are served)", "unknown_scan")
        s = self.world.scans[self.world.scan_index[scan]]
        if viewpoint not in s.index:
            raise invalid("viewpoint", f"unknown viewpoint {viewpoint[:80]!r} in scan {scan}", "unknown_viewpoint")
        if not s.included[s.index[viewpoint]]:
            raise invalid("viewpoint", f"viewpoint {viewpoint!r} of scan {scan} is not navigable (not included)",
                          "unknown_viewpoint")
        ep = Episode("request", 0, scan, (viewpoint,), float(heading) % TWO_PI, "", 0.0)
        env = BatchEnv(self.data, [ep], 1, config, world=self.world, autoreset=False)
        env.reset()
        return env

    def candidates(self, obs: dict, logits: np.ndarray, tree: bool) -> tuple[int, list[dict]]:
        """The greedy action and every valid candidate (viewpoint, via, score, probability)."""
        ids = self.world.ids
        mask, cand, src = obs["action_mask"][0], obs["candidates"][0], obs["candidate_from_node"][0]
        stop, tvp = int(obs["stop_index"][0]), obs["tree_viewpoint"][0]
        valid = np.flatnonzero(mask[: len(logits)])
        scores = np.where(np.isfinite(logits[valid]), logits[valid], -1e30)
        probs = _softmax(scores.astype(np.float64))
        out = []
        for i, p, s in zip(valid.tolist(), probs.tolist(), logits[valid].tolist()):
            c = {"index": i, "stop": i == stop, "viewpoint": None if i == stop else str(ids[cand[i]]),
                 "via": str(ids[tvp[src[i]]]) if tree and i != stop else None, "score": _finite(s), "probability": p}
            out.append(c)
        action = int(valid[int(np.argmax(scores))]) if len(valid) else stop
        return action, out

    def walk(self, obs: dict, action: int) -> list[str]:
        """Viewpoints walked by ``action``: up the tree from the pointer to the via node y, then to x."""
        if action == int(obs["stop_index"][0]):
            return []
        parent, tvp = obs["tree_parent"][0], obs["tree_viewpoint"][0]
        node, y, path = int(obs["pointer"][0]), int(obs["candidate_from_node"][0][action]), []
        while node != y and node >= 0:
            node = int(parent[node])
            path.append(str(self.world.ids[tvp[node]]))
        return path + [str(self.world.ids[obs["candidates"][0][action]])]

    # --- /v1/navigate ---------------------------------------------------------------------------------
    async def navigate(self, req: NavigateRequest, decide) -> dict:
        config = self.env_config(req.action_space, req.max_steps)
        tokens = self.tokens(req.instruction)
        env = self.start(req.scan, req.viewpoint, req.heading, config)
        tree, obs, state, decisions = config.action_space == "tree", env.obs, None, []
        while True:
            res = await decide(Decision(None, tokens, state, obs=obs))
            state = res.state
            action, cands = self.candidates(obs, res.logits, tree)
            chosen = next(c for c in cands if c["index"] == action)
            decisions.append({"step": len(decisions), "viewpoint": str(self.world.ids[obs["viewpoint"][0]]),
                              "action": action, "stop": chosen["stop"], "candidate": chosen,
                              "walk": self.walk(obs, action), "candidates": cands})
            obs, _, done, finished = env.step(np.array([action], dtype=np.int64))
            if done[0]:
                break
        rec = finished.records()[0]
        n = int(env.t_size[0])
        nodes = [{"node": k, "viewpoint": str(self.world.ids[env.t_vp[0, k]]), "parent": int(env.t_parent[0, k]),
                  "depth": int(env.t_depth[0, k])} for k in range(n)]
        return {"trajectory": rec["trajectory"], "stop_viewpoint": rec["trajectory"][-1], "decisions": decisions,
                "tree": nodes, "steps": len(decisions), "action_space": config.action_space,
                "model": self.model_info()}

    # --- /v1/act --------------------------------------------------------------------------------------
    async def act(self, req: ActRequest, payload: dict | None, decide) -> tuple[dict, dict | None]:
        """One decision; returns (answer, new state payload or None when the episode is over)."""
        if payload is None:
            if req.observation is not None:
                return await self._act_robot_first(req, decide)
            for name in ("scan", "viewpoint"):
                if getattr(req, name) is None:
                    raise invalid(name, "required on the first call (or send an observation with features)")
            tokens = self.tokens(req.instruction)
            config = self.env_config(req.action_space, req.max_steps)
            payload = {"k": "graph", "scan": req.scan, "start": req.viewpoint, "h": float(req.heading or 0.0) % TWO_PI,
                       "tok": tokens[tokens != 0].tolist(), "sp": config.action_space, "ms": config.max_steps,
                       "a": [], "rs": None}
        else:
            for name in ("instruction", "scan", "action_space", "max_steps"):
                if getattr(req, name) is not None:
                    raise invalid(name, "only on the first call: the state already holds it")
            if payload.get("k") == "robot":
                return await self._act_robot_next(req, payload, decide)
            if payload.get("k") != "graph":
                raise ApiError(422, "bad_state", "state: unknown kind", "state")
            if req.observation is not None:
                raise invalid("observation", "this episode runs on a graph the server knows (send viewpoint only)")
        try:
            config = self.env_config(payload["sp"], int(payload["ms"]))
            tokens = self._fixed(payload["tok"])
            key = _episode_key(payload)
            env = self._live.pop(key, None)  # this replica answered the previous call: continue its env
            if env is None:  # another replica did, or it was evicted: replay the decisions (deterministic)
                env = self.start(payload["scan"], payload["start"], payload["h"], config)
                for a in payload["a"]:
                    _, _, done, _ = env.step(np.array([int(a)], dtype=np.int64))
                    if done[0]:
                        raise ValueError("the episode of this state is over")
            state = self._unpack_state(payload.get("rs"), tokens)
        except ApiError:
            raise
        except (KeyError, TypeError, ValueError) as e:
            raise ApiError(422, "bad_state", f"state: cannot be replayed ({e})", "state") from None
        obs = env.obs
        here = str(self.world.ids[obs["viewpoint"][0]])
        if req.viewpoint is not None and req.viewpoint != here and payload["a"]:
            raise ApiError(409, "position_mismatch", f"viewpoint: the state puts the agent at {here!r}, "
                           f"not {req.viewpoint[:80]!r}", "viewpoint")
        res = await decide(Decision(None, tokens, state, obs=obs))
        action, cands = self.candidates(obs, res.logits, config.action_space == "tree")
        chosen = next(c for c in cands if c["index"] == action)
        step = len(payload["a"])
        done = chosen["stop"] or step + 1 >= config.max_steps
        answer = {"action": action, "stop": chosen["stop"], "candidate": chosen, "walk": self.walk(obs, action),
                  "viewpoint": here, "candidates": cands, "probabilities": [c["probability"] for c in cands],
                  "step": step, "done": done, "model": self.model_info()}
        new = None if done else {**payload, "a": payload["a"] + [action], "rs": pack_state(res.state)}
        if new is not None:  # step now, so the next call of this episode finds the env where it will be
            env.step(np.array([action], dtype=np.int64))
            self._live[_episode_key(new)] = env
            while len(self._live) > self.live_episodes:
                self._live.popitem(last=False)
        return answer, new

    def _fixed(self, ids) -> np.ndarray:
        if not isinstance(ids, list) or not all(isinstance(i, int) and 0 <= i < len(self.vocab) for i in ids):
            raise ValueError("bad instruction tokens")
        out = np.zeros(self.vocab.max_length, dtype=np.int32)
        out[: len(ids)] = ids[: self.vocab.max_length]
        return out

    def _unpack_state(self, packed, tokens: np.ndarray):
        if packed is None:
            return None
        with self._lock, torch.inference_mode():
            template = self.policy.initial_state(self._language([tokens]))
        return unpack_state(packed, template)

    # --- /v1/act with client features (a robot) --------------------------------------------------------
    def _array(self, value, shape: tuple, field: str) -> np.ndarray:
        try:
            arr = np.asarray(value, dtype=np.float32)
        except (ValueError, TypeError):
            raise invalid(field, f"expected an array of shape {shape}", "bad_features") from None
        if arr.shape != shape:
            raise invalid(field, f"expected shape {shape}, got {arr.shape} (feature_dim is {self.policy.feature_dim})",
                          "bad_features")
        if not np.isfinite(arr).all():
            raise invalid(field, "contains NaN or infinite values", "bad_features")
        return arr

    def _robot_observation(self, req: ActRequest) -> tuple[np.ndarray, list, np.ndarray]:
        o, D = req.observation, self.policy.feature_dim
        if o is None:
            raise invalid("observation", "required: this episode runs on client features")
        pano = np.zeros((36, D), np.float32) if o.pano is None else self._array(o.pano, (36, D), "observation.pano")
        feats = np.stack([self._array(c.feature, (D,), f"observation.candidates[{i}].feature")
                          for i, c in enumerate(o.candidates)]) if o.candidates else np.zeros((0, D), np.float32)
        return pano, list(o.candidates), feats

    async def _act_robot_first(self, req: ActRequest, decide):
        if req.scan is not None:
            raise invalid("scan", "not with an observation (client features run on the client's own graph)")
        tokens = self.tokens(req.instruction)
        pano, cands, feats = self._robot_observation(req)
        ms = req.max_steps or self.base_env.max_steps
        payload = {"k": "robot", "tok": tokens[tokens != 0].tolist(), "ms": ms, "a": 0, "ptr": 0, "hist": [0],
                   "nodes": [[req.viewpoint or "start", -1, 0, 0.0, 0.0]],
                   "nf": pano.mean(0).astype(np.float16).tobytes(), "pend": None, "rs": None}
        return await self._robot_decide(req, payload, tokens, pano, cands, feats, None, decide)

    async def _act_robot_next(self, req: ActRequest, payload: dict, decide):
        pano, cands, feats = self._robot_observation(req)
        try:
            tokens = self._fixed(payload["tok"])
            state = self._unpack_state(payload.get("rs"), tokens)
            nodes, ptr, (target, h, e) = [list(n) for n in payload["nodes"]], int(payload["ptr"]), payload["pend"]
            nf = np.frombuffer(payload["nf"], dtype=np.float16).reshape(len(nodes), -1).astype(np.float32)
        except (KeyError, TypeError, ValueError) as err:
            raise ApiError(422, "bad_state", f"state: unreadable ({err})", "state") from None
        # the tree rules of the env: a move to the pointer's parent or a child moves the pointer, else grows
        parent = nodes[ptr][1]
        kids = [k for k, n in enumerate(nodes) if n[1] == ptr and n[0] == target]
        if parent >= 0 and nodes[parent][0] == target:
            ptr = parent
        elif kids:
            ptr = kids[0]
        else:
            nodes.append([target, ptr, nodes[ptr][2] + 1, float(h), float(e)])
            nf = np.concatenate([nf, pano.mean(0, keepdims=True)])
            ptr = len(nodes) - 1
        payload = {**payload, "nodes": nodes, "ptr": ptr, "hist": payload["hist"] + [ptr],
                   "nf": nf.astype(np.float16).tobytes()}
        return await self._robot_decide(req, payload, tokens, pano, cands, feats, state, decide)

    async def _robot_decide(self, req, payload, tokens, pano, cands, feats, state, decide):
        D, K = self.policy.feature_dim, len(cands)
        heading = float(req.heading or 0.0) % TWO_PI
        nodes, ptr = payload["nodes"], payload["ptr"]
        stop = 0 if self.base_env.candidate_order == "avast" else K
        order = [i for i in range(K + 1) if i != stop]  # action slot -> client candidate (STOP excluded)
        C, N = K + 1, len(nodes)
        cand_feat = np.zeros((C, D), np.float32)
        cand_angle = np.zeros((C, 4), np.float32)
        for j, slot in enumerate(order):
            c = cands[j]
            cand_feat[slot] = feats[j]
            cand_angle[slot] = [math.sin(c.heading), math.cos(c.heading), math.sin(c.elevation), math.cos(c.elevation)]
        nf = np.frombuffer(payload["nf"], dtype=np.float16).reshape(N, D).astype(np.float32)
        node_angle = np.array([[math.sin(n[3]), math.cos(n[3]), math.sin(n[4]), math.cos(n[4])] if n[1] >= 0
                               else [0.0] * 4 for n in nodes], np.float32)
        rel = _VIEW_HEADING - heading
        view_angle = np.stack([np.sin(rel), np.cos(rel), np.sin(_VIEW_ELEVATION), np.cos(_VIEW_ELEVATION)], -1)
        t = lambda a, dt=torch.float32: torch.as_tensor(np.asarray(a)).to(dt)[None]  # noqa: E731
        stop_mask = np.arange(C) == stop
        x = StepInputs(pano=t(pano), view_angle=t(view_angle), cand_feat=t(cand_feat), cand_angle=t(cand_angle),
                       cand_mask=t(np.ones(C, bool), torch.bool), stop_mask=t(stop_mask, torch.bool),
                       cand_node=t(np.full(C, ptr), torch.int64), node_feat=t(nf), node_angle=t(node_angle),
                       # the robot reports candidates from where it stands, facing its own heading: that is the
                       # frame of every node (``angle_frame="node"`` reads the agent frame here)
                       node_heading=t(np.tile([0.0, 1.0], (N, 1))),
                       tree_parent=t([n[1] for n in nodes], torch.int64), tree_depth=t([n[2] for n in nodes], torch.int64),
                       node_mask=t(np.ones(N, bool), torch.bool), pointer=t(ptr, torch.int64),
                       pose=t([math.sin(heading), math.cos(heading), 0.0, 1.0]),
                       key=t([0, payload["a"]], torch.int64), history=t(payload["hist"], torch.int64),
                       history_mask=t(np.ones(len(payload["hist"]), bool), torch.bool))
        res = await decide(Decision(x, tokens, state))
        scores = np.where(np.isfinite(res.logits), res.logits, -1e30).astype(np.float64)
        probs = _softmax(scores)
        action = int(np.argmax(scores))
        out = []
        for i in range(C):
            j = order.index(i) if i != stop else None
            out.append({"index": i, "stop": i == stop, "viewpoint": None if j is None else cands[j].id, "via": None,
                        "score": _finite(float(res.logits[i])), "probability": float(probs[i])})
        chosen = out[action]
        step = int(payload["a"])
        done = chosen["stop"] or step + 1 >= int(payload["ms"])
        answer = {"action": action, "stop": chosen["stop"], "candidate": chosen,
                  "walk": [] if chosen["stop"] else [chosen["viewpoint"]], "viewpoint": nodes[ptr][0],
                  "candidates": out, "probabilities": [c["probability"] for c in out], "step": step, "done": done,
                  "model": self.model_info()}
        new = None
        if not done:
            c = cands[order.index(action)]
            new = {**payload, "a": step + 1, "rs": pack_state(res.state),
                   "pend": [c.id, (heading + c.heading) % TWO_PI, c.elevation]}
        return answer, new
