"""Tests for vlndist.metrics: published reference values and hand-computed cases."""

import math

import networkx as nx
import numpy as np
import pytest

from vlndist import metrics as M
from vlndist.eval.report import format_table


def dist_matrix(g, nodes):
    ix = {n: i for i, n in enumerate(nodes)}
    d = np.full((len(nodes), len(nodes)), np.inf)
    for a, lengths in nx.all_pairs_dijkstra_path_length(g):
        for b, v in lengths.items():
            d[ix[a], ix[b]] = v
    return d, ix


# --------------------------------------------------------------------------- reference values
@pytest.fixture(scope="module")
def grid():
    # networkx.grid_graph([3, 4]): node (x, y) with x in 0..3 (4 values), y in 0..2 (3 values)
    g = nx.grid_graph([3, 4])
    nodes = sorted(g.nodes())
    assert {n[0] for n in nodes} == {0, 1, 2, 3} and {n[1] for n in nodes} == {0, 1, 2}
    d, ix = dist_matrix(g, nodes)
    return d, (lambda path: [ix[n] for n in path])


def test_reference_dtw_ndtw(grid):
    d, P = grid
    pred = P([(0, 0), (1, 0), (2, 0), (3, 0)])
    ref = P([(0, 0), (1, 0), (2, 1), (3, 2)])
    assert M.dtw(d, pred, ref) == pytest.approx(3.0, abs=1e-8)
    assert M.ndtw(d, pred, ref) == pytest.approx(0.7788007831, abs=1e-8)


def test_reference_cls(grid):
    d, P = grid
    R = P([(0, 0), (1, 0), (1, 1), (2, 1), (2, 2), (3, 2)])
    assert M.cls(d, R, R) == pytest.approx(1.0, abs=1e-8)
    p1 = P([(0, 0), (0, 1), (1, 1), (2, 1), (3, 1), (3, 2)])
    assert M.cls(d, p1, R) == pytest.approx(0.8199491513, abs=1e-8)
    p2 = P([(0, 1), (1, 1), (2, 1), (3, 1)])
    assert M.cls(d, p2, R) == pytest.approx(0.6435694621, abs=1e-8)
    # roles swapped (the r4r doctest's value): pins the (pred, ref) argument order
    assert M.cls(d, R, p2) == pytest.approx(0.4419719610, abs=1e-8)


# --------------------------------------------------------------------------- hand-built graph
@pytest.fixture(scope="module")
def wg():
    """0 -2- 1 -2- 2 -2- 3 -3- 6, spur 1 -1- 4; separate component 5 -1- 7."""
    g = nx.Graph()
    g.add_weighted_edges_from([(0, 1, 2.0), (1, 2, 2.0), (2, 3, 2.0), (1, 4, 1.0), (3, 6, 3.0),
                               (5, 7, 1.0)])
    d, _ = dist_matrix(g, list(range(8)))
    return d


def test_is_success_is_strict():
    assert M.SUCCESS_DISTANCE == 3.0
    assert M.is_success(2.999)
    assert not M.is_success(3.0)
    assert not M.is_success(math.inf)


def test_path_length(wg):
    assert M.path_length(wg, [0, 1, 2, 3]) == 6.0
    assert M.path_length(wg, [0, 0, 1, 1, 2, 3, 3]) == 6.0
    assert M.path_length(wg, [0, 1, 4, 1]) == 4.0
    assert M.path_length(wg, [3]) == 0.0


def test_episode_metrics_keys_and_perfect(wg):
    m = M.episode_metrics(wg, [0, 1, 2, 3], [0, 1, 2, 3])
    assert set(m) == {"ne", "sr", "osr", "tl", "spl", "ndtw", "sdtw", "cls"}
    assert all(type(v) is float for v in m.values())
    assert m == pytest.approx(dict(ne=0.0, sr=1.0, osr=1.0, tl=6.0, spl=1.0, ndtw=1.0, sdtw=1.0,
                                   cls=1.0))


def test_detour(wg):
    m = M.episode_metrics(wg, [0, 1, 4, 1, 2, 3], [0, 1, 2, 3])
    assert m["tl"] == pytest.approx(8.0)
    assert m["spl"] == pytest.approx(6.0 / 8.0)
    assert m["sr"] == 1.0 and m["ne"] == 0.0


def test_stop_short_within_radius(wg):
    m = M.episode_metrics(wg, [0, 1, 2], [0, 1, 2, 3])
    assert m["ne"] == 2.0 and m["sr"] == 1.0
    assert m["tl"] == 4.0
    assert m["spl"] == pytest.approx(1.0)  # 6 / max(6, 4)


def test_stop_at_exactly_three_metres_fails(wg):
    m = M.episode_metrics(wg, [0, 1, 2, 3, 6], [0, 1, 2, 3])
    assert m["ne"] == 3.0
    assert m["sr"] == 0.0 and m["spl"] == 0.0 and m["sdtw"] == 0.0
    assert m["osr"] == 1.0  # passed through the goal
    assert m["tl"] == 9.0
    assert m["ndtw"] > 0.0


def test_oracle_success(wg):
    m = M.episode_metrics(wg, [0, 1, 2, 1], [0, 1, 2, 3])
    assert m["ne"] == 4.0 and m["sr"] == 0.0 and m["osr"] == 1.0  # node 2 is 2 m from goal
    m = M.episode_metrics(wg, [0, 1, 4], [0, 1, 2, 3])
    assert m["ne"] == 5.0 and m["osr"] == 0.0  # closest: node 1 at 4 m


def test_unreachable_goal(wg):
    m = M.episode_metrics(wg, [0, 1], [5, 7])
    assert m["ne"] == math.inf
    assert m["sr"] == 0.0 and m["osr"] == 0.0 and m["spl"] == 0.0
    assert m["ndtw"] == 0.0 and m["sdtw"] == 0.0 and m["cls"] == 0.0
    assert m["tl"] == 2.0
    # goal unreachable from the start (L = inf), both SPL options
    for opt in ("shortest", "gold"):
        m = M.episode_metrics(wg, [0, 1], [0, 5], spl_length=opt)
        assert m["ne"] == math.inf and m["spl"] == 0.0 and m["cls"] == 0.0


def test_zero_length_episode(wg):
    m = M.episode_metrics(wg, [2], [2])
    assert m == pytest.approx(dict(ne=0.0, sr=1.0, osr=1.0, tl=0.0, spl=1.0, ndtw=1.0, sdtw=1.0,
                                   cls=1.0))
    m = M.episode_metrics(wg, [2, 1, 2], [2])  # success but L = 0 < TL = 4
    assert m["sr"] == 1.0 and m["tl"] == 4.0 and m["spl"] == 0.0


def test_spl_gold_option():
    g = nx.Graph()
    g.add_weighted_edges_from([(0, 1, 1.0), (1, 2, 1.0), (0, 2, 1.5)])
    d, _ = dist_matrix(g, [0, 1, 2])
    ref = [0, 1, 2]  # gold length 2, shortest 1.5
    cases = {(0, 1, 2): (0.75, 1.0), (0, 2): (1.0, 1.0), (0, 1, 0, 2): (1.5 / 3.5, 2.0 / 3.5)}
    for pred, (short, gold) in cases.items():
        assert M.episode_metrics(d, pred, ref)["spl"] == pytest.approx(short)
        assert M.episode_metrics(d, pred, ref, spl_length="gold")["spl"] == pytest.approx(gold)
    with pytest.raises(ValueError):
        M.episode_metrics(d, ref, ref, spl_length="bogus")


# --------------------------------------------------------------------------- analyses
@pytest.fixture(scope="module")
def tg():
    """Unit graph: gold 0-1-2-3; spur 1-4-5; spur 2-6; bypass 1-7-2."""
    g = nx.Graph()
    g.add_edges_from([(0, 1), (1, 2), (2, 3), (1, 4), (4, 5), (2, 6), (1, 7), (7, 2)])
    d, _ = dist_matrix(g, list(range(8)))
    return d


REF = [0, 1, 2, 3]
WALK_A = [0, 0, 1, 4, 4, 5, 4, 1, 2, 6, 2, 2, 3]  # two corrections, with turns in place
WALK_C = [0, 1, 4, 1, 4, 5]  # back out of 4, then re-enter it
WALK_D = [0, 1, 7, 2, 3]  # leave the gold path, rejoin at an unvisited viewpoint
WALK_G = [0, 1, 4, 5]  # deviates, never gets back


def test_ndtw_normalises_by_reference(tg):
    # DTW([0,1,4], [0,1,2,3]) = 4 by hand
    assert M.dtw(tg, [0, 1, 4], REF) == pytest.approx(4.0)
    assert M.ndtw(tg, [0, 1, 4], REF) == pytest.approx(math.exp(-4 / 12))
    assert M.ndtw(tg, REF, [0, 1, 4]) == pytest.approx(math.exp(-4 / 9))
    assert M.dtw(tg, [0, 1, 4, 5], REF) == pytest.approx(6.0)
    assert M.dtw(tg, [0, 1, 2, 6], REF) == pytest.approx(2.0)
    assert M.dtw(tg, WALK_D, REF) == pytest.approx(1.0)


def test_analysis_two_corrections(tg):
    a = M.episode_analysis(tg, WALK_A, REF)
    # collapsed: 0 1 4 5 4 1 2 6 2 3
    assert a["visited"] == 10
    assert a["repeated_errors"] == 3  # 4, 1, 2 revisited
    assert a["deviations"] == 2  # 1->4, 2->6
    assert a["get_backs"] == 2  # 4->1, 6->2
    assert a["back_to_previous"] == 2  # both returned to visited viewpoints
    assert a["backtracks"] == 2  # runs 5->4->1 and 6->2
    assert a["corrections"] == 2
    assert a["identified_ndtw"] == pytest.approx(1.0)  # final pursuing path 0 1 2 3
    # (nDTW[0,1,2,6] - nDTW[0,1,4,5]) + (nDTW[0,1,2,3] - nDTW[0,1,2,6])
    assert a["delta_ndtw_sum"] == pytest.approx(1.0 - math.exp(-0.5))


def test_analysis_single_correction(tg):
    a = M.episode_analysis(tg, [0, 1, 2, 6, 2, 3], REF)
    assert a["backtracks"] == 1 and a["corrections"] == 1
    assert a["delta_ndtw_sum"] == pytest.approx(1.0 - math.exp(-2 / 12))
    # a multi-step backtrack (or a tree-space transfer expanded into parent moves) counts once
    a = M.episode_analysis(tg, [0, 1, 4, 5, 4, 1, 2, 3], REF)
    assert a["backtracks"] == 1
    assert a["delta_ndtw_sum"] == pytest.approx(1.0 - math.exp(-0.5))


def test_analysis_reentry_negative_delta(tg):
    a = M.episode_analysis(tg, WALK_C, REF)
    assert a["backtracks"] == 1  # 4->1 only; 1->4 re-enters an existing child
    assert a["identified_ndtw"] == pytest.approx(math.exp(-0.5))  # pursuing path 0 1 4 5
    assert a["delta_ndtw_sum"] == pytest.approx(math.exp(-0.5) - math.exp(-4 / 12))
    assert a["delta_ndtw_sum"] < 0
    assert a["repeated_errors"] == 2 and a["visited"] == 6
    assert a["deviations"] == 2 and a["get_backs"] == 1 and a["back_to_previous"] == 1


def test_analysis_get_back_to_unvisited(tg):
    a = M.episode_analysis(tg, WALK_D, REF)
    assert (a["deviations"], a["get_backs"], a["back_to_previous"]) == (1, 1, 0)
    assert a["backtracks"] == 0 and a["corrections"] == 0 and a["delta_ndtw_sum"] == 0.0
    assert a["repeated_errors"] == 0
    assert a["identified_ndtw"] == pytest.approx(math.exp(-1 / 12))


def test_analysis_back_and_forth(tg):
    a = M.episode_analysis(tg, [0, 1, 0, 1, 2], REF)
    assert a["repeated_errors"] == 2 and a["visited"] == 5
    assert a["deviations"] == 0 and a["get_backs"] == 0
    assert a["backtracks"] == 1


def test_get_back_requires_prior_deviation(tg):
    a = M.episode_analysis(tg, [6, 2, 6, 2, 3], REF)  # starts off the gold path
    assert a["deviations"] == 1
    assert a["get_backs"] == 1  # the first arrival 6->2 is not a get-back, the second is
    assert a["back_to_previous"] == 1


def test_pool_rates_are_ratios_of_sums(tg):
    recs = {k: M.episode_record(tg, w, REF) for k, w in
            dict(A=WALK_A, C=WALK_C, D=WALK_D, G=WALK_G).items()}
    ad = M.pool([recs["A"], recs["D"]])
    assert ad["n"] == 2
    assert ad["repeated_error_rate"] == pytest.approx(3 / 15)  # mean of rates: (0.3 + 0) / 2
    assert ad["repeated_error_rate"] != pytest.approx((3 / 10 + 0 / 5) / 2)
    assert ad["back_to_previous_rate"] == pytest.approx(2 / 3)  # mean of rates: 0.5
    assert ad["backtracks"] == pytest.approx(1.0)
    assert ad["identified_ndtw"] == pytest.approx((1.0 + math.exp(-1 / 12)) / 2)
    ag = M.pool([recs["A"], recs["G"]])
    assert ag["get_back_rate"] == pytest.approx(2 / 3)  # mean of rates: (1 + 0) / 2
    ac = M.pool([recs["A"], recs["C"]])
    assert ac["delta_ndtw"] == pytest.approx((1 - math.exp(-4 / 12)) / 3)
    # standard means
    assert ad["sr"] == pytest.approx(1.0)
    assert ag["sr"] == pytest.approx(0.5)
    assert ad["tl"] == pytest.approx((9 + 4) / 2)  # unit steps: walk A 9, walk D 4
    assert ad["ndtw"] == pytest.approx((recs["A"]["ndtw"] + recs["D"]["ndtw"]) / 2)


def test_pool_none_denominators_and_infinite_ne(tg, wg):
    s = M.pool([M.episode_record(tg, [0, 1, 2, 3], REF)])
    assert s["repeated_error_rate"] == 0.0
    assert s["get_back_rate"] is None
    assert s["back_to_previous_rate"] is None
    assert s["delta_ndtw"] is None
    ok = M.episode_record(wg, [0, 1, 2, 3], [0, 1, 2, 3])
    bad = M.episode_record(wg, [0, 1], [5, 7])
    s = M.pool([ok, bad])
    assert s["ne"] == 0.0 and s["ne_unreachable"] == 1
    assert s["sr"] == 0.5
    assert "WARNING" in format_table(s)
    empty = M.pool([])
    assert empty["n"] == 0 and empty["sr"] is None and empty["get_back_rate"] is None


def test_format_table(tg):
    s = M.pool([M.episode_record(tg, w, REF) for w in (WALK_A, WALK_D)])
    text = format_table(s)
    lines = text.splitlines()
    for name in ("SR", "NE", "TL", "SPL", "OSR", "nDTW", "SDTW", "CLS", "#BT", "Iden.nDTW",
                 "RepErr%", "GetBack%", "BackPrev%"):
        assert name in text
    assert lines[0] == "episodes: 2"
    assert len(lines[1]) == len(lines[2])  # fixed width: header and values align
    assert "1.000" in lines[2]  # SR
    assert "20.00%" in text  # repeated error rate 3/15
    assert "WARNING" not in text
    none_text = format_table(M.pool([M.episode_record(tg, [0, 1, 2, 3], REF)]))
    assert " -" in none_text.splitlines()[4]
