"""Tests for vlndist.env.tree.TrajectoryTree (tree paper, "Tree-Structured Trajectory")."""

import numpy as np
import pytest

from vlndist.env.tree import CHILD, NEW, PARENT, STAY, TrajectoryTree


def build(seq):
    t = TrajectoryTree(seq[0])
    kinds = [t.move(v) for v in seq[1:]]
    return t, kinds


def test_moves_and_arrays():
    t, kinds = build([10, 11, 12, 11, 12, 13])
    assert kinds == [NEW, NEW, PARENT, CHILD, NEW]
    assert len(t) == 4
    assert t.parent.tolist() == [-1, 0, 1, 2]
    assert t.depth.tolist() == [0, 1, 2, 3]
    assert t.viewpoint.tolist() == [10, 11, 12, 13]
    assert t.parent.dtype == np.int64
    assert t.pointer == 3 and t.current_viewpoint == 13
    assert t.t == 5


def test_branching_creates_sibling():
    # 0 -> 1 -> 2, back to 1, then 3 is a new child of node 1 (a second branch)
    t, kinds = build([0, 1, 2, 1, 3])
    assert kinds == [NEW, NEW, PARENT, NEW]
    assert t.parent.tolist() == [-1, 0, 1, 1]
    assert t.depth.tolist() == [0, 1, 2, 2]
    assert t.children(1) == [2, 3]
    assert t.pursuing_path() == [0, 1, 3]
    assert t.pursuing_path(viewpoints=True) == [0, 1, 3]


def test_backtrack_deprecates_and_reentry_reactivates():
    t, _ = build([10, 11, 12, 11])
    assert t.deprecated(2) and not t.deprecated(1) and not t.deprecated(0)
    assert t.deprecated_mask().tolist() == [False, False, True]
    t.move(10)
    assert t.deprecated_mask().tolist() == [False, True, True]
    assert t.move(11) == CHILD  # re-enter node 1: re-activated, node 2 still deprecated
    assert t.deprecated_mask().tolist() == [False, False, True]
    assert t.move(12) == CHILD
    assert t.deprecated_mask().tolist() == [False, False, False]
    assert len(t) == 3  # no node created by re-entering


def test_viewpoint_owning_two_nodes():
    # a graph cycle 10-11-12-10: from node of 12 (parent vp 11), 10 is neither parent nor child
    t, kinds = build([10, 11, 12, 10])
    assert kinds == [NEW, NEW, NEW]
    assert t.nodes_of(10) == [0, 3]
    assert t.depth_of(3) == 3
    assert t.pursuing_path(viewpoints=True) == [10, 11, 12, 10]
    # the same viewpoint reached on two branches
    t2, _ = build([0, 1, 2, 1, 0, 3, 2])
    assert t2.nodes_of(2) == [2, 4]
    assert t2.parent_of(4) == 3


def test_trajectory_recovery_with_stays():
    seq = [5, 5, 6, 7, 7, 6, 8, 6, 5, 9]
    t, kinds = build(seq)
    assert kinds[0] == STAY and kinds[3] == STAY
    assert t.trajectory() == seq
    # the per-node timestamp lists partition 0..T and reproduce the trajectory
    pairs = sorted((tm, t.node_viewpoint(n)) for n in range(len(t)) for tm in t.times(n))
    assert [tm for tm, _ in pairs] == list(range(len(seq)))
    assert [vp for _, vp in pairs] == seq
    assert t.times(0) == [0, 1, 8]
    assert len(t.node_trajectory()) == len(seq)


def test_path_between_lca_ancestors():
    # nodes: 0(vp0) -> 1(vp1) -> 2(vp2); back to 1; 3(vp3) child of 1; 4(vp4) child of 3
    t, _ = build([0, 1, 2, 1, 3, 4])
    assert t.parent.tolist() == [-1, 0, 1, 1, 3]
    assert t.lca(2, 4) == 1
    assert t.path_between(2, 4) == [2, 1, 3, 4]
    assert t.path_between(4, 2) == [4, 3, 1, 2]
    assert t.path_between(4, 0) == [4, 3, 1, 0]
    assert t.path_between(0, 2) == [0, 1, 2]
    assert t.path_between(2, 2) == [2]
    assert t.ancestors(4) == [3, 1, 0]
    assert t.ancestors(0) == []
    assert t.is_ancestor(1, 4) and t.is_ancestor(4, 4) and not t.is_ancestor(2, 4)
    with pytest.raises(IndexError):
        t.path_between(0, 9)


def test_goto_tree_transfer():
    t, _ = build([0, 1, 2, 1, 3, 4])
    kinds = t.goto(2)  # 4 -> 3 -> 1 (parent run) -> 2 (re-enter)
    assert kinds == [PARENT, PARENT, CHILD]
    assert t.pointer == 2
    assert t.trajectory() == [0, 1, 2, 1, 3, 4, 3, 1, 2]
    assert t.deprecated_mask().tolist() == [False, False, False, True, True]


def test_recency():
    t, _ = build([0, 1, 2, 1, 3])
    assert t.last_visit(0) == 0
    assert t.last_visit(1) == 3
    assert t.last_visit(2) == 2
    assert t.last_visit(3) == 4
    assert t.recency.tolist() == [0, 3, 2, 4]


def test_classify_does_not_move():
    t, _ = build([0, 1, 2, 1])
    assert t.classify(0) == PARENT
    assert t.classify(2) == CHILD
    assert t.classify(1) == STAY
    assert t.classify(7) == NEW
    assert t.pointer == 1 and len(t) == 3 and t.t == 3


def test_reset_reuses_storage_and_clears_state():
    t = TrajectoryTree(0, capacity=4)
    for v in [1, 2, 3, 4, 5, 6, 7, 8]:
        t.move(v)
    parent_list, times_list, cap = t._parent, t._times, t._cap
    assert cap >= 9
    t.reset(0)
    assert t._parent is parent_list and t._times is times_list and t._cap == cap
    assert len(t) == 1 and t.pointer == 0 and t.t == 0
    assert t.children(0) == [] and t.times(0) == [0]
    assert t.trajectory() == [0]
    # no stale child from the previous episode: vp 1 is new again
    assert t.move(1) == NEW
    assert t.times(1) == [1]
    t.reset(42)
    assert t.viewpoint.tolist() == [42]


def test_growth_beyond_capacity_and_numpy_viewpoints():
    t = TrajectoryTree(np.int64(0), capacity=2)
    for v in np.arange(1, 101):
        assert t.move(v) == NEW
    assert len(t) == 101
    assert t.depth.tolist() == list(range(101))
    assert type(t.node_viewpoint(50)) is int
    assert t.move(99) == PARENT


def test_move_before_reset_raises():
    t = TrajectoryTree()
    with pytest.raises(RuntimeError):
        t.move(3)
