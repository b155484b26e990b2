"""Statistics of an R2R-format data directory, computed from the files themselves.

Works on a synthetic world and on the real R2R sample alike (connectivity, annotations, objects); the room
statistics need the generator's ``world.json`` and are reported only where it exists.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

_WORD = re.compile(r"\w+")


def _summary(values) -> dict:
    a = np.asarray(list(values), dtype=np.float64)
    if a.size == 0:
        return {"mean": None, "min": None, "max": None}
    return {"mean": round(float(a.mean()), 3), "min": round(float(a.min()), 3), "max": round(float(a.max()), 3)}


def _scan_names(root: Path) -> list[str]:
    listed = root / "connectivity" / "scans.txt"
    files = sorted(p.name[: -len("_connectivity.json")] for p in (root / "connectivity").glob("*_connectivity.json"))
    if listed.exists():
        names = [s.strip() for s in listed.read_text().splitlines() if s.strip()]
        names = [s for s in names if s in set(files)]
        if names:
            return names
    return files


def world_statistics(data_dir) -> dict:
    """Scans, graph sizes, gold paths, instructions, vocabulary and objects of ``data_dir``; with a
    ``world.json`` (synthetic worlds) also rooms, two-floor houses and per-episode distractors."""
    root = Path(data_dir)
    out: dict = {}
    names = _scan_names(root)
    n_vps, n_edges = [], 0
    for scan in names:
        rows = json.loads((root / "connectivity" / f"{scan}_connectivity.json").read_text())
        inc = np.array([bool(r["included"]) for r in rows])
        adj = np.array([r["unobstructed"] for r in rows], dtype=bool) & inc[:, None] & inc[None, :]
        adj = adj | adj.T
        np.fill_diagonal(adj, False)
        n_vps.append(int(inc.sum()))
        n_edges += int(adj.sum()) // 2
    out["scans"] = len(names)
    out["viewpoints_per_scan"] = _summary(n_vps)
    out["mean_degree"] = round(2 * n_edges / max(1, sum(n_vps)), 3)

    episodes: dict[str, list] = {}
    for f in sorted((root / "annotations").glob("R2R_*.json")):
        episodes[f.stem[len("R2R_"):]] = json.loads(f.read_text())
    out["episodes"] = {s: len(e) for s, e in episodes.items()}
    out["instructions"] = sum(len(ep["instructions"]) for e in episodes.values() for ep in e)
    full = [ep for e in episodes.values() for ep in e if "distance" in ep]
    out["path_viewpoints"] = _summary(len(ep["path"]) for ep in full)
    out["path_m"] = _summary(ep["distance"] for ep in full)
    words = [len(_WORD.findall(t)) for e in episodes.values() for ep in e for t in ep["instructions"]]
    out["instruction_words_mean"] = round(float(np.mean(words)), 3) if words else None
    vocab_src = episodes.get("train", [ep for e in episodes.values() for ep in e])
    out["vocab_size"] = len({w for ep in vocab_src for t in ep["instructions"] for w in _WORD.findall(t.lower())})

    per_vp, obj_names = [], set()
    for f in sorted((root / "objects").glob("*.json")) if (root / "objects").is_dir() else []:
        d = json.loads(f.read_text())
        for objs in d.values():
            per_vp.append(len(objs))
            obj_names.update(o["name"] for o in objs.values())
    out["object_files"] = len(per_vp)
    out["objects_per_viewpoint"] = round(float(np.mean(per_vp)), 3) if per_vp else None
    out["distinct_object_names"] = len(obj_names)

    world = root / "world.json"
    if world.exists():
        out.update(_synthetic_statistics(json.loads(world.read_text())))
    return out


def _load_graph(root: Path, scan: str):
    import networkx as nx

    rows = json.loads((root / "connectivity" / f"{scan}_connectivity.json").read_text())
    pos = {r["image_id"]: np.array(r["pose"])[[3, 7, 11]] for r in rows}
    g = nx.Graph()
    g.add_nodes_from(r["image_id"] for r in rows if r["included"])
    for r in rows:
        for j, free in enumerate(r["unobstructed"]):
            b = rows[j]["image_id"]
            if free and r["included"] and rows[j]["included"]:
                g.add_edge(r["image_id"], b, weight=float(np.linalg.norm(pos[r["image_id"]] - pos[b])))
    return g


def random_walk_success(data_dir, split: str, mode: str = "stop", trials: int = 20, seed: int = 0,
                        max_moves: int = 15, radius: float = 3.0) -> float | None:
    """Success rate of a uniform random walk of up to ``max_moves`` moves (final shortest-path distance
    to the goal under ``radius`` metres): the floor any real agent must beat. ``mode="stop"`` makes stopping
    one more uniform choice at every step; ``mode="length"`` walks a uniform 0..max_moves moves. Goals of a
    test split come from ``world.json``; None when the split is absent or has no goals."""
    import networkx as nx

    root = Path(data_dir)
    f = root / "annotations" / f"R2R_{split}.json"
    if not f.exists():
        return None
    episodes = json.loads(f.read_text())
    meta = json.loads((root / "world.json").read_text()).get("episodes", {}) if (root / "world.json").exists() else {}
    rng = np.random.default_rng(seed)
    graphs: dict = {}
    wins = []
    for ep in episodes:
        goal = ep["path"][-1] if "distance" in ep else meta.get(str(ep["path_id"]), {}).get("goal")
        if goal is None:
            continue
        if ep["scan"] not in graphs:
            graphs[ep["scan"]] = _load_graph(root, ep["scan"])
        g = graphs[ep["scan"]]
        to_goal = nx.single_source_dijkstra_path_length(g, goal)
        for _ in range(trials):
            v = ep["path"][0]
            moves = max_moves if mode == "stop" else int(rng.integers(0, max_moves + 1))
            for _ in range(moves):
                nbrs = sorted(g[v])
                k = int(rng.integers(len(nbrs) + (mode == "stop"))) if nbrs else 0
                if k == len(nbrs):
                    break
                v = nbrs[k]
            wins.append(to_goal.get(v, math.inf) < radius)
    return round(float(np.mean(wins)), 4) if wins else None


def _synthetic_statistics(meta: dict) -> dict:
    scans = meta.get("scans", {})
    rooms = {s: v["rooms"] for s, v in scans.items()}
    out = {
        "rooms_per_house": _summary(len(r) for r in rooms.values()),
        "two_floor_houses": sum(v.get("floors", 1) >= 2 for v in scans.values()),
        "room_types": len({r["type"] for rs in rooms.values() for r in rs}),
    }
    same_type, same_name, crossing = [], [], []
    for ep in meta.get("episodes", {}).values():
        scan = scans[ep["scan"]]
        rtypes = {r["id"]: r["type"] for r in scan["rooms"]}
        goal_type = rtypes[ep["goal_room"]]
        same_type.append(sum(t == goal_type for rid, t in rtypes.items() if rid != ep["goal_room"]))
        crossing.append(ep["start_room"] != ep["goal_room"])
        if ep.get("stop_object") is not None:
            name = next(o["name"] for o in scan["objects"] if o["id"] == ep["stop_object"])
            same_name.append(sum(o["name"] == name for o in scan["objects"]) - 1)
    out["same_type_distractor_rooms_per_episode"] = round(float(np.mean(same_type)), 3) if same_type else None
    out["same_name_distractor_objects_per_episode"] = round(float(np.mean(same_name)), 3) if same_name else None
    out["episodes_leaving_start_room"] = round(float(np.mean(crossing)), 3) if crossing else None
    return out


def _cell(v) -> str:
    if isinstance(v, dict) and set(v) >= {"mean", "min", "max"}:
        if v["mean"] is None:
            return "-"
        return f"{v['mean']:.2f} ({v['min']:g}-{v['max']:g})"
    if isinstance(v, dict):
        return ", ".join(f"{k} {n}" for k, n in v.items())
    if isinstance(v, float):
        return f"{v:.2f}"
    return "-" if v is None else str(v)


def markdown_table(columns: dict[str, dict]) -> str:
    """A markdown table with one row per statistic and one column per data directory."""
    keys: list[str] = []
    for stats in columns.values():
        keys += [k for k in stats if k not in keys]
    lines = ["| statistic | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for k in keys:
        lines.append(f"| {k} | " + " | ".join(_cell(s.get(k)) for s in columns.values()) + " |")
    return "\n".join(lines)
