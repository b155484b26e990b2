"""What an evaluation leaves behind: the tables of a pooled summary, the files of a split (``metrics.json``,
``results.json``), its metrics in MLflow (the keys of :data:`vlndist.metrics.SUMMARY_KEYS`, under a prefix),
and pictures of chosen episodes.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Sequence

from .. import metrics
from ..data import DataDir
from ..data.paths import atomic_write_bytes
from .scoring import json_summary, write_results


# --- tables ---------------------------------------------------------------------------------------------
def _fmt(x, spec: str) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and math.isnan(x):
        return "nan"
    return format(x, spec)


_TABLE_COLUMNS = (("SR", "sr", ".3f"), ("NE", "ne", ".2f"), ("TL", "tl", ".2f"), ("SPL", "spl", ".3f"),
                  ("OSR", "osr", ".3f"), ("nDTW", "ndtw", ".3f"), ("SDTW", "sdtw", ".3f"),
                  ("CLS", "cls", ".3f"), ("#BT", "backtracks", ".2f"))


def format_rows(rows: Sequence[tuple[str, dict]]) -> str:
    """One line per named summary (agents, variants): the eight standard metrics and #BT."""
    w = max([len(name) for name, _ in rows] + [6]) + 2
    lines = ["".ljust(w) + "".join(h.rjust(8) for h, _, _ in _TABLE_COLUMNS) + "n".rjust(7)]
    for name, summary in rows:
        vals = "".join(_fmt(summary.get(k), spec).rjust(8) for _, k, spec in _TABLE_COLUMNS)
        lines.append(name.ljust(w) + vals + str(summary.get("n", "-")).rjust(7))
    return "\n".join(lines)


def format_table(summary: dict) -> str:
    """Fixed-width text table of a :func:`pool` summary: the eight standard metrics, then the
    analyses (rates as percentages).  Missing/None entries print as ``-``."""
    w = 10
    std = [("SR", "sr", ".3f"), ("NE", "ne", ".2f"), ("TL", "tl", ".2f"), ("SPL", "spl", ".3f"),
           ("OSR", "osr", ".3f"), ("nDTW", "ndtw", ".3f"), ("SDTW", "sdtw", ".3f"),
           ("CLS", "cls", ".3f")]
    ana = [("#BT", "backtracks", ".2f"), ("Iden.nDTW", "identified_ndtw", ".3f"),
           ("dnDTW", "delta_ndtw", ".3f"), ("RepErr%", "repeated_error_rate", ".2%"),
           ("GetBack%", "get_back_rate", ".2%"), ("BackPrev%", "back_to_previous_rate", ".2%")]

    def block(cols):
        head = "".join(name.rjust(w) for name, _, _ in cols)
        vals = "".join(_fmt(summary.get(key), spec).rjust(w) for _, key, spec in cols)
        return [head, vals]

    lines = [f"episodes: {summary.get('n', '-')}"]
    lines += block(std)
    lines += block(ana)
    unreachable = summary.get("ne_unreachable", 0) or 0
    if unreachable:
        lines.append(f"WARNING: {unreachable} episode(s) with unreachable goal (NE = inf) "
                     "excluded from the NE mean")
    return "\n".join(lines)


# --- files and MLflow -------------------------------------------------------------------------------------
def eval_metrics(prefix: str, summary: dict) -> dict:
    """``{prefix/key: value}`` of a pooled summary, for every key of :data:`vlndist.metrics.SUMMARY_KEYS`."""
    return {f"{prefix}/{k}": summary.get(k) for k in metrics.SUMMARY_KEYS}


def record_evaluation(run: Path, split: str, summary: dict, trajectories: dict, tracker, step: int,
                      key: str | None = None) -> None:
    """A final evaluation of a training run: RUN/eval/<split>/metrics.json and results.json, and its metrics
    (``<key>/<metric>``, ``key`` by default ``eval/<split>``) and metrics.json artifact (under ``key``) through
    the run's tracker. ``run`` may be a phase's directory (``RUN/phases/NN-ALGO``)."""
    key = key or f"eval/{split}"
    d = Path(run) / "eval" / split
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(d / "metrics.json", json_summary(summary).encode())
    write_results(d / "results.json", trajectories)
    tracker.log(eval_metrics(key, summary), step)
    tracker.artifact(d / "metrics.json", key)


def protocol_tag(env: dict) -> str:
    """A short name of the protocol for MLflow keys: ``tree-k5``, ``panoramic-fe2``, ``tree-k5-fe2-noreturn``."""
    tag = env["action_space"] + (f"-k{env['tree_k']}" if env["action_space"] == "tree" else "")
    if env.get("forced_errors"):
        tag += f"-fe{env['forced_errors']}" + ("" if env.get("forced_return", True) else "-noreturn")
    return tag


# --- pictures -------------------------------------------------------------------------------------------
def _world_rooms(data_dir: Path) -> dict:
    """scan -> room records of a synthetic world (empty for real data)."""
    path = data_dir / "world.json"
    if not path.is_file():
        return {}
    try:
        world = json.loads(path.read_text())
        return {s: v.get("rooms", []) for s, v in world.get("scans", {}).items()}
    except (OSError, ValueError, AttributeError):
        return {}


def pick_episodes(records: list[dict], n: int) -> list[dict]:
    """Episodes worth a picture: the most backtracks first (deprecated branches to see), then a mix of a
    success and a failure; ties by instr_id so the choice is reproducible."""
    if n <= 0:
        return []
    by_bt = sorted(records, key=lambda r: (-r["backtracks"], r["instr_id"]))
    chosen = by_bt[: max(1, n - 2)]
    for want in (1.0, 0.0):
        if len(chosen) >= n:
            break
        rest = [r for r in sorted(records, key=lambda r: r["instr_id"]) if r["sr"] == want and r not in chosen]
        if rest:
            chosen.append(rest[0])
    for r in by_bt:
        if len(chosen) >= n:
            break
        if r not in chosen:
            chosen.append(r)
    return chosen


def episode_pictures(data: DataDir, split: str, trajectories: dict, records: list[dict], out: Path,
                     n: int = 3) -> list[Path]:
    from .. import plots

    episodes = {e.instr_id: e for e in data.episodes(split)}
    rooms = _world_rooms(data.root)
    paths = []
    for rec in pick_episodes(records, n):
        ep = episodes[rec["instr_id"]]
        scan, gold = data.resolve(ep)
        walk = [scan.index[v] for v in trajectories[ep.instr_id]]
        title = (f"{ep.instr_id} ({ep.scan})  SR {rec['sr']:.0f}  NE {rec['ne']:.2f} m  TL {rec['tl']:.1f} m  "
                 f"#BT {rec['backtracks']}  nDTW {rec['ndtw']:.2f}  identified nDTW {rec['identified_ndtw']:.2f}")
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in ep.instr_id)
        paths.append(plots.episode_figure(out / f"episode-{safe}.png", scan, gold, walk, title=title,
                                          instruction=ep.instruction, rooms=rooms.get(ep.scan),
                                          success=bool(rec["sr"])))
    return paths


# --- MLflow ----------------------------------------------------------------------------------------------
def log_to_mlflow(source, out: Path, result, step: int = 0) -> str | None:
    """Artifacts (pictures, metrics.json, eval.json) and metrics of ``result`` on the source's MLflow run.
    Returns the run id logged to, None when none is known."""
    if not (source.tracking_uri and source.run_id):
        return None
    from mlflow import MlflowClient
    from mlflow.entities import Metric

    client = MlflowClient(tracking_uri=source.tracking_uri)
    sub = f"eval/{out.name}"
    for p in sorted(out.iterdir()):
        if p.suffix in (".png",) or p.name in ("metrics.json", "eval.json"):
            client.log_artifact(source.run_id, str(p), sub)
    tag = protocol_tag(result.env)
    now = int(time.time() * 1000)
    values = [Metric(f"evalcli/{result.split}/{tag}/{k}", float(v), now, step)
              for k in metrics.SUMMARY_KEYS
              if isinstance((v := result.summary.get(k)), (int, float)) and v == v and abs(v) != float("inf")]
    if values:
        client.log_batch(source.run_id, metrics=values)
    return source.run_id
