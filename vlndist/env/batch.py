"""BatchEnv: B navigation episodes stepped at once over the data layer's arrays (the rollout fast path).

Implements the tree paper (``../shared/papers/tree-structured-trajectory-encoding.txt``):
- section "Tree-Structured Trajectory": every slot keeps its trajectory tree as arrays (parent, depth,
  viewpoint, recency, ancestor sets); a move to the viewpoint of the pointer's parent or of one of its
  children only moves the pointer, any other move grows a new child. Same rules as
  :class:`vlndist.env.tree.TrajectoryTree`, vectorised over the batch (the tests check they agree).
- section "Tree-based Action Space" and "Dynamic Filtering": in the ``tree`` space the candidates are the
  pointer's forward moves (neighbours outside its tree neighbourhood) and moves x-via-y from the k most
  recently visited ancestors y (recency = the last time the agent stood on the node, transfers included),
  plus STOP; the plain backtrack is excluded. Choosing x-via-y walks the tree path up to y and steps to x:
  every viewpoint walked goes into the trajectory and TL, and it costs one decision.
- section "Tree-nDTW Reward", Eq. 1: the ``tree_ndtw`` reward on the current pursuing path (root to
  pointer), kept incrementally as one DTW row per tree node; ``ndtw`` uses one row for the full trajectory.

Where the paper leaves details open this follows the env issue: candidates are padded to
``max_candidates`` and, when more exist, those from the least recent via-node are dropped (counted in
``dropped_candidates``); when the decision budget is spent without STOP the episode ends as if the agent
stopped where it stands (that step's reward is the move's reward plus the terminal reward).

Observations are ids only (global viewpoint indices of the env's :class:`World`, tree node indices); the
model side gathers features. Finished slots are refilled at once from the episode stream.
"""

from __future__ import annotations

import math

import numpy as np

from .. import metrics as M
from ..data import DataDir, Episode
from .config import EnvConfig
from .world import World

INF = np.inf


class BatchEnv:
    """``reset(seed)`` -> obs; ``step(actions)`` -> (obs, reward, done, finished). ``finished`` lists one
    record per episode that ended in this step: ``{"slot", "instr_id", "trajectory" (viewpoint ids),
    "metrics"}``. A masked or out-of-range action raises (BatchEnv is strict)."""

    def __init__(self, data: DataDir, episodes: str | list[Episode], batch_size: int,
                 config: EnvConfig | None = None, world: World | None = None, vocab=None):
        self.config = config = config or EnvConfig()
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.data = data
        self.episodes = data.episodes(episodes) if isinstance(episodes, str) else list(episodes)
        if not self.episodes:
            raise ValueError(f"no episodes in {episodes!r}")
        no_gold = [e.instr_id for e in self.episodes if e.distance is None]
        if no_gold:
            raise ValueError(f"episodes without a gold path (test format) cannot be stepped: {no_gold[0]} ...")
        self.world = world or World.from_data(data, {e.scan for e in self.episodes})
        self.vocab = vocab
        self.B, self.C = batch_size, config.candidates
        self.tree_space = config.action_space == "tree"
        self.k = None if config.tree_k == "all" else int(config.tree_k)
        self.N = 2 + config.max_steps + 2 * config.forced_errors
        self.T = 2 + 2 * config.forced_errors + config.max_steps * (self.N if self.tree_space else 1)
        self._index_episodes()
        self._alloc()
        self._rng = np.random.default_rng(config.seed)
        self._order = np.arange(len(self.episodes))
        self._cursor = 0
        self.dropped_candidates = 0
        self.obs = None

    # --- set-up ---------------------------------------------------------------------------------------
    def _index_episodes(self) -> None:
        w, eps = self.world, self.episodes
        gold = [[w.global_index(e.scan, v) for v in e.path] for e in eps]
        self.R = max(len(g) for g in gold)
        self.ep_gold = np.array([g + [g[-1]] * (self.R - len(g)) for g in gold], dtype=np.int64)
        self.ep_len = np.array([len(g) for g in gold], dtype=np.int64)
        self.ep_start = self.ep_gold[:, 0].copy()
        self.ep_goal = self.ep_gold[np.arange(len(eps)), self.ep_len - 1]
        self.ep_heading = np.array([e.heading for e in eps])
        self.ep_shortest = w.dist(self.ep_start, self.ep_goal)
        if self.vocab is not None:
            self.ep_tokens = self.vocab.encode_batch([e.instruction for e in eps])[0]

    def _alloc(self) -> None:
        B, N, T, R = self.B, self.N, self.T, self.R
        self.ep = np.zeros(B, dtype=np.int64)
        self.cur = np.zeros(B, dtype=np.int64)
        self.heading = np.zeros(B)
        self.steps = np.zeros(B, dtype=np.int64)
        self.time = np.zeros(B, dtype=np.int64)
        self.t_parent = np.full((B, N), -1, dtype=np.int64)
        self.t_vp = np.full((B, N), -1, dtype=np.int64)
        self.t_depth = np.zeros((B, N), dtype=np.int64)
        self.t_recency = np.full((B, N), -1, dtype=np.int64)
        self.t_anc = np.zeros((B, N, N), dtype=bool)  # t_anc[b, n, m]: m is a proper ancestor of n
        self.t_cum = np.zeros((B, N))  # length of the tree path from the root to each node
        self.t_size = np.zeros(B, dtype=np.int64)
        self.ptr = np.zeros(B, dtype=np.int64)
        self.traj = np.zeros((B, T), dtype=np.int64)  # node walked at each time step
        self.traj_len = np.zeros(B, dtype=np.int64)
        self.tl = np.zeros(B)
        self.min_goal = np.zeros(B)
        self.backtracks = np.zeros(B, dtype=np.int64)
        self.in_run = np.zeros(B, dtype=bool)
        self.full_row = np.zeros((B, R + 1))
        self.node_row = np.zeros((B, N, R + 1)) if self.config.reward == "tree_ndtw" else None
        self.prev_dist = np.zeros(B)
        self.prev_full = np.zeros(B)
        self.prev_tree = np.zeros(B)
        self._ar = np.arange(B)

    # --- episode stream -------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> dict:
        """Restart the episode stream (from ``seed`` when given) and fill every slot."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._cursor = 0
        self._order = self._rng.permutation(len(self.episodes)) if self.config.shuffle else np.arange(len(self.episodes))
        self._start(self._ar)
        self.obs = self._observe()
        return self.obs

    def _next_episodes(self, n: int) -> np.ndarray:
        out = np.empty(n, dtype=np.int64)
        for i in range(n):
            if self._cursor >= len(self._order):
                self._cursor = 0
                if self.config.shuffle:
                    self._order = self._rng.permutation(len(self.episodes))
            out[i] = self._order[self._cursor]
            self._cursor += 1
        return out

    def _start(self, b: np.ndarray, episodes: np.ndarray | None = None) -> None:
        ep = self._next_episodes(len(b)) if episodes is None else episodes
        self.ep[b] = ep
        start, goal = self.ep_start[ep], self.ep_goal[ep]
        self.cur[b], self.heading[b] = start, self.ep_heading[ep]
        self.steps[b] = self.time[b] = 0
        self.t_parent[b] = -1
        self.t_vp[b] = -1
        self.t_vp[b, 0] = start
        self.t_depth[b] = 0
        self.t_recency[b] = -1
        self.t_recency[b, 0] = 0
        self.t_anc[b] = False
        self.t_cum[b] = 0.0
        self.t_size[b] = 1
        self.ptr[b] = 0
        self.traj[b, 0] = 0
        self.traj_len[b] = 1
        self.tl[b] = 0.0
        self.backtracks[b] = 0
        self.in_run[b] = False
        d0 = self.world.dist(start, goal)
        self.min_goal[b] = d0
        row0 = np.full((len(b), self.R + 1), INF)
        row0[:, 0] = 0.0
        root = self._dtw_step(row0, b, start)
        self.full_row[b] = root
        if self.node_row is not None:
            self.node_row[b, 0] = root
        if self.config.forced_errors:
            self._force_errors(b)
        self.prev_dist[b] = self.world.dist(self.cur[b], goal)
        self.prev_full[b] = self._ndtw(self.full_row[b], b)
        self.prev_tree[b] = self._tree_ndtw(b)

    # --- the move primitive ---------------------------------------------------------------------------
    def _dtw_step(self, prev: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The DTW row after appending viewpoint x to the prediction (rows hold D[i, 0..R])."""
        cost = self.world.dist(x[:, None], self.ep_gold[self.ep[b]])
        new = np.empty_like(prev)
        new[:, 0] = INF
        for j in range(1, self.R + 1):
            new[:, j] = cost[:, j - 1] + np.minimum(np.minimum(prev[:, j], prev[:, j - 1]), new[:, j - 1])
        return new

    def _ndtw(self, rows: np.ndarray, b: np.ndarray) -> np.ndarray:
        n = self.ep_len[self.ep[b]]
        return np.exp(-rows[np.arange(len(b)), n] / (n * M.SUCCESS_DISTANCE))

    def _tree_ndtw(self, b: np.ndarray) -> np.ndarray:
        if self.node_row is None:
            return np.zeros(len(b))
        return self._ndtw(self.node_row[b, self.ptr[b]], b)

    def _advance(self, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Move slots b from their current viewpoint along an edge to x; returns True where the move
        went to the pointer's parent (a backtracking step)."""
        w = self.world
        p = self.ptr[b]
        cur = self.cur[b]
        slot = np.argmax(w.nbr[cur] == x[:, None], axis=1)
        length = w.nbr_len[cur, slot]
        self.heading[b] = w.nbr_heading[cur, slot]
        par = self.t_parent[b, p]
        is_parent = (par >= 0) & (self.t_vp[b, np.maximum(par, 0)] == x)
        kids = (self.t_parent[b] == p[:, None]) & (self.t_vp[b] == x[:, None])
        is_child = kids.any(axis=1) & ~is_parent
        child = np.argmax(kids, axis=1)
        new = ~is_parent & ~is_child
        nxt = np.where(is_parent, par, child)
        if new.any():
            bn, pn, n = b[new], p[new], self.t_size[b[new]]
            self.t_parent[bn, n] = pn
            self.t_vp[bn, n] = x[new]
            self.t_depth[bn, n] = self.t_depth[bn, pn] + 1
            self.t_anc[bn, n] = self.t_anc[bn, pn]
            self.t_anc[bn, n, pn] = True
            self.t_cum[bn, n] = self.t_cum[bn, pn] + length[new]
            if self.node_row is not None:
                self.node_row[bn, n] = self._dtw_step(self.node_row[bn, pn], bn, x[new])
            self.t_size[bn] = n + 1
            nxt[new] = n
        t = self.time[b] + 1
        self.time[b] = t
        self.t_recency[b, nxt] = t
        self.traj[b, self.traj_len[b]] = nxt
        self.traj_len[b] += 1
        self.tl[b] += length
        self.full_row[b] = self._dtw_step(self.full_row[b], b, x)
        self.min_goal[b] = np.minimum(self.min_goal[b], w.dist(x, self.ep_goal[self.ep[b]]))
        self.cur[b] = x
        self.ptr[b] = nxt
        return is_parent

    def _walk_up_to(self, b: np.ndarray, target: np.ndarray) -> None:
        """Transfer slots b up the tree to the ancestor nodes ``target`` (every step walked)."""
        while len(b):
            up = self.t_parent[b, self.ptr[b]]
            self._advance(b, self.t_vp[b, up])
            left = self.ptr[b] != target
            b, target = b[left], target[left]

    def _force_errors(self, b: np.ndarray) -> None:
        """Tree paper Figs. 1c / 5: k steps off the gold path, each to a neighbour farther from the goal
        (a random one, seeded; the farthest neighbour when none is farther), then with ``forced_return``
        the k reverse steps. They enter the trajectory, the tree and TL, and use no decisions."""
        w = self.world
        goal = self.ep_goal[self.ep[b]]
        walked = []
        for _ in range(self.config.forced_errors):
            cur = self.cur[b]
            nb = w.nbr[cur]
            dn = np.where(nb >= 0, w.dist(np.maximum(nb, 0), goal[:, None]), -INF)
            farther = (nb >= 0) & (dn > w.dist(cur, goal)[:, None])
            noise = self._rng.random(nb.shape)
            score = np.where(farther, noise + 1.0, np.where(nb >= 0, dn / (1.0 + dn.max(axis=1, keepdims=True)), -INF))
            pick = np.argmax(score, axis=1)
            movable = nb[np.arange(len(b)), pick] >= 0
            walked.append((b[movable], cur[movable]))
            self._advance(b[movable], nb[np.arange(len(b)), pick][movable])
        if self.config.forced_return:
            for bb, back in reversed(walked):
                self._advance(bb, back)

    # --- stepping -------------------------------------------------------------------------------------
    def step(self, actions) -> tuple[dict, np.ndarray, np.ndarray, list[dict]]:
        a = np.asarray(actions)
        if a.shape != (self.B,) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"actions must be {self.B} integers (one per env), got shape {a.shape} dtype {a.dtype}")
        bad = (a < 0) | (a >= self.C)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"action {int(a[i])} of env {i} is outside 0..{self.C - 1}")
        obs = self.obs
        masked = ~obs["action_mask"][self._ar, a]
        if masked.any():
            i = int(np.flatnonzero(masked)[0])
            n = int(obs["action_mask"][i].sum())
            raise ValueError(f"action {int(a[i])} of env {i} is masked: valid actions are {n} "
                             f"(0..{n - 1}, STOP = {int(obs['stop_index'][i])})")
        stop = a == obs["stop_index"]
        b = np.flatnonzero(~stop)
        x = obs["candidates"][b, a[b]]
        if self.tree_space and len(b):
            y = obs["candidate_from_node"][b, a[b]]
            transfer = y != self.ptr[b]
            self.backtracks[b[transfer]] += 1
            self._walk_up_to(b[transfer], y[transfer])
        if len(b):
            went_back = self._advance(b, x)
            if not self.tree_space:
                self.backtracks[b] += went_back & ~self.in_run[b]
                self.in_run[b] = went_back
        self.steps += 1
        reward, done = self._rewards(stop)
        finished = self._finish(np.flatnonzero(done)) if done.any() else []
        self.obs = self._observe()
        return self.obs, reward, done, finished

    def _rewards(self, stop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ar, cfg = self._ar, self.config
        goal = self.ep_goal[self.ep]
        d = self.world.dist(self.cur, goal)
        full = self._ndtw(self.full_row, ar)
        tree = self._tree_ndtw(ar)
        done = stop | (self.steps >= cfg.max_steps)
        success = (d < M.SUCCESS_DISTANCE).astype(float)
        if cfg.reward == "distance":
            step_r, end_r = self.prev_dist - d, success
        elif cfg.reward == "ndtw":
            step_r, end_r = full - self.prev_full, success + full
        elif cfg.reward == "tree_ndtw":
            step_r, end_r = tree - self.prev_tree, success + tree
        else:  # combined
            step_r = np.where(d < self.prev_dist, 1.0, -1.0) + (full - self.prev_full)
            end_r = np.where(success > 0, 2.0 + 2.0 * full, -2.0)
        reward = np.where(stop, 0.0, step_r) + np.where(done, end_r, 0.0)
        self.prev_dist, self.prev_full, self.prev_tree = d, full, tree
        return reward, done

    def _finish(self, b: np.ndarray) -> list[dict]:
        """Metrics of the episodes that end now (vectorised), then refill their slots."""
        ep = self.ep[b]
        goal = self.ep_goal[ep]
        ne = self.world.dist(self.cur[b], goal)
        sr = (ne < M.SUCCESS_DISTANCE).astype(float)
        short, tl = self.ep_shortest[ep], self.tl[b]
        spl = np.where(sr > 0, np.where(np.maximum(short, tl) > 0, short / np.maximum(np.maximum(short, tl), 1e-12), 1.0), 0.0)
        ndtw = self._ndtw(self.full_row[b], b)
        out = []
        for i, slot in enumerate(b.tolist()):
            walk = self.t_vp[slot, self.traj[slot, :self.traj_len[slot]]]
            m = {"ne": float(ne[i]), "sr": float(sr[i]), "osr": float(self.min_goal[slot] < M.SUCCESS_DISTANCE),
                 "tl": float(tl[i]), "spl": float(spl[i]), "ndtw": float(ndtw[i]), "sdtw": float(ndtw[i] * sr[i]),
                 "backtracks": int(self.backtracks[slot]), "steps": int(self.steps[slot])}
            if self.config.full_metrics:
                scan = self.world.scan_of(int(walk[0]))
                local = self.world.local(walk)
                gold = self.world.local(self.ep_gold[ep[i], :self.ep_len[ep[i]]])
                full = M.episode_record(scan.distances, local.tolist(), gold.tolist())
                full["backtracks"] = m["backtracks"]  # the env's own count (tree-space transfers)
                m = {**full, "steps": m["steps"]}
            out.append({"slot": slot, "instr_id": self.episodes[ep[i]].instr_id,
                        "trajectory": self.world.ids[walk].tolist(), "metrics": m})
        self._start(b)
        return out

    # --- observations ---------------------------------------------------------------------------------
    def _observe(self) -> dict:
        cand, src, slot, n_valid = self._tree_candidates() if self.tree_space else self._panoramic_candidates()
        B, C = self.B, self.C
        avast = self.config.candidate_order == "avast"
        stop_index = np.zeros(B, dtype=np.int64) if avast else n_valid
        mask = np.arange(C)[None, :] <= n_valid[:, None]
        w = self.world
        src_vp = np.where(src >= 0, self.t_vp[self._ar[:, None], np.maximum(src, 0)], 0)
        self._cand_slot = slot
        safe_slot = np.maximum(slot, 0)
        heading = np.where(cand >= 0, w.nbr_heading[src_vp, safe_slot] - self.heading[:, None], 0.0)
        elevation = np.where(cand >= 0, w.nbr_elevation[src_vp, safe_slot], 0.0)
        obs = {
            "episode": self.ep.copy(),
            "viewpoint": self.cur.copy(),
            "heading": self.heading.copy(),
            "candidates": cand,
            "candidate_from_node": src,
            "candidate_heading": ((heading + math.pi) % (2 * math.pi) - math.pi).astype(np.float32),
            "candidate_elevation": elevation.astype(np.float32),
            "action_mask": mask,
            "stop_index": stop_index,
            "num_candidates": n_valid + 1,
            "pointer": self.ptr.copy(),
            "tree_size": self.t_size.copy(),
            "tree_parent": self.t_parent.copy(),
            "tree_depth": self.t_depth.copy(),
            "tree_viewpoint": self.t_vp.copy(),
            "steps": self.steps.copy(),
        }
        if self.vocab is not None:
            obs["instruction"] = self.ep_tokens[self.ep]
        return obs

    def _layout(self, cand: np.ndarray, src: np.ndarray, slot: np.ndarray, valid: np.ndarray):
        """Compact valid candidates (kept in order) into C - 1 action slots plus STOP (last, or first for
        the AVAST order); counts what did not fit."""
        B, C = self.B, self.C
        order = np.argsort(~valid, axis=1, kind="stable")[:, : C - 1]
        n_all = valid.sum(axis=1)
        n_valid = np.minimum(n_all, C - 1)
        self.dropped_candidates += int((n_all - n_valid).sum())
        take = np.arange(C - 1)[None, :] < n_valid[:, None]
        pick = lambda a: np.where(take, np.take_along_axis(a, order, axis=1), -1)  # noqa: E731
        c, s, sl = pick(cand), pick(src), pick(slot)
        pad = np.full((B, 1), -1, dtype=np.int64)
        if self.config.candidate_order == "avast":
            c, s, sl = (np.concatenate([pad, a], axis=1) for a in (c, s, sl))
        else:
            c, s, sl = (np.concatenate([a, pad], axis=1) for a in (c, s, sl))  # STOP at index n_valid
        return c, s, sl, n_valid

    def _panoramic_candidates(self):
        w = self.world
        if self.config.candidate_order == "avast":
            cand, slot = w.nbr_avast[self.cur], w.avast_slot[self.cur]
        else:
            cand = w.nbr[self.cur]
            slot = np.broadcast_to(np.arange(w.max_degree), cand.shape)
        valid = cand >= 0
        src = np.where(valid, self.ptr[:, None], -1)
        return self._layout(cand, src, np.where(valid, slot, -1), valid)

    def _tree_candidates(self):
        """Forward moves from the pointer, then from its k most recent ancestors (most recent first)."""
        w, B, N = self.world, self.B, self.N
        ar = self._ar[:, None]
        anc = self.t_anc[self._ar, self.ptr]
        rec = np.where(anc, self.t_recency, -1)
        k = N if self.k is None else self.k
        top = np.argsort(-rec, axis=1, kind="stable")[:, :k]
        top_ok = np.take_along_axis(rec, top, axis=1) >= 0
        ys = np.concatenate([self.ptr[:, None], np.where(top_ok, top, -1)], axis=1)  # (B, G)
        self.via_nodes = ys
        y_ok = ys >= 0
        ysafe = np.maximum(ys, 0)
        yvp = self.t_vp[ar, ysafe]
        if self.config.candidate_order == "avast":
            nb, slot = w.nbr_avast[yvp], w.avast_slot[yvp]
        else:
            nb = w.nbr[yvp]
            slot = np.broadcast_to(np.arange(w.max_degree), nb.shape)
        # tree neighbourhood of each y: its parent's and children's viewpoints
        par = self.t_parent[ar, ysafe]
        par_vp = np.where(par >= 0, self.t_vp[ar, np.maximum(par, 0)], -2)
        is_kid = self.t_parent[:, None, :] == ys[:, :, None]  # (B, G, N)
        kid_vp = np.where(is_kid, self.t_vp[:, None, :], -2)
        excluded = (nb == par_vp[:, :, None]) | (nb[:, :, :, None] == kid_vp[:, :, None, :]).any(axis=3)
        valid = (nb >= 0) & ~excluded & y_ok[:, :, None]
        G = ys.shape[1]
        src = np.broadcast_to(ys[:, :, None], nb.shape)
        flat = lambda a: a.reshape(B, G * w.max_degree)  # noqa: E731
        return self._layout(flat(nb), flat(np.where(valid, src, -1)), flat(np.where(valid, slot, -1)), flat(valid))

    # --- oracles --------------------------------------------------------------------------------------
    def teacher_actions(self, target: np.ndarray | None = None) -> np.ndarray:
        """The teacher's action per slot. Panoramic: the next move on a shortest path to the goal.
        Tree: the candidate minimising the remaining walk (tree walk to y, edge y-x, shortest distance
        from x to the goal). STOP at the goal (or at ``target`` when given)."""
        obs, w = self.obs, self.world
        goal = self.ep_goal[self.ep] if target is None else target
        cand, src = obs["candidates"], obs["candidate_from_node"]
        valid = cand >= 0
        ar, ssafe = self._ar[:, None], np.maximum(src, 0)
        up = self.t_cum[self._ar, self.ptr][:, None] - self.t_cum[ar, ssafe]  # tree walk to y (0 at the pointer)
        edge = w.nbr_len[self.t_vp[ar, ssafe], np.maximum(self._cand_slot, 0)]
        cost = np.where(valid, up + edge + w.dist(np.maximum(cand, 0), goal[:, None]), INF)
        act = np.argmin(cost, axis=1)
        stuck = ~np.isfinite(cost[self._ar, act])  # nothing leads toward the goal: stop here
        return np.where((self.cur == goal) | stuck, obs["stop_index"], act)

    def dagger_actions(self) -> np.ndarray:
        """The DAgger oracle (DAgger paper section 3.3 / 5.4): off the gold path, the shortest get-back path
        to the nearest gold viewpoint (ties: the one nearer the goal), continued along the gold path.
        Panoramic: its next viewpoint. Tree: the candidate x-via-y where y is the last viewpoint of that
        path held by the pointer or an allowed ancestor, and x the viewpoint after it; when no such
        candidate exists, the tree teacher toward the get-back target (the goal when on the path)."""
        w, obs = self.world, self.obs
        gold = self.ep_gold[self.ep]
        n = self.ep_len[self.ep]
        j_ok = np.arange(self.R)[None, :] < n[:, None]
        dg = np.where(j_ok, w.dist(self.cur[:, None], gold), INF)
        # nearest gold viewpoint, ties to the later index
        j = self.R - 1 - np.argmin(dg[:, ::-1], axis=1)
        target = gold[self._ar, j]
        on_path = dg[self._ar, j] == 0
        acts = np.empty(self.B, dtype=np.int64)
        cand, src = obs["candidates"], obs["candidate_from_node"]
        teacher_goal = self.teacher_actions()
        teacher_back = self.teacher_actions(np.where(on_path, self.ep_goal[self.ep], target)) if self.tree_space else None
        for b in range(self.B):
            if self.cur[b] == self.ep_goal[self.ep[b]]:
                acts[b] = obs["stop_index"][b]
                continue
            route = w.scan_of(int(self.cur[b]))
            off = int(w.offset[w.vp_scan[self.cur[b]]])
            back = [off + v for v in route.shortest_path(int(self.cur[b]) - off, int(target[b]) - off)]
            path = back + gold[b, j[b] + 1:n[b]].tolist()
            if len(path) < 2:
                acts[b] = teacher_goal[b]
                continue
            if not self.tree_space:
                hit = np.flatnonzero(cand[b] == path[1])
                acts[b] = hit[0] if len(hit) else teacher_goal[b]
                continue
            allowed = {int(self.t_vp[b, y]) for y in self.via_nodes[b].tolist() if y >= 0}
            choice = -1
            for i in range(len(path) - 2, -1, -1):
                if path[i] in allowed:
                    hit = np.flatnonzero((cand[b] == path[i + 1]) & (self.t_vp[b, np.maximum(src[b], 0)] == path[i]) & (src[b] >= 0))
                    if len(hit):
                        choice = int(hit[0])
                    break
            acts[b] = choice if choice >= 0 else teacher_back[b]
        return acts
