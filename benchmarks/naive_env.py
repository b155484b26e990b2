"""A straightforward (non-vectorised) implementation of the BatchEnv logic, the baseline of
``benchmarks/env_throughput.py``.

One networkx ``DiGraph`` per scan (edges inserted in each viewpoint's ``nearest_view`` order, so a node's
adjacency dict iterates its neighbours in the same order as BatchEnv's candidate tables), the scan's
precomputed all-pairs distance matrix (as Python lists for scalar look-ups; the numpy matrix for
:func:`vlndist.metrics.ndtw`), one plain Python object per episode slot holding a
:class:`vlndist.env.tree.TrajectoryTree`, Python lists for candidates, no numpy in the step.

Semantics follow :class:`vlndist.env.batch.BatchEnv` (``candidate_order="nearest_view"``, no forced errors):

- panoramic: candidates = the current viewpoint's neighbours (at most ``C - 1``), then STOP (last);
- tree: forward moves from the pointer (neighbours outside its tree neighbourhood: parent and children),
  then moves x-via-y from the k most recently visited ancestors y (most recent first, each outside y's
  tree neighbourhood), truncated to ``C - 1`` (the least recent via-nodes drop), then STOP; x-via-y walks
  the tree path up to y (every step walked, in TL and the trajectory) and steps to x, for one decision;
- rewards: ``distance`` (decrease of the distance to the goal; terminal 1 if NE < 3 m else 0) and
  ``tree_ndtw`` (change of the nDTW of the pursuing path root -> pointer; terminal success + that nDTW);
- truncation at ``max_steps`` decisions (ends where it stands), finished slots refilled at once from the
  episode stream (in order, cycling), end-of-episode metrics NE, SR, OSR, TL, SPL, nDTW, SDTW, backtracks.
"""

from __future__ import annotations

import math

import networkx as nx

from vlndist.env.config import EnvConfig
from vlndist.env.tree import PARENT, TrajectoryTree
from vlndist.metrics import SUCCESS_DISTANCE, ndtw

TWO_PI = 2.0 * math.pi


class NaiveScan:
    """A scan as a networkx graph plus its precomputed shortest-path distances."""

    __slots__ = ("name", "graph", "dist", "dist_rows")

    def __init__(self, scan):
        g = nx.DiGraph()
        g.add_nodes_from(range(scan.num_viewpoints))
        ptr, idx = scan.nbr_ptr.tolist(), scan.nbr_idx.tolist()
        length, heading, elev = scan.nbr_len.tolist(), scan.nbr_heading.tolist(), scan.nbr_elevation.tolist()
        for i in range(scan.num_viewpoints):
            for e in range(ptr[i], ptr[i + 1]):  # nearest_view order: the adjacency dict keeps it
                g.add_edge(i, idx[e], length=length[e], heading=heading[e], elevation=elev[e])
        self.name = scan.name
        self.graph = g
        self.dist = scan.distances            # numpy (V, V), for vlndist.metrics.ndtw
        self.dist_rows = scan.distances.tolist()  # the same, for scalar look-ups


class NaiveEpisode:
    """One episode slot: its trajectory tree and scalar state."""

    __slots__ = ("env", "tree", "index", "scan", "gold", "goal", "start_vp", "cur", "heading", "steps",
                 "tl", "goal_dist", "min_goal", "prev_dist", "prev_tree", "backtracks", "in_run", "cands")

    def __init__(self, env: "NaiveEnv"):
        self.env = env
        self.tree = TrajectoryTree(capacity=64)

    def start(self, index: int) -> None:
        env = self.env
        ep = env.episodes[index]
        scan = env.scans[ep.scan]
        self.index, self.scan = index, scan
        self.gold = gold = env.gold[index]
        self.goal = gold[-1]
        self.start_vp = self.cur = gold[0]
        self.heading = ep.heading
        self.tree.reset(gold[0])
        self.steps = 0
        self.tl = 0.0
        self.backtracks = 0
        self.in_run = False
        self.goal_dist = self.min_goal = self.prev_dist = scan.dist_rows[gold[0]][self.goal]
        self.prev_tree = ndtw(scan.dist, [gold[0]], gold) if env.tree_reward else 0.0
        self.cands = self._candidates()

    # --- candidates -----------------------------------------------------------------------------------
    def _candidates(self) -> list[tuple[int, int, dict]]:
        """(x, y node, edge data) per move, in action order (STOP, not listed, comes after them)."""
        env, tree, adj = self.env, self.tree, self.scan.graph.adj
        ptr = tree.pointer
        if not env.tree_space:
            return [(x, ptr, data) for x, data in adj[self.cur].items()][: env.C - 1]
        ancestors = tree.ancestors(ptr)
        ancestors.sort(key=tree.last_visit, reverse=True)
        vias = [ptr] + (ancestors if env.k is None else ancestors[: env.k])
        out = []
        for y in vias:
            excluded = {tree.node_viewpoint(c) for c in tree.children(y)}
            par = tree.parent_of(y)
            if par >= 0:
                excluded.add(tree.node_viewpoint(par))
            for x, data in adj[tree.node_viewpoint(y)].items():
                if x not in excluded:
                    out.append((x, y, data))
        return out[: env.C - 1]

    def observe(self) -> dict:
        """What an agent sees: candidate viewpoints, their via-nodes, headings relative to the agent's,
        elevations, and the number of actions (moves + STOP, STOP last)."""
        h = self.heading
        cands = self.cands
        return {
            "viewpoint": self.cur,
            "candidates": [c[0] for c in cands],
            "candidate_from_node": [c[1] for c in cands],
            "candidate_heading": [(c[2]["heading"] - h + math.pi) % TWO_PI - math.pi for c in cands],
            "candidate_elevation": [c[2]["elevation"] for c in cands],
            "num_candidates": len(cands) + 1,
            "stop_index": len(cands),
            "pointer": self.tree.pointer,
            "tree": self.tree,
            "steps": self.steps,
        }

    # --- moves ----------------------------------------------------------------------------------------
    def _move(self, x: int, data: dict | None = None) -> bool:
        """One edge from the current viewpoint to x; True when it went to the pointer's parent."""
        if data is None:
            data = self.scan.graph.adj[self.cur][x]
        self.tl += data["length"]
        self.heading = data["heading"]
        kind = self.tree.move(x)
        self.cur = x
        d = self.scan.dist_rows[x][self.goal]
        self.goal_dist = d
        if d < self.min_goal:
            self.min_goal = d
        return kind == PARENT

    def step(self, action: int) -> tuple[float, bool, dict | None]:
        env, tree = self.env, self.tree
        n = len(self.cands)
        if not 0 <= action <= n:
            raise ValueError(f"action {action} is masked: valid actions are 0..{n} (STOP = {n})")
        stop = action == n
        if not stop:
            x, y, data = self.cands[action]
            if env.tree_space:
                if y != tree.pointer:
                    self.backtracks += 1
                    while tree.pointer != y:
                        self._move(tree.node_viewpoint(tree.parent_of(tree.pointer)))
                self._move(x, data)
            else:
                went_back = self._move(x, data)
                if went_back and not self.in_run:
                    self.backtracks += 1
                self.in_run = went_back
        self.steps += 1
        d = self.goal_dist
        done = stop or self.steps >= env.max_steps
        success = d < SUCCESS_DISTANCE
        if env.tree_reward:
            nd = self.prev_tree if stop else ndtw(self.scan.dist, tree.pursuing_viewpoints(), self.gold)
            reward = 0.0 if stop else nd - self.prev_tree
            if done:
                reward += success + nd
            self.prev_tree = nd
        else:
            reward = 0.0 if stop else self.prev_dist - d
            if done:
                reward += 1.0 if success else 0.0
        self.prev_dist = d
        if done:
            return reward, True, self._metrics(success)
        self.cands = self._candidates()
        return reward, False, None

    def _metrics(self, success: bool) -> dict:
        scan = self.scan
        walk = self.tree.trajectory()
        sr = 1.0 if success else 0.0
        short = scan.dist_rows[self.start_vp][self.goal]
        longest = max(short, self.tl)
        spl = sr * (short / longest if longest > 0 else 1.0)
        nd = ndtw(scan.dist, walk, self.gold)
        return {"instr_id": self.env.episodes[self.index].instr_id, "scan": scan.name, "trajectory": walk,
                "metrics": {"ne": self.goal_dist, "sr": sr, "osr": float(self.min_goal < SUCCESS_DISTANCE),
                            "tl": self.tl, "spl": spl, "ndtw": nd, "sdtw": nd * sr,
                            "backtracks": self.backtracks, "steps": self.steps}}


class NaiveEnv:
    """``scans``: NaiveScan per scan name, to share the graphs between envs (built when missing).
    ``reset(seed)`` -> list of per-slot obs; ``step(actions)`` -> (obs, rewards, dones, finished) as Python
    lists (``finished``: one record per episode that ended, ``{"slot", "instr_id", "scan", "trajectory"
    (viewpoint indices local to the scan), "metrics"}``); finished slots are refilled at once."""

    def __init__(self, data, split: str, batch_size: int, config: EnvConfig | None = None,
                 scans: dict[str, NaiveScan] | None = None):
        config = config or EnvConfig()
        if config.candidate_order != "nearest_view" or config.forced_errors or config.shuffle:
            raise ValueError("the naive env implements candidate_order='nearest_view', no forced errors, no shuffle")
        if config.reward not in ("distance", "tree_ndtw"):
            raise ValueError("the naive env implements the 'distance' and 'tree_ndtw' rewards")
        self.config = config
        self.B, self.C = batch_size, config.candidates
        self.tree_space = config.action_space == "tree"
        self.k = None if config.tree_k == "all" else int(config.tree_k)
        self.max_steps = config.max_steps
        self.tree_reward = config.reward == "tree_ndtw"
        self.episodes = data.episodes(split)
        names = sorted({e.scan for e in self.episodes})
        self.scans = {n: scans[n] if scans and n in scans else NaiveScan(data.scan(n)) for n in names}
        self.gold = [[data.scan(e.scan).vp_index(v) for v in e.path] for e in self.episodes]
        self.slots = [NaiveEpisode(self) for _ in range(batch_size)]
        self.cursor = 0

    def _next_episode(self) -> int:
        if self.cursor >= len(self.episodes):
            self.cursor = 0
        i = self.cursor
        self.cursor += 1
        return i

    def reset(self, seed: int | None = None) -> list[dict]:
        self.cursor = 0
        for slot in self.slots:
            slot.start(self._next_episode())
        return [slot.observe() for slot in self.slots]

    def step(self, actions) -> tuple[list[dict], list[float], list[bool], list[dict]]:
        if len(actions) != self.B:
            raise ValueError(f"expected {self.B} actions, got {len(actions)}")
        obs, rewards, dones, finished = [], [], [], []
        for i, slot in enumerate(self.slots):
            r, done, record = slot.step(actions[i])
            if done:
                record["slot"] = i
                finished.append(record)
                slot.start(self._next_episode())
            rewards.append(r)
            dones.append(done)
            obs.append(slot.observe())
        return obs, rewards, dones, finished
