"""Episodes on a graph the server knows, on a one-slot :class:`BatchEnv` (the same env, action spaces and
trajectory tree as training), one batched decision per step, greedy (argmax of the masked logits).

- ``/v1/navigate`` (:meth:`GraphEpisodes.navigate`) runs a whole episode.
- ``/v1/act`` keeps the episode in the client's signed state: the start, the instruction and the decisions
  so far. Each call replays them on a fresh env (cheap numpy, no model) so any replica reproduces the exact
  observation, tree and candidates, then decides once; the env of a live episode is kept between calls
  (LRU) so the replica that answered the previous call skips the replay. Step by step this gives the
  trajectory ``/v1/navigate`` gives for the same episode.

Answers leave out ``model`` (the engine adds it).
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict

import numpy as np

from ..data import DataDir, Episode
from ..env.batch import BatchEnv
from ..env.config import EnvConfig
from ..env.world import World
from .batch_forward import BatchForward, Decision, pack_state, scores_and_probabilities
from .errors import ApiError, invalid
from .schemas import ActRequest, NavigateRequest
from .validation import instruction_tokens, state_tokens


def _episode_key(payload: dict) -> bytes:
    """Digest of what determines a graph episode's env position: start, space, budget and decisions so far
    (the instruction and recurrent state do not move the agent)."""
    head = f"{payload['scan']}|{payload['start']}|{payload['h']!r}|{payload['sp']}|{payload['ms']}|"
    return hashlib.blake2b((head + ",".join(map(str, payload["a"]))).encode(), digest_size=16).digest()


class GraphEpisodes:
    def __init__(self, data: DataDir, world: World, base_env: EnvConfig, forward: BatchForward, vocab,
                 live_episodes: int = 512):
        """``live_episodes``: how many /v1/act episodes keep their env between calls (LRU); a state whose env
        is not kept (another replica's, or evicted) is replayed from its decisions, with the same result."""
        self.data, self.world, self.base_env, self.forward, self.vocab = data, world, base_env, forward, vocab
        self.live: OrderedDict[bytes, BatchEnv] = OrderedDict()
        self.live_episodes = live_episodes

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
        ep = Episode("request", 0, scan, (viewpoint,), float(heading) % math.tau, "", 0.0)
        env = BatchEnv(self.data, [ep], 1, config, world=self.world, autoreset=False)
        env.reset()
        return env

    def candidates(self, obs: dict, logits: np.ndarray, tree: bool) -> tuple[int, list[dict]]:
        """The greedy action and every valid candidate (viewpoint, via, score, probability)."""
        ids = self.world.ids
        mask, cand, src = obs["action_mask"][0], obs["candidates"][0], obs["candidate_from_node"][0]
        stop, tvp = int(obs["stop_index"][0]), obs["tree_viewpoint"][0]
        valid = np.flatnonzero(mask[: len(logits)])
        if not len(valid):
            return stop, []
        scores, probs = scores_and_probabilities(logits[valid])
        out = []
        for i, p, s in zip(valid.tolist(), probs, scores):
            c = {"index": i, "stop": i == stop, "viewpoint": None if i == stop else str(ids[cand[i]]),
                 "via": str(ids[tvp[src[i]]]) if tree and i != stop else None, "score": s, "probability": p}
            out.append(c)
        return int(valid[int(np.argmax(logits[valid]))]), out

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
        tokens = instruction_tokens(self.vocab, req.instruction)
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
            decisions[-1]["node"] = int(env.ptr[0])  # the tree node the agent stands on after the move
            if done[0]:
                break
        rec = finished.records()[0]
        n = int(env.t_size[0])
        nodes = [{"node": k, "viewpoint": str(self.world.ids[env.t_vp[0, k]]), "parent": int(env.t_parent[0, k]),
                  "depth": int(env.t_depth[0, k])} for k in range(n)]
        return {"trajectory": rec["trajectory"], "stop_viewpoint": rec["trajectory"][-1], "decisions": decisions,
                "tree": nodes, "steps": len(decisions), "action_space": config.action_space}

    # --- /v1/act --------------------------------------------------------------------------------------
    async def act_first(self, req: ActRequest, decide) -> tuple[dict, dict | None]:
        for name in ("scan", "viewpoint"):
            if getattr(req, name) is None:
                raise invalid(name, "required on the first call (or send an observation with features)")
        tokens = instruction_tokens(self.vocab, req.instruction)
        config = self.env_config(req.action_space, req.max_steps)
        payload = {"k": "graph", "scan": req.scan, "start": req.viewpoint, "h": float(req.heading or 0.0) % math.tau,
                   "tok": tokens[tokens != 0].tolist(), "sp": config.action_space, "ms": config.max_steps,
                   "a": [], "rs": None}
        return await self._act(req, payload, decide, first=True)

    async def act_next(self, req: ActRequest, payload: dict, decide) -> tuple[dict, dict | None]:
        if req.observation is not None:
            raise invalid("observation", "this episode runs on a graph the server knows (send viewpoint only)")
        return await self._act(req, payload, decide)

    def replay(self, payload: dict, config: EnvConfig, first: bool = False) -> BatchEnv:
        """A fresh env at the start of a (validated) state, its decisions stepped again; a 422 ``bad_state``
        naming the field when the start is not served or a decision is not a valid move where it is made
        (``first``: the payload is the request's own, so an unknown start names the request's field)."""
        try:
            env = self.start(payload["scan"], payload["start"], payload["h"], config)
        except ApiError as e:
            if first:
                raise
            field = {"scan": "state.scan", "viewpoint": "state.start"}.get(e.field, "state")
            raise ApiError(422, "bad_state", f"{field}: {e.message.split(': ', 1)[-1]}", field) from None
        for i, a in enumerate(payload["a"]):
            try:
                _, _, done, _ = env.step(np.array([int(a)], dtype=np.int64))
            except ValueError as e:
                raise ApiError(422, "bad_state", f"state.a[{i}]: not a valid move there ({e})", f"state.a[{i}]") from None
            if done[0]:
                raise ApiError(422, "bad_state", f"state.a[{i}]: the episode ends here, yet the state goes on",
                               f"state.a[{i}]")
        return env

    async def _act(self, req: ActRequest, payload: dict, decide, first: bool = False) -> tuple[dict, dict | None]:
        try:
            config = self.env_config(payload["sp"], int(payload["ms"]))
            tokens = state_tokens(self.vocab, payload["tok"])
            key = _episode_key(payload)
            env = self.live.pop(key, None)  # this replica answered the previous call: continue its env
            if env is None:  # another replica did, or it was evicted: replay the decisions (deterministic)
                env = self.replay(payload, config, first)
            state = self.forward.unpack_state(payload.get("rs"), tokens)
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
                  "step": step, "done": done}
        new = None if done else {**payload, "a": payload["a"] + [action], "rs": pack_state(res.state)}
        if new is not None:  # step now, so the next call of this episode finds the env where it will be
            env.step(np.array([action], dtype=np.int64))
            self.live[_episode_key(new)] = env
            while len(self.live) > self.live_episodes:
                self.live.popitem(last=False)
        return answer, new
