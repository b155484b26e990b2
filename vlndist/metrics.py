"""Navigation metrics and trajectory analyses on graph (shortest-path) distances.

All functions take ``dist``, a dense ``(V, V)`` float64 matrix of shortest-path lengths in metres
(``inf`` where unreachable, 0 on the diagonal), and paths as sequences of int viewpoint indices.

References
----------
* Anderson et al. 2018, "Vision-and-Language Navigation: Interpreting visually-grounded navigation
  instructions in real environments" (R2R) and its evaluation code: NE (navigation error), SR
  (success: NE < 3 m), OSR (oracle success), TL (trajectory length); SPL from Anderson et al. 2018,
  "On Evaluation of Embodied Navigation Agents".
* Ilharco et al. 2019, "General Evaluation for Instruction Conditioned Navigation using Dynamic Time
  Warping": DTW, nDTW = exp(-DTW / (|R| * d_th)), SDTW = SR * nDTW, d_th = 3 m.
* Jain et al. 2019, "Stay on the Path: Instruction Fidelity in Vision-and-Language Navigation": CLS.
* Tree paper ("Tree-Structured Trajectory Encoding for VLN"): #BT backtrack count (Table 3),
  nDTW of the model-identified path and average Delta nDTW per error-correction (Table 4).
* DAgger paper ("R2R: external memory, contrastive learning, DAgger"): repeated error rate
  (section 5.2.1), get-back rate and back-to-previous-state rate (section 5.4, Tables 7-8).

The success predicate is defined once, :func:`is_success` (``ne < 3.0``, strict, as in the R2R
evaluation code), and used everywhere (SR, OSR, SDTW).
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np

from vlndist.env.tree import PARENT, TrajectoryTree

SUCCESS_DISTANCE = 3.0

STANDARD_KEYS = ("sr", "ne", "tl", "spl", "osr", "ndtw", "sdtw", "cls")
# the papers' analyses in a pooled summary: the tree paper's #BT, identified-path nDTW and delta nDTW per
# correction, and the DAgger analyses' repeated-error, get-back and back-to-previous rates
ANALYSIS_KEYS = ("backtracks", "identified_ndtw", "delta_ndtw", "repeated_error_rate", "get_back_rate",
                 "back_to_previous_rate")
SUMMARY_KEYS = STANDARD_KEYS + ANALYSIS_KEYS  # what training, evaluation and MLflow report of a split
ANALYSIS_COUNT_KEYS = ("backtracks", "visited", "repeated_errors", "deviations", "get_backs",
                       "back_to_previous")


def is_success(ne: float) -> bool:
    """The one success predicate: navigation error strictly below ``SUCCESS_DISTANCE`` (3 m)."""
    return bool(ne < SUCCESS_DISTANCE)


def _ints(path: Sequence[int], name: str) -> list[int]:
    out = [int(v) for v in path]
    if not out:
        raise ValueError(f"{name} must be a non-empty path")
    return out


def path_length(dist: np.ndarray, path: Sequence[int]) -> float:
    """Sum of ``dist`` between consecutive viewpoints (a consecutive duplicate costs 0)."""
    p = np.asarray(path, dtype=np.intp)
    if p.size < 2:
        return 0.0
    a, b = p[:-1], p[1:]
    keep = a != b
    if not keep.any():
        return 0.0
    return float(dist[a[keep], b[keep]].sum())


def dtw(dist: np.ndarray, pred: Sequence[int], ref: Sequence[int]) -> float:
    """Dynamic time warping between ``pred`` and ``ref`` with cost ``dist[p, r]`` (Ilharco et al.):
    ``D[i][j] = dist[p_i, r_j] + min(D[i-1][j], D[i][j-1], D[i-1][j-1])``, ``D[-1][-1] = 0``."""
    p = _ints(pred, "pred")
    r = _ints(ref, "ref")
    cost = dist[np.ix_(p, r)].tolist()
    # first row: cumulative sum along the reference
    prev = []
    acc = 0.0
    for c in cost[0]:
        acc += c
        prev.append(acc)
    m = len(r)
    for i in range(1, len(p)):
        ci = cost[i]
        row = [0.0] * m
        left = prev[0] + ci[0]
        row[0] = left
        for j in range(1, m):
            up = prev[j]
            diag = prev[j - 1]
            best = up if up < diag else diag
            if left < best:
                best = left
            left = ci[j] + best
            row[j] = left
        prev = row
    return float(prev[-1])


def ndtw(dist: np.ndarray, pred: Sequence[int], ref: Sequence[int],
         threshold: float = SUCCESS_DISTANCE) -> float:
    """Normalised DTW: ``exp(-DTW / (|R| * threshold))`` (0 when DTW is infinite)."""
    return float(math.exp(-dtw(dist, pred, ref) / (len(ref) * threshold)))


def sdtw(dist: np.ndarray, pred: Sequence[int], ref: Sequence[int],
         threshold: float = SUCCESS_DISTANCE) -> float:
    """Success-weighted nDTW: nDTW if ``is_success(dist[pred[-1], ref[-1]])`` else 0."""
    if not is_success(dist[int(pred[-1]), int(ref[-1])]):
        return 0.0
    return ndtw(dist, pred, ref, threshold)


def cls(dist: np.ndarray, pred: Sequence[int], ref: Sequence[int],
        threshold: float = SUCCESS_DISTANCE) -> float:
    """Coverage weighted by Length Score (Jain et al. 2019) of prediction ``pred`` w.r.t. ``ref``.

    PC = mean over r in ref of exp(-min_p dist[r, p] / threshold); EPL = PC * PL(ref);
    LS = EPL / (EPL + |EPL - PL(pred)|); CLS = PC * LS.

    Degenerate cases (decided here): if EPL + |EPL - PL(pred)| == 0 (EPL = PL(pred) = 0, e.g. a
    one-viewpoint reference matched by a one-viewpoint prediction) LS = 1; if a path length is
    infinite (a "path" through unreachable viewpoints) CLS = 0.
    """
    p = _ints(pred, "pred")
    r = _ints(ref, "ref")
    d = dist[np.ix_(r, p)]
    pc = float(np.mean(np.exp(-d.min(axis=1) / threshold)))
    pl_ref = path_length(dist, r)
    pl_pred = path_length(dist, p)
    if not (math.isfinite(pl_ref) and math.isfinite(pl_pred)):
        return 0.0
    epl = pc * pl_ref
    denom = epl + abs(epl - pl_pred)
    ls = 1.0 if denom == 0.0 else epl / denom
    return float(pc * ls)


def episode_metrics(dist: np.ndarray, pred: Sequence[int], ref: Sequence[int],
                    spl_length: str = "shortest") -> dict:
    """Standard R2R metrics of one episode: keys ``ne, sr, osr, tl, spl, ndtw, sdtw, cls`` (floats).

    * ``ne`` = dist[pred[-1], ref[-1]] (inf if the goal is unreachable); ``sr`` = is_success(ne).
    * ``osr``: some viewpoint of ``pred`` is within 3 m (strict <) of the goal.
    * ``tl`` = path_length(pred).
    * ``spl`` = SR * L / max(L, TL) with L = dist[ref[0], ref[-1]] (``spl_length="shortest"``, as in
      Anderson et al.) or L = path_length(ref) (``"gold"``, as in the EnvDrop/HAMT evaluators).
      Decided here: when L = TL = 0 (start is the goal, the agent never moved) SPL = SR; an
      unsuccessful or unreachable episode has SPL 0 without evaluating the ratio.
    """
    p = _ints(pred, "pred")
    r = _ints(ref, "ref")
    goal = r[-1]
    ne = float(dist[p[-1], goal])
    sr = is_success(ne)
    osr = is_success(float(dist[p, goal].min()))
    tl = path_length(dist, p)
    if spl_length == "shortest":
        shortest = float(dist[r[0], goal])
    elif spl_length == "gold":
        shortest = path_length(dist, r)
    else:
        raise ValueError(f"spl_length must be 'shortest' or 'gold', got {spl_length!r}")
    if not sr or not math.isfinite(shortest) or not math.isfinite(tl):
        spl = 0.0
    else:
        longest = max(shortest, tl)
        spl = 1.0 if longest == 0.0 else shortest / longest
    nd = ndtw(dist, p, r)
    return {
        "ne": ne,
        "sr": float(sr),
        "osr": float(osr),
        "tl": tl,
        "spl": float(spl),
        "ndtw": nd,
        "sdtw": nd if sr else 0.0,
        "cls": cls(dist, p, r),
    }


def collapse(path: Iterable[int]) -> list[int]:
    """Drop consecutive duplicates (a results trajectory repeats a viewpoint for turns/elevation)."""
    out: list[int] = []
    for v in path:
        v = int(v)
        if not out or out[-1] != v:
            out.append(v)
    return out


def episode_analysis(dist: np.ndarray, pred: Sequence[int], ref: Sequence[int]) -> dict:
    """Per-episode counts for the error-correction analyses (pool them with :func:`pool`).

    The prediction is first collapsed (consecutive duplicates removed): the DAgger paper (5.2.1)
    counts "revisiting a viewpoint not for the purpose of adjusting its direction or heading
    (i.e. turning or elevating)", and results trajectories repeat the viewpoint for turns.  Let
    ``w`` be the collapsed walk and ``G = set(ref)`` the gold viewpoints.

    Counts (ints):

    * ``visited`` = len(w): navigation waypoints visited (denominator of the repeated error rate).
    * ``repeated_errors`` = entries ``w[i]`` whose viewpoint already occurs in ``w[:i]`` (DAgger paper
      5.2.1, repeated error rate = sum repeated_errors / sum visited).
    * ``deviations`` = transitions ``w[i] in G -> w[i+1] not in G``;
      ``get_backs`` = transitions ``w[i] not in G -> w[i+1] in G`` (DAgger paper 5.4, Table 7:
      get-back rate = sum get_backs / sum deviations).  A get-back is only counted after a
      deviation: a walk starting off the gold path (never the case in R2R, where the start is
      ref[0]) does not count its first arrival on it, so get_backs <= deviations always.
    * ``back_to_previous`` = get-backs whose returned viewpoint ``w[i+1]`` occurs in ``w[:i+1]``,
      i.e. was already visited (DAgger paper 5.4, Table 8: back-to-previous-state rate =
      sum back_to_previous / sum get_backs).
    * ``backtracks``: ``w`` is replayed into a :class:`~vlndist.env.tree.TrajectoryTree`; a
      backtrack is a maximal run of consecutive "parent" moves (tree paper Table 3, #BT).  A
      tree-space "x via y" transfer appears in the walk as such a run (followed by the forward step),
      so it counts once.  Two runs separated by any other move count twice.
    * ``corrections`` = number of such runs (an error-correction, tree paper Table 4; equals
      ``backtracks``).

    Values (floats):

    * ``identified_ndtw`` = nDTW of the final pursuing path root -> pointer: the trajectory with the
      error-and-correction excursions (deprecated branches) removed (tree paper Table 4,
      "nDTW of the model-identified path").
    * ``delta_ndtw_sum``: for correction k (a run of parent moves), delta_k = nDTW(pursuing path just
      before correction k+1 starts, or the final pursuing path for the last one) - nDTW(pursuing
      path just before correction k starts); ``delta_ndtw_sum`` = sum_k delta_k (tree paper Table 4,
      "average Delta nDTW before and after each error-correction" = sum delta / sum corrections).
    """
    w = collapse(pred)
    if not w:
        raise ValueError("pred must be a non-empty path")
    r = _ints(ref, "ref")
    gold = set(r)

    seen: set[int] = set()
    repeated = 0
    deviations = get_backs = back_prev = 0
    prev_on = None
    for v in w:
        on = v in gold
        if prev_on is not None:
            if prev_on and not on:
                deviations += 1
            elif on and not prev_on and deviations:
                get_backs += 1
                if v in seen:
                    back_prev += 1
        if v in seen:
            repeated += 1
        seen.add(v)
        prev_on = on

    tree = TrajectoryTree(w[0], capacity=len(w) + 1)
    before: list[float] = []  # nDTW of the pursuing path just before each correction
    in_run = False
    for v in w[1:]:
        is_parent = tree.classify(v) == PARENT
        if is_parent and not in_run:
            before.append(ndtw(dist, tree.pursuing_path(viewpoints=True), r))
        tree.move(v)
        in_run = is_parent
    identified = ndtw(dist, tree.pursuing_path(viewpoints=True), r)
    after = before[1:] + [identified]
    delta_sum = float(sum(a - b for a, b in zip(after, before)))
    return {
        "backtracks": len(before),
        "visited": len(w),
        "repeated_errors": repeated,
        "deviations": deviations,
        "get_backs": get_backs,
        "back_to_previous": back_prev,
        "identified_ndtw": identified,
        "delta_ndtw_sum": delta_sum,
        "corrections": len(before),
    }


def episode_record(dist: np.ndarray, pred: Sequence[int], ref: Sequence[int],
                   spl_length: str = "shortest") -> dict:
    """``episode_metrics`` merged with ``episode_analysis`` (one record for :func:`pool`)."""
    rec = episode_metrics(dist, pred, ref, spl_length=spl_length)
    rec.update(episode_analysis(dist, pred, ref))
    return rec


def _ratio(num: float, den: float):
    return None if den == 0 else float(num) / float(den)


def pool(records: Sequence[dict]) -> dict:
    """Pool per-episode records (``episode_metrics`` merged with ``episode_analysis``).

    Returns ``n``; the means of ``sr, ne, tl, spl, osr, ndtw, sdtw, cls``; ``backtracks`` (mean per
    episode, tree paper #BT); ``identified_ndtw`` (mean); and the pooled rates, each a ratio of sums
    over all episodes exactly as the papers define them (not a mean of per-episode rates):

    * ``repeated_error_rate`` = sum repeated_errors / sum visited
    * ``get_back_rate`` = sum get_backs / sum deviations
    * ``back_to_previous_rate`` = sum back_to_previous / sum get_backs
    * ``delta_ndtw`` = sum delta_ndtw_sum / sum corrections

    A rate whose denominator is 0 is ``None`` (so are all means when there are no records).

    Infinite NE: an episode whose goal is unreachable from the agent's final viewpoint has
    ``ne = inf``.  By design such episodes should not exist (every R2R goal is reachable from its
    start, and the agent cannot leave the start's connected component), so ``ne`` is the mean over
    the *finite* values only and ``ne_unreachable`` counts the excluded episodes; it must be 0
    for a valid evaluation (``format_table`` flags it otherwise).  Every other key is finite for
    every episode and averaged over all ``n``.  If some record lacks the analysis keys, the
    analysis entries are ``None``.
    """
    n = len(records)
    out: dict = {"n": n}
    for k in STANDARD_KEYS:
        if k == "ne":
            continue
        out[k] = float(np.mean([float(rec[k]) for rec in records])) if n else None
    ne = [float(rec["ne"]) for rec in records]
    finite = [x for x in ne if math.isfinite(x)]
    out["ne"] = float(np.mean(finite)) if finite else None
    out["ne_unreachable"] = len(ne) - len(finite)

    have = n > 0 and all(all(k in rec for k in ANALYSIS_COUNT_KEYS + (
        "identified_ndtw", "delta_ndtw_sum", "corrections")) for rec in records)
    if not have:
        for k in ANALYSIS_KEYS:
            out[k] = None
        return out

    def s(key):
        return sum(rec[key] for rec in records)

    out["backtracks"] = s("backtracks") / n
    out["identified_ndtw"] = float(np.mean([rec["identified_ndtw"] for rec in records]))
    out["repeated_error_rate"] = _ratio(s("repeated_errors"), s("visited"))
    out["get_back_rate"] = _ratio(s("get_backs"), s("deviations"))
    out["back_to_previous_rate"] = _ratio(s("back_to_previous"), s("get_backs"))
    out["delta_ndtw"] = _ratio(s("delta_ndtw_sum"), s("corrections"))
    return out
