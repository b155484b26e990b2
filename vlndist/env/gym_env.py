"""The Gymnasium env ``vlndist/GraphNav-v0``: one episode at a time, on top of :class:`BatchEnv` (B = 1).

``gymnasium.make("vlndist/GraphNav-v0", data_dir=DIR, split=S, ...)``; options are :class:`EnvConfig`'s
plus ``features`` (a FeatureStore back-end name such as ``"objects"``: the observation then also holds
``panorama`` (36, D) and ``candidate_features`` (max_candidates, D + 128)), ``strict`` (a masked action
raises instead of being refused), ``vocab`` (a :class:`Vocabulary`; default: built from the directory's
``train`` split, else from ``split``) and ``max_instruction_length``.

``reset(seed=s)`` restarts the episode order from s (the same seed gives the same episode and
observation); a reset without a seed goes on to the next instruction, in file order unless ``shuffle``.
An action outside the space raises an error naming it and the valid range; an in-space masked action is
refused without moving: the decision counts and ``info["invalid_action"]`` is True. ``info["instruction"]``
is the episode's instruction text. ``render_mode="rgb_array"``: ``render()`` returns the episode so far as
an (H, W, 3) image, the top-down picture of ``vlndist eval`` (the graph, the gold path and its 3 m goal
circle, the trajectory tree with its pursuing path and deprecated branches, the moves numbered in order).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..data import DataDir
from ..data.features import FeatureStore
from ..data.geometry import NUM_VIEWS, angle_feature
from ..data.tokenizer import Vocabulary
from .batch import BatchEnv
from .config import EnvConfig

COUNT_KEYS = ("backtracks", "visited", "repeated_errors", "deviations", "get_backs", "back_to_previous")


class GraphNavEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, data_dir, split: str = "val_seen", features: str | None = None, strict: bool = False,
                 vocab: Vocabulary | None = None, max_instruction_length: int = 80, render_mode: str | None = None,
                 **options):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is invalid: expected None or one of "
                             f"{', '.join(self.metadata['render_modes'])}")
        self.render_mode = render_mode
        self.data = DataDir(data_dir)
        self.config = EnvConfig.from_kwargs(**{**options, "full_metrics": True})
        if vocab is None:
            source = "train" if "train" in self.data.splits() else split
            vocab = Vocabulary.build((e.instruction for e in self.data.episodes(source)),
                                     max_length=max_instruction_length)
        self.vocab = vocab
        self.strict = strict
        self.env = BatchEnv(self.data, split, 1, self.config, vocab=vocab, autoreset=False)
        self.features = FeatureStore.open(self.data.root, features) if features else None
        w, C, N = self.env.world, self.env.C, self.env.N
        G, L = w.num_viewpoints, vocab.max_length
        idx = lambda n, lo=-1: spaces.Box(lo, n - 1, shape=(), dtype=np.int64)  # noqa: E731
        vec = lambda shape, lo, hi: spaces.Box(lo, hi, shape=shape, dtype=np.int64)  # noqa: E731
        space = {
            "instruction": vec((L,), 0, len(vocab) - 1),
            "viewpoint": idx(G, 0),
            "heading": spaces.Box(0.0, 2 * math.pi, shape=(), dtype=np.float32),
            "candidates": vec((C,), -1, G - 1),
            "candidate_from_node": vec((C,), -1, N - 1),
            "candidate_heading": spaces.Box(-math.pi, math.pi, shape=(C,), dtype=np.float32),
            "candidate_elevation": spaces.Box(-math.pi / 2, math.pi / 2, shape=(C,), dtype=np.float32),
            "tree_parent": vec((N,), -1, N - 1),
            "tree_depth": vec((N,), 0, N - 1),
            "tree_viewpoint": vec((N,), -1, G - 1),
            "pointer": idx(N, 0),
            "action_mask": spaces.MultiBinary(C),
        }
        if self.features is not None:
            D = self.features.dim
            space["panorama"] = spaces.Box(-np.inf, np.inf, shape=(NUM_VIEWS, D), dtype=np.float32)
            space["candidate_features"] = spaces.Box(-np.inf, np.inf, shape=(C, D + 128), dtype=np.float32)
        self.observation_space = spaces.Dict(space)
        self.action_space = spaces.Discrete(C)
        self._order = np.arange(len(self.env.episodes))
        self._next = 0
        self._rng = np.random.default_rng(self.config.seed)
        self._done = True

    # --- episodes -------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        n = len(self.env.episodes)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._order = self._rng.permutation(n) if self.config.shuffle else np.arange(n)
            self._next = 0
        if self._next >= n:
            self._next = 0
            if self.config.shuffle:
                self._order = self._rng.permutation(n)
        episode = int(self._order[self._next])
        self._next += 1
        if self.config.forced_errors:
            self.env._rng = np.random.default_rng([self.config.seed, episode])  # forced steps per episode
        obs = self.env.start_episodes([0], [episode])
        self._done, self._walk = False, None
        return self._observation(obs), self._info(obs)

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        if not self.action_space.contains(action) and not (isinstance(action, (int, np.integer))
                                                           and 0 <= int(action) < self.action_space.n):
            raise ValueError(f"action {action!r} is outside the action space Discrete({self.action_space.n}): "
                             f"expected an int in 0..{self.action_space.n - 1}")
        a = int(action)
        obs = self.env.obs
        invalid = not bool(obs["action_mask"][0, a])
        if invalid and self.strict:
            n = int(obs["action_mask"][0].sum())
            raise ValueError(f"action {a} is masked: {n} valid actions (0..{n - 1}), STOP = {int(obs['stop_index'][0])}")
        stopped = a == int(obs["stop_index"][0]) and not invalid
        obs, reward, done, finished = self.env.step(np.array([a]), noop=np.array([invalid]))
        info = self._info(obs)
        info["invalid_action"] = invalid
        terminated = truncated = False
        if done[0]:
            self._done = True
            rec = finished.records()[0]
            info["trajectory"] = self._walk = rec["trajectory"]
            info["metrics"] = rec["metrics"]
            terminated, truncated = stopped, not stopped
        return self._observation(obs), float(reward[0]), terminated, truncated, info

    def render(self):
        """The episode so far as an (H, W, 3) uint8 image (``render_mode="rgb_array"``); None otherwise."""
        if self.render_mode != "rgb_array":
            return None
        from .. import plots

        e, w = self.env, self.env.world
        ep = e.episodes[int(e.obs["episode"][0])]
        scan, gold = self.data.resolve(ep)
        if self._walk is not None:  # the episode ended: its whole trajectory
            walk = [scan.index[v] for v in self._walk]
        else:
            nodes = e.traj[0, : int(e.traj_len[0])]
            walk = w.local(e.t_vp[0, nodes]).tolist()
        return plots.episode_rgb(scan, gold, walk, title=f"{ep.instr_id} ({ep.scan})", instruction=ep.instruction)

    @property
    def batch_observation(self) -> dict:
        """The one-slot :class:`BatchEnv`'s own observation now (every array with a leading batch dim of 1):
        what policies read (``vlndist.agent.Agent`` decides from it)."""
        return self.env.obs

    # --- views of the batch env's state ---------------------------------------------------------------
    def _observation(self, obs: dict) -> dict:
        out = {
            "instruction": obs["instruction"][0].astype(np.int64),
            "viewpoint": np.array(obs["viewpoint"][0], dtype=np.int64),
            "heading": np.array(obs["heading"][0] % (2 * math.pi), dtype=np.float32),
            "candidates": obs["candidates"][0],
            "candidate_from_node": obs["candidate_from_node"][0],
            "candidate_heading": obs["candidate_heading"][0],
            "candidate_elevation": obs["candidate_elevation"][0],
            "tree_parent": obs["tree_parent"][0],
            "tree_depth": obs["tree_depth"][0],
            "tree_viewpoint": obs["tree_viewpoint"][0],
            "pointer": np.array(obs["pointer"][0], dtype=np.int64),
            "action_mask": obs["action_mask"][0].astype(np.int8),
        }
        if self.features is not None:
            out["panorama"], out["candidate_features"] = self._features(obs)
        return out

    def _features(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        w, D = self.env.world, self.features.dim
        scan = w.scan_of(int(obs["viewpoint"][0]))
        pano = self.features.gather(scan, [w.local(obs["viewpoint"][0])])[0].astype(np.float32)
        cand = np.zeros((self.env.C, D + 128), dtype=np.float32)
        ok = obs["candidates"][0] >= 0
        if ok.any():
            src = obs["candidate_from_node"][0][ok]
            src_vp = obs["tree_viewpoint"][0][src]
            slot = self.env._cand_slot[0][ok]
            views = w.nbr_view[src_vp, slot]
            feats = self.features.gather(scan, w.local(src_vp))  # (n, 36, D)
            cand[ok, :D] = feats[np.arange(len(views)), views]
            cand[ok, D:] = angle_feature(obs["candidate_heading"][0][ok], obs["candidate_elevation"][0][ok])
        return pano, cand

    def _info(self, obs: dict) -> dict:
        w = self.env.world
        n = int(obs["num_candidates"][0])
        stop = int(obs["stop_index"][0])
        cands, froms, nodes = [], [], []
        for i in range(n):
            if i == stop:
                cands.append(None), froms.append(None), nodes.append(None)
                continue
            node = int(obs["candidate_from_node"][0, i])
            cands.append(str(w.ids[obs["candidates"][0, i]]))
            froms.append(str(w.ids[obs["tree_viewpoint"][0, node]]))
            nodes.append(node)
        ep = self.env.episodes[int(obs["episode"][0])]
        return {"viewpoint": str(w.ids[obs["viewpoint"][0]]), "instr_id": ep.instr_id,
                "instruction": ep.instruction, "candidates": cands,
                "candidate_from": froms, "candidate_from_node": nodes, "stop_action": stop}
