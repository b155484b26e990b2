"""Pictures of evaluations, as PNG files (matplotlib, Agg backend: no display needed).

- :func:`episode_figure`: one episode seen from above: the rooms (synthetic world), the navigation graph,
  the gold path, the agent's trajectory tree (the pursuing path root -> pointer solid, deprecated branches
  dashed) and where it stopped, with the 3 m success circle around the goal;
- :func:`learning_curves`: a run's metrics from its MLflow store, one panel per metric, against the update;
- :func:`forced_error_curve`: SR against k forced error-and-correction steps, one line per model
  (tree paper Fig. 1c);
- :func:`tree_k_curve`: SR and TL against the filter k of the tree-based action space (tree paper Fig. 4).

Every function takes plain data (lists, dicts, arrays) and writes one PNG; nothing here runs a model.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # before pyplot: files only, never a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from .env.tree import TrajectoryTree  # noqa: E402

DPI = 110
FLOOR_GAP_M = 3.0  # metres between the floors of a house drawn side by side


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    tmp.replace(path)
    return path


# --- one episode from above ---------------------------------------------------------------------------
def floors_of(z: np.ndarray, floor_height: float = 3.0) -> np.ndarray:
    """Floor index of each viewpoint from its height (storeys ``floor_height`` apart)."""
    if z.size == 0:
        return np.zeros(0, int)
    return np.rint((z - z.min()) / floor_height).astype(int)


def episode_figure(path: Path, scan, gold: Sequence[int], walk: Sequence[int], **options) -> Path:
    """:func:`episode_fig` saved as a PNG at ``path``."""
    return _save(episode_fig(scan, gold, walk, **options), path)


def episode_rgb(scan, gold: Sequence[int], walk: Sequence[int], **options) -> np.ndarray:
    """:func:`episode_fig` as an (H, W, 3) uint8 image (the Gymnasium env's ``render()``)."""
    import io

    fig = episode_fig(scan, gold, walk, **options)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")  # as the saved picture: the legend included
    plt.close(fig)
    buf.seek(0)
    rgba = plt.imread(buf, format="png")  # floats in [0, 1]
    return (rgba[..., :3] * 255).round().astype(np.uint8)


def episode_fig(scan, gold: Sequence[int], walk: Sequence[int], *, title: str = "", instruction: str = "",
                rooms: Sequence[dict] | None = None, success: bool | None = None, success_distance: float = 3.0):
    """Top-down view of one episode. ``scan``: a :class:`vlndist.data.scan.Scan` (positions, CSR edges);
    ``gold`` and ``walk``: viewpoint indices (the walk as the env recorded it, start first); ``rooms``:
    the synthetic world's room records (``rect`` x0, y0, x1, y1 and ``floor``) when known. Floors of a
    house are drawn side by side. The tree is rebuilt from the walk with :class:`TrajectoryTree` (the same
    rules as the env's), so deprecated branches are exactly the nodes off the final pursuing path. Each move
is numbered in the order it was made, the number a third of the way from where the move started, so a move
out along an edge and the move back along it are told apart."""
    pos = np.asarray(scan.positions, float)
    floor = floors_of(pos[:, 2])
    width = (pos[:, 0].max() - pos[:, 0].min()) if len(pos) else 0.0
    if rooms:
        width = max(width, max(r["rect"][2] for r in rooms) - min(r["rect"][0] for r in rooms))
    x0 = min([pos[:, 0].min()] + [r["rect"][0] for r in rooms or []]) if len(pos) else 0.0
    shift = width + FLOOR_GAP_M
    xy = np.stack([pos[:, 0] + floor * shift, pos[:, 1]], 1)

    fig, ax = plt.subplots(figsize=(8, 6.5))
    for r in rooms or []:
        rx0, ry0, rx1, ry1 = r["rect"]
        dx = int(r.get("floor", 0)) * shift
        ax.add_patch(Rectangle((rx0 + dx, ry0), rx1 - rx0, ry1 - ry0, facecolor="#f4f1ea", edgecolor="#b9b2a3",
                               lw=0.8, zorder=0))
        if r.get("type"):
            ax.text(rx0 + dx + 0.15, ry1 - 0.15, r["type"], fontsize=6, color="#8c8676", va="top", zorder=1)
    n_floors = int(floor.max()) + 1 if len(floor) else 1
    for f in range(1, n_floors):
        ax.axvline(x0 + f * shift - FLOOR_GAP_M / 2, color="#dddddd", lw=0.8, ls=":")

    # the graph: every edge once (i < j)
    segs = []
    for i in range(scan.num_viewpoints):
        for j in scan.neighbours(i).tolist():
            if i < j:
                segs.append((xy[i], xy[j]))
    if segs:
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(segs, colors="#c8c8c8", linewidths=0.7, zorder=2))
    ax.scatter(xy[:, 0], xy[:, 1], s=6, c="#a0a0a0", zorder=3)

    g = np.asarray(gold, int)
    ax.plot(xy[g, 0], xy[g, 1], color="#2ca02c", lw=5, alpha=0.45, solid_capstyle="round", zorder=4,
            label="gold path")
    ax.add_patch(Circle(xy[g[-1]], success_distance, facecolor="#2ca02c", alpha=0.07, edgecolor="#2ca02c",
                        ls="--", lw=0.8, zorder=1))

    w = [int(v) for v in walk]
    tree = TrajectoryTree(w[0], capacity=len(w) + 1)
    for v in w[1:]:
        tree.move(v)
    deprecated = tree.deprecated_mask()
    drew = {"active": False, "deprecated": False}
    for node in range(1, tree.num_nodes):
        par = tree.parent_of(node)
        a, b = xy[tree.node_viewpoint(par)], xy[tree.node_viewpoint(node)]
        dep = bool(deprecated[node])
        key = "deprecated" if dep else "active"
        ax.annotate("", xy=b, xytext=a, zorder=6 if not dep else 5,
                    arrowprops=dict(arrowstyle="-|>", lw=2.2 if not dep else 1.4, ls="--" if dep else "-",
                                    color="#d62728" if dep else "#1f77b4", shrinkA=3, shrinkB=3, mutation_scale=10))
        if not drew[key]:  # a legend entry per kind
            ax.plot([], [], color="#d62728" if dep else "#1f77b4", ls="--" if dep else "-",
                    lw=1.4 if dep else 2.2, label="deprecated branch" if dep else "pursuing path (tree)")
            drew[key] = True
    for k in range(1, len(w)):  # move order
        a, b = xy[w[k - 1]], xy[w[k]]
        if w[k] != w[k - 1]:
            at = a + (b - a) / 3
            ax.text(at[0], at[1], str(k), fontsize=6, ha="center", va="center", zorder=10,
                    bbox=dict(boxstyle="circle,pad=0.15", fc="white", ec="#555555", lw=0.5))
    ax.scatter(*xy[w[0]], marker="s", s=80, c="black", zorder=8, label="start")
    ax.scatter(*xy[g[-1]], marker="*", s=220, c="#2ca02c", edgecolors="black", lw=0.6, zorder=8, label="goal")
    stop_color = "#2ca02c" if success else ("#d62728" if success is not None else "#ff7f0e")
    ax.scatter(*xy[w[-1]], marker="X", s=130, c=stop_color, edgecolors="black", lw=0.6, zorder=9, label="stop")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)" + ("; floors side by side" if n_floors > 1 else ""))
    ax.set_ylabel("y (m)")
    head = title
    if instruction:
        head += "\n" + "\n".join(textwrap.wrap(instruction, 100)[:3])
    ax.set_title(head, fontsize=8, loc="left")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    return fig


# --- learning curves ----------------------------------------------------------------------------------
EVAL_PANELS = ("sr", "spl", "ndtw")  # the evaluation metrics drawn with one line per split


def _split_metric(name: str) -> tuple[str, str] | None:
    """(metric, split) of an evaluation metric: ``eval/<split>/<metric>`` (the periodic and final evaluations)
    or ``phases/NN-ALGO/<split>/<metric>`` (a phase's end); None for any other name."""
    parts = name.split("/")
    if parts[0] == "eval" and len(parts) == 3:
        return parts[2], parts[1]
    if parts[0] == "phases" and len(parts) == 4:
        return parts[3], parts[2]
    return None


def curve_panels(history: Mapping[str, Sequence[tuple[int, float]]]) -> dict[str, dict[str, dict[int, float]]]:
    """panel -> line label -> {step: value}: ``eval sr`` / ``eval spl`` / ``eval ndtw`` with a line per split
    (:func:`_split_metric`), every other metric its own panel with one unlabelled line; the evaluation
    metrics outside :data:`EVAL_PANELS` are left out."""
    panels: dict[str, dict[str, dict[int, float]]] = {}
    for name, pts in history.items():
        sm = _split_metric(name)
        if sm and sm[0] in EVAL_PANELS:
            panels.setdefault(f"eval {sm[0]}", {}).setdefault(sm[1], {}).update(
                {int(step): float(v) for step, v in pts})
        elif sm is None:
            panels[name] = {"": {int(step): float(v) for step, v in pts}}
    return panels


def learning_curves(path: Path, history: Mapping[str, Sequence[tuple[int, float]]], title: str = "") -> Path:
    """One panel per metric (``name -> [(step, value), ...]``, as MLflow keeps them), at most 9 panels. The
    evaluation metrics (SR, SPL, nDTW) come first, one line per evaluated split, joining the periodic
    evaluations, each phase's end and the final table; then the losses and accuracies, then the rest."""
    if not history:
        raise ValueError("learning_curves: no metrics to draw")
    panels = curve_panels(history)

    def rank(name):
        return (0, EVAL_PANELS.index(name.split()[1])) if name.startswith("eval ") else (
            (1, name) if name.endswith(("_loss", "_accuracy")) else (2, name))

    names = sorted(panels, key=rank)[:9]
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.8 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        for label, line in sorted(panels[name].items()):
            steps = sorted(line)
            ax.plot(steps, [line[k] for k in steps], marker="o" if len(steps) < 30 else None, ms=3,
                    label=label or None)
        if any(panels[name]):
            ax.legend(fontsize=6, frameon=False)
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("update", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def mlflow_history(tracking_uri: str, run_id: str,
                   prefixes: Sequence[str] = ("eval/", "phases/", "loss/", "train/")) -> dict:
    """``name -> [(step, value)]`` of an MLflow run's metrics whose names start with one of ``prefixes``
    (``()``: all)."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    run = client.get_run(run_id)
    out = {}
    for name in run.data.metrics:
        if prefixes and not name.startswith(tuple(prefixes)) and not name.endswith(("_loss", "_accuracy")):
            continue
        out[name] = [(int(m.step), float(m.value)) for m in client.get_metric_history(run_id, name)]
    return out


# --- curves over a protocol parameter -----------------------------------------------------------------
def _curve(ax, xs, series: Mapping[str, Sequence], ylabel: str):
    for label, ys in series.items():
        ys = np.asarray(ys, dtype=object)
        if ys.ndim == 2 or (len(ys) and isinstance(ys[0], (tuple, list))):  # (mean, std) pairs
            m = np.array([float(y[0]) for y in ys])
            s = np.array([float(y[1]) for y in ys])
            ax.errorbar(range(len(xs)), m, yerr=s, marker="o", capsize=3, label=label)
        else:
            ax.plot(range(len(xs)), [float(y) for y in ys], marker="o", label=label)
    ax.set_xticks(range(len(xs)), [str(x) for x in xs])
    ax.set_ylim(0, max(1e-3, ax.get_ylim()[1]))  # rates and lengths are >= 0: no negative axis
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def forced_error_curve(path: Path, ks: Sequence[int], sr: Mapping[str, Sequence], title: str = "") -> Path:
    """SR against k forced error-and-correction steps at the start of evaluation (tree paper Fig. 1c).
    ``sr``: label -> one SR per k, or one (mean, std) per k."""
    fig, ax = plt.subplots(figsize=(5, 3.6))
    _curve(ax, list(ks), sr, "SR")
    ax.set_xlabel("k forced error-and-correction steps")
    ax.legend(fontsize=8)
    ax.set_title(title or "SR under forced errors", fontsize=9)
    return _save(fig, path)


def tree_k_curve(path: Path, ks: Sequence, sr: Sequence, tl: Sequence, title: str = "") -> Path:
    """SR (left axis) and TL (right axis) against the dynamic-filtering k (tree paper Fig. 4). Values are
    floats or (mean, std) pairs."""
    fig, ax = plt.subplots(figsize=(5, 3.6))
    _curve(ax, list(ks), {"SR": sr}, "SR")
    ax.get_lines()[0].set_color("#1f77b4")
    ax2 = ax.twinx()
    _curve(ax2, list(ks), {"TL": tl}, "TL (m)")
    for line in ax2.get_lines():
        line.set_color("#ff7f0e")
    ax2.grid(False)
    ax.set_xlabel("k (most recent ancestors allowed as via-nodes)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, ["SR", "TL"], fontsize=8, loc="lower right")
    ax.set_title(title or "SR and TL against the filter k", fontsize=9)
    return _save(fig, path)


def pair_scatter(path: Path, xy: np.ndarray, label: np.ndarray, title: str = "") -> Path:
    """Points ``xy`` (n, 2) of aligned (``label`` 1) and misaligned (0) viewpoint-instruction pairs, e.g. the
    joint representation's first two principal components."""
    fig, ax = plt.subplots(figsize=(5, 4.5))
    for lab, name, color in ((1, "aligned (on the gold path)", "tab:green"), (0, "misaligned (>= 2 m off it)", "tab:red")):
        sel = np.asarray(label) == lab
        ax.scatter(xy[sel, 0], xy[sel, 1], s=6, alpha=0.5, c=color, label=f"{name}: {int(sel.sum())}")
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    return _save(fig, path)
