"""Tree-structured trajectory (tree paper, "Tree-Structured Trajectory Encoding for VLN",
section "Tree-Structured Trajectory"; pursuing path from section "Tree-nDTW Reward").

Construction rules (section "Tree-Structured Trajectory"):

* The root ``N_0`` (node 0, depth 0) records the start viewpoint ``P_0``; a pointer tracks the node
  of the agent's current position.
* At a move from the pointer node ``N`` to viewpoint ``P``, let ``N_tree(N)`` be N's parent and
  children.  If ``P`` is the viewpoint of a node in ``N_tree(N)``, no node is created and only the
  pointer moves to that node ("parent" or "child" move).  Otherwise a new child of ``N`` with
  depth ``N.depth + 1`` is created for ``P`` and the pointer moves to it ("new").  Hence one
  viewpoint can own several nodes (e.g. reaching it again along another branch).
* Every node keeps the list of timestamps (step indices; the start is step 0) at which the agent
  stood on it, so the full trajectory can be recovered ("If we also care about the full
  trajectory, we could associate each node with a list to record all timestamps").

Deprecated branches (section "Tree-Structured Trajectory", "Discussion" and footnote 2): stepping
back leaves a deprecated branch, which "could be re-activated if the agent re-enters the
associated nodes".  Precise reading used here:

    a node is *deprecated* iff it is not on the current pursuing path, i.e. it is not the pointer
    and not an ancestor of the pointer.

So the status is a pure function of the tree and the pointer: nodes left behind by a "parent"
move become deprecated, and re-entering a node by a "child" move re-activates it (and its
ancestors, which are on the path anyway); the rest of a re-entered branch below the new pointer
stays deprecated until it is re-entered as well.  The *current pursuing path* (section "Tree-nDTW
Reward") is the tree path root -> pointer.

Extension beyond the paper: ``move`` to the pointer's own viewpoint (a turn in place, as in
results trajectories that repeat a viewpoint) returns ``"stay"``: the pointer is unchanged and
only the timestamp is recorded, so ``trajectory()`` reproduces the input sequence exactly.

Invariant (follows from the rules): the viewpoints of a node, its parent and its children are
pairwise distinct, so a move to a viewpoint resolves to at most one tree neighbour.

Performance: plain Python lists preallocated to ``capacity`` nodes (grown by doubling), per-node
children/timestamp lists reused across ``reset``; a move is a few list operations (no numpy).
Viewpoints are ints (graph indices); nothing here knows about scans.
"""

from __future__ import annotations

import numpy as np

NEW = "new"
PARENT = "parent"
CHILD = "child"
STAY = "stay"


class TrajectoryTree:
    """The trajectory tree of one episode, kept by the environment.

    ``tree = TrajectoryTree(start_viewpoint)``; ``tree.move(vp)`` at every step;
    ``tree.reset(start_viewpoint)`` at the next episode (storage is reused).
    """

    __slots__ = ("_parent", "_depth", "_vp", "_children", "_child_vps", "_times", "_log",
                 "_cap", "_n", "pointer")

    def __init__(self, start_viewpoint: int | None = None, capacity: int = 64):
        capacity = max(1, int(capacity))
        self._cap = capacity
        self._parent = [-1] * capacity
        self._depth = [0] * capacity
        self._vp = [0] * capacity
        self._children = [[] for _ in range(capacity)]   # child node ids
        self._child_vps = [[] for _ in range(capacity)]  # their viewpoints (parallel list)
        self._times = [[] for _ in range(capacity)]      # timestamps the agent stood on the node
        self._log: list[int] = []                        # node at each timestamp
        self._n = 0
        self.pointer = 0
        if start_viewpoint is not None:
            self.reset(start_viewpoint)

    # ------------------------------------------------------------------ building
    def reset(self, start_viewpoint: int) -> None:
        """Start a new episode at ``start_viewpoint`` (root node 0, time 0), reusing storage."""
        children, child_vps, times = self._children, self._child_vps, self._times
        for i in range(self._n):
            children[i].clear()
            child_vps[i].clear()
            times[i].clear()
        self._log.clear()
        self._n = 1
        self._parent[0] = -1
        self._depth[0] = 0
        self._vp[0] = int(start_viewpoint)
        times[0].append(0)
        self._log.append(0)
        self.pointer = 0

    def _grow(self) -> None:
        extra = self._cap
        self._parent.extend([-1] * extra)
        self._depth.extend([0] * extra)
        self._vp.extend([0] * extra)
        self._children.extend([] for _ in range(extra))
        self._child_vps.extend([] for _ in range(extra))
        self._times.extend([] for _ in range(extra))
        self._cap += extra

    def move(self, viewpoint: int) -> str:
        """Move the agent to ``viewpoint``; return ``"new"``, ``"parent"``, ``"child"`` (or ``"stay"``).

        "parent"/"child": the viewpoint is that of the pointer's parent / an existing child: only the
        pointer moves.  "new": a child of the pointer is created for it (depth + 1).  "stay": the
        viewpoint is the pointer's own (turn in place), nothing but the timestamp is recorded.
        """
        if self._n == 0:
            raise RuntimeError("TrajectoryTree.move before reset(start_viewpoint)")
        ptr = self.pointer
        log = self._log
        t = len(log)
        vps = self._vp
        if viewpoint == vps[ptr]:
            self._times[ptr].append(t)
            log.append(ptr)
            return STAY
        par = self._parent[ptr]
        if par >= 0 and vps[par] == viewpoint:
            self.pointer = par
            self._times[par].append(t)
            log.append(par)
            return PARENT
        cv = self._child_vps[ptr]
        if viewpoint in cv:
            node = self._children[ptr][cv.index(viewpoint)]
            self.pointer = node
            self._times[node].append(t)
            log.append(node)
            return CHILD
        node = self._n
        if node == self._cap:
            self._grow()
            vps = self._vp
        self._n = node + 1
        self._parent[node] = ptr
        self._depth[node] = self._depth[ptr] + 1
        vp = int(viewpoint)
        vps[node] = vp
        self._children[ptr].append(node)
        cv.append(vp)
        self._times[node].append(t)
        log.append(node)
        self.pointer = node
        return NEW

    def classify(self, viewpoint: int) -> str:
        """The kind ``move(viewpoint)`` would return, without moving."""
        if self._n == 0:
            raise RuntimeError("TrajectoryTree.classify before reset(start_viewpoint)")
        ptr = self.pointer
        vps = self._vp
        if viewpoint == vps[ptr]:
            return STAY
        par = self._parent[ptr]
        if par >= 0 and vps[par] == viewpoint:
            return PARENT
        if viewpoint in self._child_vps[ptr]:
            return CHILD
        return NEW

    def goto(self, node: int) -> list[str]:
        """Walk the pointer to ``node`` along the tree (``path_between(pointer, node)``), one ``move``
        per edge (each recorded with its own timestamp); returns the move kinds.

        This is how a tree-space "x via y" transfer (tree paper, "Tree-based Action Space") is
        executed: ``goto(y)`` (a run of "parent" moves, possibly followed by "child" moves),
        then ``move(x)``.
        """
        kinds = []
        vps = self._vp
        for n in self.path_between(self.pointer, node)[1:]:
            kinds.append(self.move(vps[n]))
        return kinds

    # ------------------------------------------------------------------ queries
    def __len__(self) -> int:
        return self._n

    @property
    def num_nodes(self) -> int:
        return self._n

    @property
    def t(self) -> int:
        """Current timestamp (number of moves since reset)."""
        return len(self._log) - 1

    @property
    def current_viewpoint(self) -> int:
        return self._vp[self.pointer]

    def _check(self, node: int) -> int:
        if not 0 <= node < self._n:
            raise IndexError(f"node {node} not in tree of {self._n} nodes")
        return node

    def node_viewpoint(self, node: int) -> int:
        return self._vp[self._check(node)]

    def parent_of(self, node: int) -> int:
        """Parent node id (-1 for the root)."""
        return self._parent[self._check(node)]

    def depth_of(self, node: int) -> int:
        return self._depth[self._check(node)]

    def children(self, node: int) -> list[int]:
        """Child node ids in creation order (a copy)."""
        return list(self._children[self._check(node)])

    def times(self, node: int) -> list[int]:
        """Timestamps at which the agent stood on ``node`` (ascending, a copy)."""
        return list(self._times[self._check(node)])

    def last_visit(self, node: int) -> int:
        """Recency: the last timestamp at which the agent stood on ``node``."""
        return self._times[self._check(node)][-1]

    def nodes_of(self, viewpoint: int) -> list[int]:
        """All nodes owned by ``viewpoint`` (ascending ids)."""
        vps = self._vp
        return [i for i in range(self._n) if vps[i] == viewpoint]

    def ancestors(self, node: int) -> list[int]:
        """Proper ancestors of ``node``, nearest first: ``[parent, grandparent, ..., root]``."""
        par = self._parent
        out = []
        n = par[self._check(node)]
        while n >= 0:
            out.append(n)
            n = par[n]
        return out

    def is_ancestor(self, a: int, b: int) -> bool:
        """True iff ``a`` is ``b`` or an ancestor of ``b``."""
        self._check(a)
        self._check(b)
        da = self._depth[a]
        par, depth = self._parent, self._depth
        while depth[b] > da:
            b = par[b]
        return a == b

    def pursuing_path(self, viewpoints: bool = False) -> list[int]:
        """Current pursuing path root -> pointer (tree paper, "Tree-nDTW Reward"), as node ids or,
        with ``viewpoints=True``, as their viewpoints."""
        par = self._parent
        out = []
        n = self.pointer
        while n >= 0:
            out.append(n)
            n = par[n]
        out.reverse()
        if viewpoints:
            vps = self._vp
            return [vps[i] for i in out]
        return out

    def pursuing_viewpoints(self) -> list[int]:
        return self.pursuing_path(viewpoints=True)

    def deprecated(self, node: int) -> bool:
        """True iff ``node`` is not on the current pursuing path root -> pointer."""
        return not self.is_ancestor(node, self.pointer)

    def deprecated_mask(self) -> np.ndarray:
        """Boolean array (num_nodes,): True where the node is deprecated (off root -> pointer)."""
        mask = np.ones(self._n, dtype=bool)
        mask[self.pursuing_path()] = False
        return mask

    def lca(self, a: int, b: int) -> int:
        """Lowest common ancestor of ``a`` and ``b``."""
        self._check(a)
        self._check(b)
        par, depth = self._parent, self._depth
        while depth[a] > depth[b]:
            a = par[a]
        while depth[b] > depth[a]:
            b = par[b]
        while a != b:
            a = par[a]
            b = par[b]
        return a

    def path_between(self, a: int, b: int) -> list[int]:
        """Tree walk from ``a`` to ``b`` via their lowest common ancestor, both ends included."""
        self._check(a)
        self._check(b)
        par, depth = self._parent, self._depth
        up, down = [], []
        while depth[a] > depth[b]:
            up.append(a)
            a = par[a]
        while depth[b] > depth[a]:
            down.append(b)
            b = par[b]
        while a != b:
            up.append(a)
            down.append(b)
            a = par[a]
            b = par[b]
        up.append(a)
        down.reverse()
        return up + down

    def node_trajectory(self) -> list[int]:
        """Node occupied at each timestamp 0..t."""
        return list(self._log)

    def trajectory(self) -> list[int]:
        """Full trajectory: the viewpoint at each timestamp 0..t (recovered from the nodes'
        timestamps, as the paper describes)."""
        vps = self._vp
        return [vps[n] for n in self._log]

    # ------------------------------------------------------------------ export
    @property
    def parent(self) -> np.ndarray:
        """int64 (num_nodes,): parent node id, -1 for the root."""
        return np.array(self._parent[: self._n], dtype=np.int64)

    @property
    def depth(self) -> np.ndarray:
        """int64 (num_nodes,): node depth (root 0)."""
        return np.array(self._depth[: self._n], dtype=np.int64)

    @property
    def viewpoint(self) -> np.ndarray:
        """int64 (num_nodes,): viewpoint (graph index) of each node."""
        return np.array(self._vp[: self._n], dtype=np.int64)

    @property
    def recency(self) -> np.ndarray:
        """int64 (num_nodes,): last timestamp the agent stood on each node (see ``last_visit``)."""
        times = self._times
        return np.array([times[i][-1] for i in range(self._n)], dtype=np.int64)

    def __repr__(self) -> str:
        return f"TrajectoryTree(nodes={self._n}, t={self.t}, pointer={self.pointer})"
