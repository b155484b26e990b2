"""BatchEnv: B navigation episodes stepped at once over the data layer's arrays (the rollout fast path).

Implements the tree paper ("Tree-Structured Trajectory Encoding for Vision-and-Language Navigation", Zhou and Mu):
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

Where the paper leaves details open: candidates are padded to
``max_candidates`` and, when more exist, those from the least recent via-node are dropped (counted in
``dropped_candidates``); when the decision budget is spent without STOP the episode is *truncated*: it ends
where the agent stands (scored as if it stopped there), its last step's reward is the move's reward alone,
and a learner bootstraps from the value of the state it was cut off in (``truncated`` marks those slots).
STOP *terminates* an episode, and only STOP earns the terminal reward.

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


def _panoramic_tables(w: World, C: int, avast: bool) -> tuple:
    """(int table (G, 2C+1): candidates, slots, valid count; float table (G, 2C): headings, elevations;
    mask (G, C); dropped neighbours per viewpoint; whether any are dropped), cached on the world."""
    cache = w.__dict__.setdefault("_panoramic_tables", {})
    if (C, avast) in cache:
        return cache[(C, avast)]
    G, D = w.num_viewpoints, w.max_degree
    nb, slot = (w.nbr_avast, w.avast_slot) if avast else (w.nbr, np.broadcast_to(np.arange(D), (G, D)))
    keep = min(D, C - 1)
    nvalid = np.minimum(w.degree, C - 1)
    dropped = w.degree - nvalid
    first = 1 if avast else 0
    cand = np.full((G, C), -1, dtype=np.int64)
    slots = np.full((G, C), -1, dtype=np.int64)
    cand[:, first:first + keep] = nb[:, :keep]
    slots[:, first:first + keep] = np.where(nb[:, :keep] >= 0, slot[:, :keep], -1)
    rows = np.arange(G)[:, None]
    ok = slots >= 0
    heading = np.where(ok, w.nbr_heading[rows, np.maximum(slots, 0)], 0.0)
    elevation = np.where(ok, w.nbr_elevation[rows, np.maximum(slots, 0)], 0.0).astype(np.float32)
    mask = np.arange(C)[None, :] <= nvalid[:, None]
    # one int and one float table, so an observation is two gathers: (cand, slot, stop index / count)
    # and (heading, elevation)
    tables = (np.concatenate([cand, slots, nvalid[:, None]], axis=1), np.concatenate([heading, elevation], axis=1),
              mask, dropped, bool(dropped.any()))
    for t in tables[:4]:
        t.setflags(write=False)
    cache[(C, avast)] = tables
    return tables


class BatchEnv:
    """``reset(seed)`` -> obs; ``step(actions)`` -> (obs, reward, done, finished). ``finished`` lists one
    record per episode that ended in this step: ``{"slot", "instr_id", "trajectory" (viewpoint ids),
    "metrics"}``. A masked or out-of-range action raises (BatchEnv is strict)."""

    def __init__(self, data: DataDir, episodes: str | list[Episode], batch_size: int,
                 config: EnvConfig | None = None, world: World | None = None, vocab=None,
                 autoreset: bool = True):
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
        self.autoreset = autoreset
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
        """Per-episode arrays, and per gold path a table of the distances from every viewpoint of its
        scan to each gold viewpoint: a move's DTW costs and distance to the goal are one gather."""
        w, eps = self.world, self.episodes
        gold = [[w.global_index(e.scan, v) for v in e.path] for e in eps]
        self.R = R = max(len(g) for g in gold)
        self.ep_gold = np.array([g + [g[-1]] * (R - len(g)) for g in gold], dtype=np.int64)
        self.ep_len = np.array([len(g) for g in gold], dtype=np.int64)
        self.ep_start = self.ep_gold[:, 0].copy()
        self.ep_goal = self.ep_gold[np.arange(len(eps)), self.ep_len - 1]
        self.ep_heading = np.array([e.heading for e in eps])
        self.ep_shortest = w.dist(self.ep_start, self.ep_goal)
        paths: dict[tuple, int] = {}
        self.ep_table = np.zeros(len(eps), dtype=np.int64)
        blocks, off = [], 0
        for i, g in enumerate(self.ep_gold.tolist()):
            key = tuple(g)
            if key not in paths:
                s = int(w.vp_scan[g[0]])
                local = w.vp_local[np.asarray(g)]
                blocks.append(np.ascontiguousarray(w.scans[s].distances[:, local]).ravel())
                paths[key] = off - int(w.offset[s]) * R  # indexed by global viewpoint
                off += len(blocks[-1])
            self.ep_table[i] = paths[key]
        self.gold_table = np.concatenate(blocks)
        # the DTW row of the start alone is the prefix sums of its costs: precomputed per episode, with
        # the rest of a slot's start state, so refilling a slot is a few whole-row copies
        start_cost = self.gold_table[(self.ep_table + self.ep_start * R)[:, None] + np.arange(R)]
        self.ep_root_row = np.concatenate([np.full((len(eps), 1), INF), np.cumsum(start_cost, axis=1)], axis=1)
        root_ndtw = np.exp(-self.ep_root_row[np.arange(len(eps)), self.ep_len] / (self.ep_len * M.SUCCESS_DISTANCE))
        # float state columns: heading, tl, goal_dist, min_goal, prev_dist, prev_full, prev_tree
        self.ep_float0 = np.stack([self.ep_heading, np.zeros(len(eps)), self.ep_shortest, self.ep_shortest,
                                   self.ep_shortest, root_ndtw, root_ndtw], axis=1)
        # int state columns: episode, gold table offset, gold length, current viewpoint
        self.ep_int0 = np.stack([np.arange(len(eps)), self.ep_table, self.ep_len, self.ep_start], axis=1)
        if self.vocab is not None:
            self.ep_tokens = self.vocab.encode_batch([e.instruction for e in eps])[0]
        # panoramic candidate tables per viewpoint, already in the action layout (STOP last or first): they
        # depend on the world and the layout only, so they are built once per world (a server starts a
        # one-episode env per request episode)
        (self.pan_int, self.pan_float, self.pan_mask, self.pan_dropped,
         self._pan_can_drop) = _panoramic_tables(self.world, self.C, self.config.candidate_order == "avast")

    def _alloc(self) -> None:
        """Slot state in a few arrays with named column views, so starting an episode in many slots at
        once is a handful of whole-row copies (numpy call overhead dominates at these sizes)."""
        B, N, T, R = self.B, self.N, self.T, self.R
        self.s_ep = np.zeros((B, 4), dtype=np.int64)
        self.ep, self.table, self.glen, self.cur = (self.s_ep[:, i] for i in range(4))
        self.s_f = np.zeros((B, 7))
        (self.heading, self.tl, self.goal_dist, self.min_goal,
         self.prev_dist, self.prev_full, self.prev_tree) = (self.s_f[:, i] for i in range(7))
        self.s_int = np.zeros((B, 6), dtype=np.int64)
        self.steps, self.time, self.t_size, self.ptr, self.traj_len, self.backtracks = (self.s_int[:, i] for i in range(6))
        self._int0 = np.array([0, 0, 1, 0, 1, 0], dtype=np.int64)
        # tree planes: parent, viewpoint, recency, depth
        self.t_int = np.zeros((B, 4, N), dtype=np.int64)
        self.t_parent, self.t_vp, self.t_recency, self.t_depth = (self.t_int[:, i] for i in range(4))
        self._tree0 = np.zeros((4, N), dtype=np.int64)
        self._tree0[:3] = -1
        self._tree0[2, 0] = 0  # the root is stood on at time 0
        self.t_anc = np.zeros((B, N, N), dtype=bool)  # t_anc[b, n, m]: m is a proper ancestor of n
        self.t_cum = np.zeros((B, N))  # length of the tree path from the root to each node
        # t_excl[b, n, k]: neighbour slot k of node n's viewpoint is in n's tree neighbourhood (its parent's
        # or a child's viewpoint): kept as nodes are created, so the tree space's exclusions are one gather
        self.t_excl = np.zeros((B, N, self.world.max_degree), dtype=bool)
        self.traj = np.zeros((B, T), dtype=np.int64)  # node walked at each time step (traj[:, 0] = root)
        self.in_run = np.zeros(B, dtype=bool)
        self.truncated = np.zeros(B, dtype=bool)  # the last step ended the slot's episode without STOP
        self.full_row = np.zeros((R + 1, B))  # transposed: the cumulative minimum runs across the batch
        self.node_row = np.zeros((B, N, R + 1)) if self.config.reward == "tree_ndtw" else None
        self._ar = np.arange(B)
        self._jr = np.arange(R)
        self._cand_slot = np.full((B, self.C), -1, dtype=np.int64)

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
        if self._cursor + n <= len(self._order):
            out = self._order[self._cursor:self._cursor + n]
            self._cursor += n
            return out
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
        self.s_ep[b] = self.ep_int0[ep]
        self.s_f[b] = self.ep_float0[ep]
        self.s_int[b] = self._int0
        self.t_int[b] = self._tree0
        self.t_vp[b, 0] = self.ep_start[ep]
        self.t_anc[b] = False
        self.t_cum[b] = 0.0
        self.t_excl[b] = False
        self.in_run[b] = False
        self.full_row[:, b] = self.ep_root_row[ep].T
        if self.node_row is not None:
            self.node_row[b, 0] = self.ep_root_row[ep]
        if self.config.forced_errors:
            self._force_errors(b)
            self.prev_dist[b] = self.goal_dist[b]
            self.prev_full[b] = self._full_ndtw(b)
            self.prev_tree[b] = self._tree_ndtw(b)

    # --- the move primitive ---------------------------------------------------------------------------
    def _gold_cost(self, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        """(len(b), R) distances from global viewpoints x to each gold viewpoint of slots b."""
        base = self.table[b] + x * self.R
        return self.gold_table[base[:, None] + self._jr]

    def _dtw_step(self, prev: np.ndarray, cost: np.ndarray) -> np.ndarray:
        """The DTW row after appending one viewpoint (with costs ``cost``) to the prediction; rows hold
        D[i, 0..R] with D[0, 0] = 0 (Ilharco et al. 2019)."""
        # new[j] = c[j] + min(best[j], new[j-1]) unrolls to S[j] + min_{i<=j}(best[i] - S[i-1]) with S the
        # prefix sums of c: the sequential recurrence becomes a cumulative minimum (no loop over j).
        new = np.empty_like(prev)
        new[:, 0] = INF
        s = np.cumsum(cost, axis=1)
        best = np.minimum(prev[:, 1:], prev[:, :-1])
        best[:, 1:] -= s[:, :-1]
        new[:, 1:] = s + np.minimum.accumulate(best, axis=1)
        return new

    def _ndtw(self, rows: np.ndarray, b: np.ndarray) -> np.ndarray:
        n = self.glen[b]
        return np.exp(-rows[np.arange(len(b)), n] / (n * M.SUCCESS_DISTANCE))

    def _full_ndtw(self, b: np.ndarray) -> np.ndarray:
        n = self.glen[b]
        return np.exp(-self.full_row[n, b] / (n * M.SUCCESS_DISTANCE))

    def _tree_ndtw(self, b: np.ndarray) -> np.ndarray:
        if self.node_row is None:
            return np.zeros(len(b))
        return self._ndtw(self.node_row[b, self.ptr[b]], b)

    def _advance(self, mv: np.ndarray, x: np.ndarray, slot: np.ndarray | None = None) -> np.ndarray:
        """Move the slots where ``mv`` is True from their viewpoint along an edge to ``x`` (``slot``: x's
        position in the current viewpoint's neighbour row, when known). Works on the whole batch with
        masks rather than on gathered subsets: at these sizes numpy's per-call cost dominates, and a
        masked whole-batch update costs one call where a subset costs a gather and a scatter. Returns True
        where the move went to the pointer's parent (a backtracking step)."""
        w, ar = self.world, self._ar
        cur, p = self.cur, self.ptr
        x = np.where(mv, x, cur)
        if slot is None:
            slot = np.argmax(w.nbr[cur] == x[:, None], axis=1)
        slot = np.maximum(slot, 0)
        length = np.where(mv, w.nbr_len[cur, slot], 0.0)
        self.heading[:] = np.where(mv, w.nbr_heading[cur, slot], self.heading)
        par = self.t_parent[ar, p]
        is_parent = mv & (par >= 0) & (self.t_vp[ar, np.maximum(par, 0)] == x)
        kids = (self.t_parent == p[:, None]) & (self.t_vp == x[:, None])
        child = np.argmax(kids, axis=1)
        is_child = mv & kids[ar, child] & ~is_parent
        new = mv & ~(is_parent | is_child)
        nxt = np.where(is_parent, par, np.where(is_child, child, np.where(new, self.t_size, p)))
        cost = self._gold_cost(ar, x)
        if new.any():
            bn = np.flatnonzero(new)
            pn, n = p[bn], self.t_size[bn]
            self.t_parent[bn, n] = pn
            self.t_vp[bn, n] = x[bn]
            self.t_depth[bn, n] = self.t_depth[bn, pn] + 1
            if self.tree_space:  # only the tree space's candidates and teacher read these
                self.t_anc[bn, n] = self.t_anc[bn, pn]
                self.t_anc[bn, n, pn] = True
                self.t_cum[bn, n] = self.t_cum[bn, pn] + length[bn]
                self.t_excl[bn, pn, slot[bn]] = True
                back = np.argmax(w.nbr[x[bn]] == cur[bn, None], axis=1)
                self.t_excl[bn, n, back] = True
            if self.node_row is not None:
                self.node_row[bn, n] = self._dtw_step(self.node_row[bn, pn], cost[bn])
            self.t_size[bn] = n + 1
        self.time += mv
        self.t_recency[ar, nxt] = self.time  # a slot that stays re-stamps its pointer with the same time
        self.traj[ar, self.traj_len] = nxt  # past the end (not counted) where the slot stays
        self.traj_len += mv
        self.tl += length
        self.full_row[:] = np.where(mv[None, :], _dtw_step_t(self.full_row, cost.T), self.full_row)
        d = cost[ar, self.glen - 1]  # the same distance where the slot stays (x = cur)
        self.goal_dist[:] = d
        np.minimum(self.min_goal, d, out=self.min_goal)
        self.cur[:] = x
        self.ptr[:] = nxt
        return is_parent

    def _walk_up_to(self, mv: np.ndarray, target: np.ndarray) -> None:
        """Transfer the slots ``mv`` up the tree to their ancestor nodes ``target`` (every step walked)."""
        mv = mv & (self.ptr != target)
        while mv.any():
            up = np.maximum(self.t_parent[self._ar, self.ptr], 0)
            self._advance(mv, self.t_vp[self._ar, up])
            mv &= self.ptr != target

    def _force_errors(self, b: np.ndarray) -> None:
        """Tree paper Figs. 1c / 5: k steps off the gold path, each to a neighbour farther from the goal
        (a random one, seeded; the farthest neighbour when none is farther), then with ``forced_return``
        the k reverse steps. They enter the trajectory, the tree and TL, and use no decisions."""
        w, B = self.world, self.B
        goal = self.ep_goal[self.ep]
        walked = []
        for _ in range(self.config.forced_errors):
            cur = self.cur.copy()
            nb = w.nbr[cur]
            dn = np.where(nb >= 0, w.dist(np.maximum(nb, 0), goal[:, None]), -INF)
            farther = (nb >= 0) & (dn > w.dist(cur, goal)[:, None])
            noise = self._rng.random(nb.shape)
            score = np.where(farther, noise + 1.0, np.where(nb >= 0, dn / (1.0 + dn.max(axis=1, keepdims=True)), -INF))
            pick = np.argmax(score, axis=1)
            mv = np.zeros(B, dtype=bool)
            mv[b] = True
            mv &= nb[self._ar, pick] >= 0
            walked.append((mv, cur))
            self._advance(mv, nb[self._ar, pick], pick)
        if self.config.forced_return:
            for mv, back in reversed(walked):
                self._advance(mv, back)
            if self.config.forced_heading == "start":
                self.heading[b] = self.ep_heading[self.ep[b]]

    # --- stepping -------------------------------------------------------------------------------------
    def step(self, actions, noop: np.ndarray | None = None) -> tuple[dict, np.ndarray, np.ndarray, "Finished"]:
        """One decision for every slot. ``noop`` (bool per slot) spends a decision without moving
        (the Gymnasium env's refusal of a masked action); those slots' actions are not checked."""
        a = np.asarray(actions)
        if a.shape != (self.B,) or a.dtype.kind not in "iu":
            raise ValueError(f"actions must be {self.B} integers (one per env), got shape {a.shape} dtype {a.dtype}")
        obs = self.obs
        if noop is not None:
            a = np.where(noop, obs["stop_index"], a)
        if a.min() < 0 or a.max() >= self.C:
            i = int(np.flatnonzero((a < 0) | (a >= self.C))[0])
            raise ValueError(f"action {int(a[i])} of env {i} is outside 0..{self.C - 1}")
        if not obs["action_mask"][self._ar, a].all():
            i = int(np.flatnonzero(~obs["action_mask"][self._ar, a])[0])
            n = int(obs["action_mask"][i].sum())
            raise ValueError(f"action {int(a[i])} of env {i} is masked: valid actions are {n} "
                             f"(0..{n - 1}, STOP = {int(obs['stop_index'][i])})")
        stop = a == obs["stop_index"]
        idle = stop if noop is None else stop | noop
        if noop is not None:
            stop = stop & ~noop
        mv = ~idle
        ar = self._ar
        x = obs["candidates"][ar, a]
        slot = self._cand_slot[ar, a]
        if self.tree_space:
            y = obs["candidate_from_node"][ar, a]
            transfer = mv & (y != self.ptr)
            if transfer.any():
                self.backtracks += transfer
                self._walk_up_to(transfer, y)
        went_back = self._advance(mv, x, slot)
        if not self.tree_space:
            self.backtracks += went_back & ~self.in_run
            self.in_run[:] = went_back | (self.in_run & ~mv)
        self.steps += 1
        reward, done = self._rewards(stop, idle)
        finished = self._finish(np.flatnonzero(done)) if done.any() else Finished.empty()
        self.obs = self._observe()
        return self.obs, reward, done, finished

    def _rewards(self, stop: np.ndarray, idle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ar, cfg = self._ar, self.config
        d = self.goal_dist.copy()
        done = stop | (self.steps >= cfg.max_steps)
        success = d < M.SUCCESS_DISTANCE
        if cfg.reward == "distance":
            step_r, end_r = self.prev_dist - d, success.astype(float)
        else:
            full = self._full_ndtw(ar)
            if cfg.reward == "ndtw":
                step_r, end_r = full - self.prev_full, success + full
            elif cfg.reward == "tree_ndtw":
                tree = self._tree_ndtw(ar)
                step_r, end_r = tree - self.prev_tree, success + tree
                self.prev_tree[:] = tree
            else:  # combined
                step_r = np.where(d < self.prev_dist, 1.0, -1.0) + (full - self.prev_full)
                end_r = np.where(success, 2.0 + 2.0 * full, -2.0)
            self.prev_full[:] = full
        reward = np.where(idle, 0.0, step_r) + np.where(stop, end_r, 0.0)  # truncation: no terminal reward
        self.truncated = done & ~stop
        self.prev_dist[:] = d
        return reward, done

    def _finish(self, b: np.ndarray) -> "Finished":
        """Metrics of the episodes that end now (vectorised), then refill their slots."""
        ep = self.ep[b]
        n = self.traj_len[b]
        raw = {"ne": self.goal_dist[b], "tl": self.tl[b], "min_goal": self.min_goal[b], "ndtw": self._full_ndtw(b),
               "backtracks": self.backtracks[b], "steps": self.steps[b]}
        done = Finished(self, b, ep, raw, self.traj[b, : int(n.max())], self.t_vp[b], n)
        if self.autoreset:
            self._start(b)
        return done

    def blank_instructions(self) -> None:
        """The language ablation: every instruction becomes ``[CLS] [EOS]`` followed by padding."""
        if self.vocab is None:
            raise ValueError("blank_instructions needs an env made with a vocabulary")
        self.ep_tokens[:] = self.vocab.pad_id
        self.ep_tokens[:, 0], self.ep_tokens[:, 1] = self.vocab.cls_id, self.vocab.eos_id
        if self.obs is not None:
            self.obs["instruction"] = self.ep_tokens[self.ep]

    def start_episodes(self, slots, episodes) -> dict:
        """Start the given episodes (indices into ``self.episodes``) in the given slots now."""
        self._start(np.asarray(slots, dtype=np.int64), np.asarray(episodes, dtype=np.int64))
        self.obs = self._observe()
        return self.obs

    # --- observations ---------------------------------------------------------------------------------
    def _observe(self) -> dict:
        if self.tree_space:
            cand, src, slot, n_valid = self._tree_candidates()
            mask = np.arange(self.C)[None, :] <= n_valid[:, None]
            ok = slot >= 0
            ar = self._ar[:, None]
            src_vp = self.t_vp[ar, np.maximum(src, 0)]
            heading = np.where(ok, self.world.nbr_heading[src_vp, np.maximum(slot, 0)], 0.0)
            elevation = np.where(ok, self.world.nbr_elevation[src_vp, np.maximum(slot, 0)], 0.0).astype(np.float32)
        else:
            cur = self.cur
            C = self.C
            ints, floats = self.pan_int[cur], self.pan_float[cur]
            cand, slot, n_valid = ints[:, :C], ints[:, C:2 * C], ints[:, 2 * C]
            if self._pan_can_drop:
                self.dropped_candidates += int(self.pan_dropped[cur].sum())
            mask = self.pan_mask[cur]
            ok = slot >= 0
            src = np.where(ok, self.ptr[:, None], -1)
            heading, elevation = floats[:, :C], floats[:, C:].astype(np.float32)
        self._cand_slot = slot
        rel = heading - self.heading[:, None]  # both in [0, 2pi): wrap the difference to [-pi, pi)
        rel -= (2 * math.pi) * (rel >= math.pi)
        rel += (2 * math.pi) * (rel < -math.pi)
        rel *= ok
        stop_index = np.zeros(self.B, dtype=np.int64) if self.config.candidate_order == "avast" else n_valid
        obs = {
            "episode": self.ep.copy(),
            "viewpoint": self.cur.copy(),
            "heading": self.heading.copy(),
            "start_heading": self.ep_heading[self.ep],
            "candidates": cand,
            "candidate_from_node": src,
            "candidate_heading": rel.astype(np.float32),
            "candidate_elevation": elevation,
            "action_mask": mask,
            "stop_index": stop_index,
            "num_candidates": n_valid + 1,
            "pointer": self.ptr.copy(),
            "tree_size": self.t_size.copy(),
            "tree_parent": self.t_parent.copy(),
            "tree_depth": self.t_depth.copy(),
            "tree_viewpoint": self.t_vp.copy(),
            "steps": self.steps.copy(),
            "history": self.traj.copy(),  # tree node at each time step (valid below history_len)
            "history_len": self.traj_len.copy(),
        }
        if self.vocab is not None:
            obs["instruction"] = self.ep_tokens[self.ep]
        return obs

    def _layout(self, cand: np.ndarray, src: np.ndarray, slot: np.ndarray, valid: np.ndarray):
        """Compact valid candidates (kept in order) into C - 1 action slots plus STOP (last, or first for
        the AVAST order); counts what did not fit (the least recent via-nodes come last, so they drop).
        Compaction is a prefix count and one scatter (no sort)."""
        B, C = self.B, self.C
        pos = np.cumsum(valid, axis=1) - 1
        n_all = pos[:, -1] + 1
        n_valid = np.minimum(n_all, C - 1)
        self.dropped_candidates += int((n_all - n_valid).sum())
        keep = valid & (pos < C - 1)
        rows, cols = np.nonzero(keep)
        first = 1 if self.config.candidate_order == "avast" else 0
        out = np.full((3, B, C), -1, dtype=np.int64)
        out[:, rows, pos[rows, cols] + first] = np.stack([cand[rows, cols], src[rows, cols], slot[rows, cols]])
        return out[0], out[1], out[2], n_valid

    def _tree_candidates(self):
        """Forward moves from the pointer, then from its k most recent ancestors (most recent first)."""
        w, B, N = self.world, self.B, self.N
        ar = self._ar[:, None]
        anc = self.t_anc[self._ar, self.ptr]
        rec = np.where(anc, self.t_recency, -1)
        k = N if self.k is None else self.k
        top = np.argsort(-rec, axis=1, kind="stable")[:, :k]
        top_ok = rec[ar, top] >= 0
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
        excl = self.t_excl[ar, ysafe]  # (B, G, D) in nearest_view slots: the tree neighbourhood of each y
        if self.config.candidate_order == "avast":
            excl = np.take_along_axis(excl, np.maximum(slot, 0), axis=2)
        valid = (nb >= 0) & ~excl & y_ok[:, :, None]
        G = ys.shape[1]
        src = np.broadcast_to(ys[:, :, None], nb.shape)
        flat = lambda a: a.reshape(B, G * w.max_degree)  # noqa: E731
        return self._layout(flat(nb), flat(np.where(valid, src, -1)), flat(np.where(valid, slot, -1)), flat(valid))


    # --- oracles --------------------------------------------------------------------------------------
    def teacher_actions(self, target: np.ndarray | None = None, follow_gold: bool = False) -> np.ndarray:
        """The teacher's action per slot. Panoramic: the next move on a shortest path to the goal.
        Tree: the candidate minimising the remaining walk (tree walk to y, edge y-x, shortest distance
        from x to the goal). STOP at the goal (or at ``target`` when given). With ``follow_gold``, a slot on
        the gold path heads for the gold viewpoint after its position instead (off the path: the goal)."""
        obs, w = self.obs, self.world
        goal = self.ep_goal[self.ep] if target is None else target
        aim = goal
        if follow_gold:
            gold = self.ep_gold[self.ep]
            on = (gold == self.cur[:, None]) & (self._jr[None, :] < self.glen[:, None] - 1)
            j = self.R - 1 - np.argmax(on[:, ::-1], axis=1)  # the latest gold position held
            aim = np.where(on.any(axis=1), gold[self._ar, np.minimum(j + 1, self.R - 1)], goal)
        cand, src = obs["candidates"], obs["candidate_from_node"]
        valid = cand >= 0
        ar, ssafe = self._ar[:, None], np.maximum(src, 0)
        up = self.t_cum[self._ar, self.ptr][:, None] - self.t_cum[ar, ssafe]  # tree walk to y (0 at the pointer)
        edge = w.nbr_len[self.t_vp[ar, ssafe], np.maximum(self._cand_slot, 0)]
        cost = np.where(valid, up + edge + w.dist(np.maximum(cand, 0), aim[:, None]), INF)
        act = np.argmin(cost, axis=1)
        stuck = ~np.isfinite(cost[self._ar, act])  # nothing leads toward the goal: stop here
        return np.where((self.cur == goal) | stuck, obs["stop_index"], act)

    def dagger_actions(self) -> np.ndarray:
        """The DAgger oracle (DAgger paper section 3.3 / 5.4): off the gold path, the shortest get-back path
        to the nearest gold viewpoint (ties: the one nearer the goal), continued along the gold path.
        Panoramic: its next viewpoint. Tree: the candidate x-via-y where y is the last viewpoint of that
        path held by the pointer or an allowed ancestor, and x the viewpoint after it; when no such
        candidate exists, the tree teacher toward the get-back target (the goal when on the path).

        Example (tests/test_env.py, the comb graph): gold a-b-c-d-e; in the tree space the agent walked
        a-b-c-d and then took c1-via-c, so the pointer is at c1 and c's children are d and c1. The get-back
        path is c1-c-d-e; the last of its viewpoints held by the pointer or an allowed ancestor is c, and the
        label would be d-via-c, but d is c's child (outside the candidates: it is in c's tree
        neighbourhood). The fallback is the tree teacher toward c, which picks b1-via-b (walk c1-c-b, the
        edge b-b1, then b1-b-c), the cheapest candidate that leads back toward the gold path."""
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


def _dtw_step_t(prev: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """:meth:`BatchEnv._dtw_step` on transposed rows: ``prev`` (R + 1, B), ``cost`` (R, B)."""
    new = np.empty_like(prev)
    new[0] = INF
    s = np.cumsum(cost, axis=0)
    best = np.minimum(prev[1:], prev[:-1])
    best[1:] -= s[:-1]
    np.minimum.accumulate(best, axis=0, out=best)
    np.add(s, best, out=new[1:])
    return new


class Finished:
    """The episodes that ended in one step, as arrays: ``slots``, ``episodes`` (indices into
    ``env.episodes``), ``metrics`` (name -> (F,) array), ``walks`` (F, T) global viewpoints with ``lengths``.
    ``records()`` gives one dict per episode (instr_id, trajectory ids, metrics as floats; with
    ``full_metrics`` also CLS and the analyses)."""

    __slots__ = ("env", "slots", "episodes", "_raw", "_metrics", "_nodes", "_node_vp", "lengths")

    def __init__(self, env, slots, episodes, raw, nodes, node_vp, lengths):
        self.env, self.slots, self.episodes, self._raw, self._metrics = env, slots, episodes, raw, None
        self._nodes, self._node_vp, self.lengths = nodes, node_vp, lengths

    @property
    def metrics(self) -> dict:
        """Per-episode metric arrays (computed on first use, off the stepping path)."""
        if self._metrics is None:
            r = self._raw
            if not r:
                return {}
            ne, tl = r["ne"], r["tl"]
            sr = (ne < M.SUCCESS_DISTANCE).astype(float)
            short = self.env.ep_shortest[self.episodes]
            longest = np.maximum(short, tl)
            spl = sr * np.where(longest > 0, short / np.where(longest > 0, longest, 1.0), 1.0)
            self._metrics = {"ne": ne, "sr": sr, "osr": (r["min_goal"] < M.SUCCESS_DISTANCE).astype(float),
                             "tl": tl, "spl": spl, "ndtw": r["ndtw"], "sdtw": r["ndtw"] * sr,
                             "backtracks": r["backtracks"], "steps": r["steps"]}
        return self._metrics

    @property
    def walks(self) -> np.ndarray:
        """(F, T) global viewpoints walked (entries past ``lengths`` are padding)."""
        return np.take_along_axis(self._node_vp, self._nodes, axis=1)

    @classmethod
    def empty(cls) -> "Finished":
        z = np.zeros(0, dtype=np.int64)
        return cls(None, z, z, {}, np.zeros((0, 0), dtype=np.int64), np.zeros((0, 1), dtype=np.int64), z)

    def __len__(self) -> int:
        return len(self.slots)

    def records(self) -> list[dict]:
        env, out, walks = self.env, [], self.walks
        for i in range(len(self)):
            walk = walks[i, : self.lengths[i]]
            m = {k: float(v[i]) for k, v in self.metrics.items()}
            m["backtracks"], m["steps"] = int(m["backtracks"]), int(m["steps"])
            e = int(self.episodes[i])
            if env.config.full_metrics:
                w = env.world
                scan = w.scan_of(int(walk[0]))
                gold = w.local(env.ep_gold[e, : env.ep_len[e]]).tolist()
                full = M.episode_record(scan.distances, w.local(walk).tolist(), gold)
                full["backtracks"] = m["backtracks"]  # the env's own count (tree-space transfers)
                m = {**full, "steps": m["steps"]}
            out.append({"slot": int(self.slots[i]), "instr_id": env.episodes[e].instr_id,
                        "trajectory": env.world.ids[walk].tolist(), "metrics": m})
        return out
