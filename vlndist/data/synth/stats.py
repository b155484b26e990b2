"""Statistics of an R2R-format data directory, computed from the files themselves.

Works on a synthetic world and on the real R2R sample alike (connectivity, annotations, objects); the room
statistics need the generator's ``world.json`` and are reported only where it exists.
"""

from __future__ import annotations

import json
import re

import numpy as np

from ..dataset import DataDir
from ..tokenizer import SPECIALS, Vocabulary

def _summary(values) -> dict:
    a = np.asarray(list(values), dtype=np.float64)
    if a.size == 0:
        return {"mean": None, "min": None, "max": None}
    return {"mean": round(float(a.mean()), 3), "min": round(float(a.min()), 3), "max": round(float(a.max()), 3)}


def world_statistics(data_dir) -> dict:
    """Scans, graph sizes, gold paths, instructions, vocabulary and objects of ``data_dir``; with a
    ``world.json`` (synthetic worlds) also rooms, two-floor houses and per-episode distractors. Read through
    the data layer (:class:`DataDir`), so both kinds of directory go through one parser."""
    data = DataDir(data_dir)
    root = data.root
    out: dict = {}
    scans = data.scans()
    n_vps = [int(s.included.sum()) for s in scans.values()]
    n_edges = sum(s.num_edges for s in scans.values()) // 2
    out["scans"] = len(scans)
    out["viewpoints_per_scan"] = _summary(n_vps)
    out["mean_degree"] = round(2 * n_edges / max(1, sum(n_vps)), 3)

    standard = [p.stem[len("R2R_"):] for p in sorted((root / "annotations").glob("R2R_*.json"))]
    episodes = {split: data.episodes(split) for split in standard}
    out["episodes"] = {s: len({e.path_id for e in eps}) for s, eps in episodes.items()}
    out["instructions"] = sum(len(eps) for eps in episodes.values())
    paths = {e.path_id: e for eps in episodes.values() for e in eps if e.distance is not None}
    out["path_viewpoints"] = _summary(len(e.path) for e in paths.values())
    out["path_m"] = _summary(e.distance for e in paths.values())
    words = [len(re.findall(r"\w+", e.instruction)) for eps in episodes.values() for e in eps]
    out["instruction_words_mean"] = round(float(np.mean(words)), 3) if words else None
    vocab_src = episodes.get("train") or [e for eps in episodes.values() for e in eps]
    out["vocab_size"] = len(Vocabulary.build(e.instruction for e in vocab_src)) - len(SPECIALS)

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
        return f"{v:.3f}" if abs(v) < 1 else f"{v:.2f}"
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
