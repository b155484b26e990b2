"""BatchEnv and the Gymnasium env on a hand-built graph, with values computed by hand.

The "comb" scan (metres, z = 1.5 everywhere): a spine a(0,0) - b(0,2) - c(0,4) - d(0,6) - e(0,8) along +y,
leaves a1(2,0), b1(2.5,2), c1(2,4), d1(2,6), d2(-2,6), an edge a1-b1 (2.06 m) closing the square a-b-b1-a1,
and q(-2,0) next to a with a long edge q-e (8.25 m). The gold path is a-b-c-d-e (8 m).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import write_world
from vlndist.data import DataDir
from vlndist.env.batch import BatchEnv
from vlndist.env.config import EnvConfig
from vlndist.env.tree import TrajectoryTree

POS = {"a": (0, 0, 1.5), "b": (0, 2, 1.5), "c": (0, 4, 1.5), "d": (0, 6, 1.5), "e": (0, 8, 1.5),
       "a1": (2, 0, 1.5), "b1": (2.5, 2, 1.5), "c1": (2, 4, 1.5), "d1": (2, 6, 1.5), "d2": (-2, 6, 1.5),
       "q": (-2, 0, 1.5)}
EDGES = [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e"), ("a", "a1"), ("b", "b1"), ("c", "c1"), ("d", "d1"),
         ("d", "d2"), ("a1", "b1"), ("a", "q"), ("q", "e")]
GOLD = {"distance": 8.0, "scan": "comb", "path_id": 7, "path": ["a", "b", "c", "d", "e"], "heading": 0.0,
        "instructions": ["walk straight down the hall and stop at the end"]}
QE = math.hypot(2, 8)
A1B1 = math.hypot(0.5, 2)


@pytest.fixture
def comb(tmp_path):
    return DataDir(write_world(tmp_path / "comb", "comb", POS, EDGES, {"val_seen": [GOLD]}))


def make(comb, **kw):
    env = BatchEnv(comb, "val_seen", 1, EnvConfig(**kw))
    env.reset(seed=0)
    return env


def ids(env, arr):
    return [None if v < 0 else str(env.world.ids[v]) for v in np.asarray(arr).tolist()]


def choose(env, target, via=None):
    """The action index of the candidate to viewpoint ``target`` (from viewpoint ``via``)."""
    obs = env.obs
    for i, v in enumerate(obs["candidates"][0].tolist()):
        if v < 0:
            continue
        src = obs["tree_viewpoint"][0, obs["candidate_from_node"][0, i]]
        if env.world.ids[v] == target and (via is None or env.world.ids[src] == via):
            return i
    raise AssertionError(f"no candidate {target} via {via}: {candidate_pairs(env)}")


def candidate_pairs(env):
    obs = env.obs
    out = []
    for i in range(int(obs["num_candidates"][0])):
        if i == obs["stop_index"][0]:
            out.append("STOP")
            continue
        src = obs["tree_viewpoint"][0, obs["candidate_from_node"][0, i]]
        out.append((str(env.world.ids[obs["candidates"][0, i]]), str(env.world.ids[src])))
    return out


def walk(env, *targets):
    rewards = []
    for t in targets:
        via = None
        if isinstance(t, tuple):
            t, via = t
        _, r, done, fin = env.step(np.array([choose(env, t, via)]))
        rewards.append(float(r[0]))
    return rewards


def stop(env):
    return env.step(np.array([int(env.obs["stop_index"][0])]))


@pytest.mark.parametrize("k, expected_via", [(1, ["c"]), (2, ["c", "b"]), ("all", ["c", "b", "a"])])
def test_tree_space_candidates_of_the_abcd_example(comb, k, expected_via):
    env = make(comb, action_space="tree", tree_k=k)
    walk(env, "b", "c", "d")
    pairs = candidate_pairs(env)
    assert pairs[-1] == "STOP"  # nearest_view order puts STOP last
    own = [p for p in pairs[:-1] if p[1] == "d"]
    assert sorted(x for x, _ in own) == ["d1", "d2", "e"]  # c (the plain backtrack) is excluded
    vias = [p for p in pairs[:-1] if p[1] != "d"]
    # most recent ancestor first (c, then b, then a); each one's neighbours outside its tree neighbourhood
    moves = {"c": [("c1", "c")], "b": [("b1", "b")], "a": [("a1", "a"), ("q", "a")]}
    assert [p[1] for p in vias] == [y for y in expected_via for _ in moves[y]]
    assert sorted(vias) == sorted(m for y in expected_via for m in moves[y])


def test_long_range_transfer_walks_every_step(comb):
    env = make(comb, action_space="tree", tree_k="all", full_metrics=True)
    walk(env, "b", "c", "d", ("a1", "a"))
    obs = env.obs
    assert ids(env, [obs["viewpoint"][0]]) == ["a1"]
    assert env.tl[0] == pytest.approx(6 + 6 + 2)  # a-b-c-d, back d-c-b-a, then a-a1
    assert env.backtracks[0] == 1 and env.steps[0] == 4
    assert ids(env, env.t_vp[0, env.traj[0, :env.traj_len[0]]]) == ["a", "b", "c", "d", "c", "b", "a", "a1"]
    # a1 is a new child of the root; b, c, d are a deprecated branch
    assert obs["tree_parent"][0, obs["pointer"][0]] == 0 and obs["tree_size"][0] == 5
    _, _, done, fin = stop(env)
    rec = fin.records()[0]
    assert done[0] and rec["trajectory"] == ["a", "b", "c", "d", "c", "b", "a", "a1"]
    assert rec["metrics"]["tl"] == pytest.approx(14) and rec["metrics"]["backtracks"] == 1


def test_panoramic_tree_backtracks_reactivation_and_two_nodes_per_viewpoint(comb):
    env = make(comb, action_space="panoramic")
    walk(env, "b", "c", "b", "b1", "b", "c")  # c -> b and b1 -> b are two separate backtracks
    assert ids(env, env.t_vp[0, :env.t_size[0]]) == ["a", "b", "c", "b1"]
    assert env.t_parent[0, :4].tolist() == [-1, 0, 1, 1]
    assert env.ptr[0] == 2 and env.backtracks[0] == 2  # c re-entered: the pointer moved, no new node
    env = make(comb, action_space="panoramic")
    walk(env, "b", "b1", "a1", "a")  # the square: a is reached again off another branch
    assert ids(env, env.t_vp[0, :env.t_size[0]]) == ["a", "b", "b1", "a1", "a"]
    assert env.t_depth[0, :5].tolist() == [0, 1, 2, 3, 4] and env.backtracks[0] == 0


def test_batch_tree_agrees_with_trajectory_tree(comb):
    env = BatchEnv(comb, "val_seen", 8, EnvConfig(action_space="panoramic", max_steps=15))
    obs = env.reset(seed=1)
    rng = np.random.default_rng(1)
    trees = [TrajectoryTree(int(v)) for v in obs["viewpoint"]]
    checked = 0
    for _ in range(400):
        n = obs["num_candidates"]
        a = (rng.random(8) * (n - 1)).astype(np.int64)  # moves only (STOP is index n - 1 here)
        stop_now = rng.random(8) < 0.1
        a = np.where(stop_now, obs["stop_index"], a)
        moved_to = obs["candidates"][np.arange(8), a]
        obs, _, done, fin = env.step(a)
        for b in range(8):
            if done[b]:
                trees[b] = TrajectoryTree(int(obs["viewpoint"][b]))
                continue
            if not stop_now[b]:
                trees[b].move(int(moved_to[b]))
            t = trees[b]
            size = int(obs["tree_size"][b])
            assert size == len(t)
            assert obs["tree_parent"][b, :size].tolist() == t.parent.tolist()
            assert obs["tree_viewpoint"][b, :size].tolist() == t.viewpoint.tolist()
            assert obs["pointer"][b] == t.pointer
            checked += 1
    assert checked > 1000


def test_rewards_of_a_short_episode(comb):
    nd = lambda dtw: math.exp(-dtw / 15.0)  # noqa: E731  |R| = 5, threshold 3
    expected_step = {"distance": 2.0, "ndtw": nd(12) - nd(20), "tree_ndtw": nd(12) - nd(20),
                     "combined": 1.0 + nd(12) - nd(20)}
    expected_end = {"distance": 0.0, "ndtw": nd(12), "tree_ndtw": nd(12), "combined": -2.0}
    for reward in expected_step:
        env = make(comb, action_space="panoramic", reward=reward)
        assert walk(env, "b")[0] == pytest.approx(expected_step[reward])
        _, r, done, _ = stop(env)
        assert done[0] and r[0] == pytest.approx(expected_end[reward])
    # a backtrack: tree_ndtw scores the pursuing path a-b, ndtw the full walk a-b-b1-b
    env = make(comb, action_space="panoramic", reward="tree_ndtw")
    r = walk(env, "b", "b1", "b")
    w, s = env.world, comb.scan("comb")
    ref = [s.index[v] for v in "abcde"]
    from vlndist.metrics import ndtw
    path = lambda vs: [s.index[v] for v in vs]  # noqa: E731
    assert r[2] == pytest.approx(ndtw(s.distances, path(["a", "b"]), ref) - ndtw(s.distances, path(["a", "b", "b1"]), ref))
    env = make(comb, action_space="panoramic", reward="ndtw")
    r = walk(env, "b", "b1", "b")
    assert r[2] == pytest.approx(ndtw(s.distances, path(["a", "b", "b1", "b"]), ref) - ndtw(s.distances, path(["a", "b", "b1"]), ref))
    assert w.num_viewpoints == len(POS)


def test_truncation_ends_the_episode_where_it_stands(comb):
    env = make(comb, action_space="panoramic", reward="distance", max_steps=2)
    _, r1, done1, _ = env.step(np.array([choose(env, "b")]))
    assert not done1[0]
    _, r2, done2, fin = env.step(np.array([choose(env, "c")]))
    assert done2[0] and env.truncated[0] and r2[0] == pytest.approx(2.0)  # the move's reward alone (NE 4 m)
    m = fin.records()[0]["metrics"]
    assert m["ne"] == pytest.approx(4.0) and m["sr"] == 0 and m["steps"] == 2
    env = make(comb, action_space="panoramic", reward="distance", max_steps=3)
    walk(env, "b", "c")
    _, r3, done3, fin = env.step(np.array([choose(env, "d")]))
    # NE 2 m < 3: a success where it stands, scored as one, but truncated: no terminal reward (a learner
    # bootstraps from the state's value instead)
    assert done3[0] and env.truncated[0] and r3[0] == pytest.approx(2.0) and fin.records()[0]["metrics"]["sr"] == 1


def test_teacher_and_dagger_labels(comb):
    env = make(comb, action_space="panoramic")
    assert candidate_pairs(env)[env.teacher_actions()[0]][0] == "b"
    walk(env, "q")
    # off the gold path at q: the teacher heads for the goal (q-e is shorter than q-a-...-e),
    # the DAgger oracle gets back to the nearest gold viewpoint, a, first
    assert candidate_pairs(env)[env.teacher_actions()[0]][0] == "e"
    assert candidate_pairs(env)[env.dagger_actions()[0]][0] == "a"
    # tree space: DAgger at q picks b via a (a is the last get-back viewpoint held by an ancestor)
    env = make(comb, action_space="tree", tree_k="all")
    walk(env, "q")
    assert candidate_pairs(env)[env.dagger_actions()[0]] == ("b", "a")
    assert candidate_pairs(env)[env.teacher_actions()[0]] == ("e", "q")
    # fallback: at c1 after a-b-c-d then c1-via-c, the get-back path c1-c-d-e needs d via c, but d is
    # c's child (excluded); the tree teacher toward c picks b1 via b (walk 4 + edge 2.5 + 4.5 to c)
    env = make(comb, action_space="tree", tree_k="all")
    walk(env, "b", "c", "d", ("c1", "c"))
    assert candidate_pairs(env)[env.dagger_actions()[0]] == ("b1", "b")
    # teacher from the start in both spaces follows the gold path and stops at the goal
    for space in ("panoramic", "tree"):
        env = make(comb, action_space=space)
        while True:
            _, _, done, fin = env.step(env.teacher_actions())
            if done[0]:
                m = fin.records()[0]["metrics"]
                assert m["sr"] == 1.0 and m["spl"] == pytest.approx(1.0) and m["tl"] == pytest.approx(8.0)
                break


@pytest.mark.parametrize("back", [True, False])
def test_forced_errors(comb, back):
    env = make(comb, action_space="panoramic", forced_errors=1, forced_return=back)
    first = ids(env, [env.t_vp[0, 1]])[0]
    assert first in ("a1", "q")  # the neighbours of a farther from the goal than a
    walked = ids(env, env.t_vp[0, env.traj[0, :env.traj_len[0]]])
    assert walked == (["a", first, "a"] if back else ["a", first])
    assert env.steps[0] == 0  # forced steps use no decisions
    length = 2.0
    assert env.tl[0] == pytest.approx(2 * length if back else length)
    assert env.ptr[0] == (0 if back else 1)


def test_forced_heading_start_restores_only_the_heading(comb):
    rev = make(comb, action_space="panoramic", forced_errors=1)
    start = make(comb, action_space="panoramic", forced_errors=1, forced_heading="start")
    assert rev.heading[0] != pytest.approx(rev.ep_heading[rev.ep[0]])  # the walk back faces away from the detour
    assert start.heading[0] == pytest.approx(start.ep_heading[start.ep[0]])
    assert rev.cur[0] == start.cur[0] and rev.tl[0] == pytest.approx(start.tl[0]) and rev.steps[0] == start.steps[0] == 0
    with pytest.raises(ValueError, match="forced_heading"):
        make(comb, action_space="panoramic", forced_errors=1, forced_heading="back")
    with pytest.raises(ValueError, match="forced_heading"):
        make(comb, action_space="panoramic", forced_errors=1, forced_return=False, forced_heading="start")


def test_bad_actions_are_named(comb):
    env = make(comb, action_space="panoramic")
    with pytest.raises(ValueError, match="outside 0..13"):
        env.step(np.array([14]))
    with pytest.raises(ValueError, match="action 9 of env 0 is masked"):
        env.step(np.array([9]))
    with pytest.raises(ValueError, match="env option reward='dist' is invalid"):
        EnvConfig(reward="dist")


def test_candidates_beyond_max_candidates_drop_the_least_recent_via_nodes(comb):
    env = make(comb, action_space="tree", tree_k="all", max_candidates=5)
    walk(env, "b", "c", "d")
    before = env.dropped_candidates
    env._observe()  # the same state observed again: count the drops of one observation
    pairs = candidate_pairs(env)
    # d's own three moves and c1-via-c (the most recent ancestor) fit; b1 via b, a1 and q via a drop
    assert sorted(pairs[:3]) == [("d1", "d"), ("d2", "d"), ("e", "d")] and pairs[3] == ("c1", "c")
    assert pairs[4] == "STOP" and env.dropped_candidates - before == 3
