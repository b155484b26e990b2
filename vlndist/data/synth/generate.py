"""The generator: houses -> objects -> routes -> instructions -> files.

Each house draws from its own random streams (``SeedSequence([seed, house])`` spawned into layout,
objects, routes and language), so a house is the same whatever else the configuration asks for, and a
change to, say, the instruction templates leaves every graph and object untouched.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import writer
from .config import SynthConfig
from .language import landmark_near, realise, route_events
from .layout import House, build_house
from .objects import place_objects, project_boxes, visible_objects
from .routes import candidate_routes, sample_routes

VERSION = 1
_B62 = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz"


def scan_id(seed: int, index: int) -> str:
    """An 11-character id like Matterport's (``17DRP5sb8fy``), fixed by seed and house index."""
    v = int.from_bytes(hashlib.sha256(f"vlndist-synth/{seed}/{index}".encode()).digest()[:12], "big")
    out = []
    for _ in range(11):
        v, r = divmod(v, 62)
        out.append(_B62[r])
    return "".join(out)


def image_id(scan: str, index: int) -> str:
    return hashlib.sha256(f"{scan}/{index}".encode()).hexdigest()[:32]


def _viewpoint_visibility(house: House, door_reach: float) -> np.ndarray:
    """Panorama visibility (the ``visible`` field): same room, or both near the same doorway, or an edge."""
    P = house.positions
    room = np.array(house.vp_room)
    vis = room[:, None] == room[None, :]
    for d in house.doors:
        pt = np.array([d.pos[0], d.pos[1], d.z + 1.5])
        near = np.linalg.norm(P - pt, axis=1) <= door_reach
        side = (room == d.a) | (room == d.b)
        m = near & side
        vis |= m[:, None] & m[None, :]
    for i, j in house.edges:
        vis[i, j] = vis[j, i] = True
    np.fill_diagonal(vis, False)
    return vis


def _house_objects(house: House, cfg: SynthConfig) -> tuple[list[dict], list[list[int]]]:
    """Per viewpoint the REVERIE object dict and the indices of objects that project into some view."""
    seen = visible_objects(house, cfg.door_reach_m, cfg.object_reach_m, cfg.doorway_sight_m)
    pairs = [(v, k) for v, ks in enumerate(seen) for k in ks]      # one projection call for the house
    all_corners = np.array([o.corners() for o in house.objects]).reshape(-1, 8, 3)
    vs = np.array([v for v, _ in pairs], dtype=np.int64)
    ks = np.array([k for _, k in pairs], dtype=np.int64)
    proj = project_boxes(house.positions[vs], all_corners[ks], cfg.min_box_px) if pairs else []
    files: list[dict] = [{} for _ in seen]
    shown: list[list[int]] = [[] for _ in seen]
    for (v, k), (views, boxes) in zip(pairs, proj):
        if views:
            o = house.objects[k]
            files[v][str(o.id)] = {"name": o.name, "visible_pos": views, "bbox2d": boxes}
            shown[v].append(k)
    return files, shown


def passed_landmarks(house: House, route, shown) -> list[int | None]:
    """The landmark next to each intermediate viewpoint of ``route`` (None at the start and the goal), as
    the instructions name them: never one of the stop landmark's name."""
    stop_name = house.objects[route.stop_object].name
    return [None] + [landmark_near(house, shown[v], v, 1.8, avoid=frozenset({stop_name}), unique=False)
                     for v in route.path[1:-1]] + [None]


def route_instructions(rng, house: House, route, shown, cfg: SynthConfig) -> tuple[float, list[str], list[list]]:
    """The start heading, the instructions and what each one mentions (:func:`realise`) of ``route``, drawn
    from the house's language stream ``rng``: a heading, then instructions until ``instructions_per_path``
    distinct ones."""
    heading = round(float(rng.uniform(0.0, 2 * math.pi)), 3)
    events = route_events(house, route.path, heading, passed_landmarks(house, route, shown), route.stop_object)
    instructions: list[str] = []
    mentions: list[list] = []
    for _ in range(cfg.instructions_per_path * 10):
        said: list = []
        text = realise(rng, house, events, said)
        if text not in instructions:
            instructions.append(text)
            mentions.append(said)
        if len(instructions) == cfg.instructions_per_path:
            break
    while len(instructions) < cfg.instructions_per_path:   # a route with almost nothing to say
        instructions.append(instructions[-1] + " ")
        mentions.append(mentions[-1])
    return heading, instructions, mentions


def _episode(rng, house: House, route, shown, cfg: SynthConfig, path_id: int, ids: list[str]):
    """One R2R episode of ``route`` and its metadata."""
    heading, instructions, _ = route_instructions(rng, house, route, shown, cfg)
    path = route.path
    ep = {"distance": round(route.length, 2), "scan": house.scan, "path_id": path_id,
          "path": [ids[v] for v in path], "heading": heading, "instructions": instructions}
    meta = {"scan": house.scan, "start_room": house.vp_room[path[0]],
            "goal_room": house.vp_room[path[-1]],
            "stop_object": house.objects[route.stop_object].id}
    return ep, meta


def _room_meta(house: House) -> list[dict]:
    return [{"id": r.id, "type": r.type, "floor": r.floor, "rect": list(r.rect), "z": r.z} for r in house.rooms]


@dataclass
class HouseBuild:
    """One house with everything the writer and the route sampler need, and the house's route and
    language random streams in the state the generator uses them from."""

    house: House
    ids: list[str]
    files: list[dict]
    shown: list[list[int]]
    yaws: np.ndarray
    stop_landmarks: list[int | None]
    candidates: list
    r_routes: np.random.Generator
    r_language: np.random.Generator


def build_one_house(cfg: SynthConfig, seed: int, index: int, scan: str | None = None) -> HouseBuild:
    """House ``index`` of the world ``(cfg, seed)``: its layout, objects, object files, camera yaws, stop
    landmarks and candidate routes, exactly as :func:`generate_world` makes them (each house draws from
    its own streams)."""
    ss = np.random.SeedSequence([seed, index])
    r_layout, r_objects, r_routes, r_language = (np.random.default_rng(s) for s in ss.spawn(4))
    scan = scan_id(seed, index) if scan is None else scan
    floors = 2 if r_layout.random() < cfg.two_floor_fraction else 1
    house = build_house(r_layout, scan, floors, cfg.viewpoint_spacing, cfg.viewpoint_jitter,
                        cfg.camera_height, cfg.floor_height)
    place_objects(r_objects, house)
    ids = [image_id(scan, i) for i in range(len(house.positions))]
    files, shown = _house_objects(house, cfg)
    yaws = r_objects.uniform(0.0, 2 * math.pi, len(ids))
    stop_lm = [landmark_near(house, shown[v], v, cfg.landmark_reach_m) for v in range(len(ids))]
    return HouseBuild(house, ids, files, shown, yaws, stop_lm, candidate_routes(house, stop_lm, cfg), r_routes,
                      r_language)


def generate_world(out_dir, config: SynthConfig | None = None, seed: int = 0, overwrite: bool = False) -> dict:
    """Write a synthetic world in R2R layout into ``out_dir`` and return its statistics.

    ``out_dir`` must be empty, absent, or hold a previous synthetic world (then it is replaced);
    ``overwrite=True`` replaces the generator's paths in any other directory. Same ``seed`` and
    ``config`` give byte-identical files. The returned dict is :func:`world_statistics` of the written
    directory plus ``generation_s`` (the wall time of generating and writing).
    """
    from .stats import world_statistics

    cfg = SynthConfig() if config is None else config
    if not isinstance(cfg, SynthConfig):
        raise ValueError(f"generate_world: config must be a SynthConfig, got {type(cfg).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"generate_world: seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    t0 = time.perf_counter()
    out = Path(out_dir)
    writer.prepare_dir(out, overwrite)

    # extra training houses come after the held-out ones: adding them leaves val_unseen and test as they were
    split_of = (["train"] * cfg.train_houses + ["val_unseen"] * cfg.val_unseen_houses
                + ["test"] * cfg.test_houses + ["train"] * cfg.extra_train_houses)
    splits: dict[str, list[dict]] = {s: [] for s in ("train", "val_seen", "val_unseen", "test")}
    ep_meta: dict[str, dict] = {}
    scans_meta: dict[str, dict] = {}
    scans: list[str] = []
    used_scans: set[str] = set()
    pending: list[tuple[str, tuple]] = []   # (split, (rng, house, route, shown, ids)) in path-id order
    for index, house_split in enumerate(split_of):
        scan = scan_id(seed, index)
        k = 0
        while scan in used_scans:                 # 62^11 ids: never in practice, but stay correct
            k += 1
            scan = scan_id(seed, index + 1000003 * k)
        used_scans.add(scan)
        scans.append(scan)
        b = build_one_house(cfg, seed, index, scan)
        house, ids, shown, cands = b.house, b.ids, b.shown, b.candidates
        r_routes, r_language = b.r_routes, b.r_language
        writer.write_connectivity(out, house, ids, b.yaws, _viewpoint_visibility(house, cfg.door_reach_m))
        for v, d in enumerate(b.files):
            writer.write_objects(out, scan, ids[v], d)

        if house_split == "train":
            n_train = cfg.train_paths_per_house
            routes = sample_routes(r_routes, house, cands, n_train + cfg.val_seen_paths_per_house)
            parts = [("train", routes[:n_train]), ("val_seen", routes[n_train:])]
        else:
            parts = [(house_split, sample_routes(r_routes, house, cands, cfg.unseen_paths_per_house))]
        for split, routes in parts:
            for route in routes:
                pending.append((split, (r_language, house, route, shown, ids)))
        scans_meta[scan] = {
            "split": house_split, "floors": house.floors, "rooms": _room_meta(house),
            "viewpoint_room": {ids[v]: house.vp_room[v] for v in range(len(ids))},
            "viewpoint_kind": {ids[v]: house.vp_kind[v] for v in range(len(ids))},
            "doors": [{"rooms": [d.a, d.b], "pos": [round(d.pos[0], 4), round(d.pos[1], 4)], "z": d.z}
                      for d in house.doors],
            "objects": [{"id": o.id, "name": o.name, "room": o.room, "center": list(o.center),
                         "size": list(o.size)} for o in house.objects],
        }
    # path ids are unique over the whole world: numbered in split order
    path_id = 0
    for split in ("train", "val_seen", "val_unseen", "test"):
        for s, (rng, house, route, shown, ids) in pending:
            if s != split:
                continue
            path_id += 1
            ep, meta = _episode(rng, house, route, shown, cfg, path_id, ids)
            meta["goal"] = ep["path"][-1]
            if split == "test":   # the real test format: no distance, only the start (gold kept here)
                meta["path"], meta["distance"] = ep["path"], ep.pop("distance")
                ep["path"] = ep["path"][:1]
            splits[split].append(ep)
            ep_meta[str(path_id)] = {"split": split, **meta}
    for split, eps in splits.items():
        writer.write_annotations(out, split, eps)
    writer.write_scans(out, sorted(scans))
    writer.write_world(out, {
        "generator": writer.GENERATOR, "version": VERSION, "seed": seed, "config": asdict(cfg),
        "scans": scans_meta, "episodes": ep_meta,
    })
    elapsed = time.perf_counter() - t0
    stats = world_statistics(out)
    stats["generation_s"] = round(elapsed, 3)
    return stats
