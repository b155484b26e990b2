"""The web trajectory viewer: ``GET /viewer`` (a page, its script and style served from the package: no CDN)
and the read-only JSON it draws from:

- ``GET /v1/scans``: the served scans (viewpoints, floors) and the data directory's splits;
- ``GET /v1/graph?scan=S``: one scan's navigation graph (viewpoint ids, positions, floors, edges);
- ``GET /v1/episodes?split=S&offset=0&limit=200``: a split's episodes (instruction, start, heading, and the
  gold path where the split has one).

The page runs the served policy through ``POST /v1/navigate`` and replays its decisions step by step: the
trajectory tree growing on the house's top-down graph (the pursuing path, the deprecated branches, the
moves numbered in order), the gold path and its 3 m goal circle when known, every floor side by side. A
results file (``[{"instr_id", "trajectory": [[viewpoint, heading, elevation], ...]}]``, as ``vlndist
predict`` writes) is replayed the same way. With ``api_token`` set, the page's data calls need the token
(typed into the page); the page and its assets carry no data and need none.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources

import numpy as np
from fastapi import FastAPI, Query, Request
from fastapi.responses import Response

from ..metrics import SUCCESS_DISTANCE
from ..plots import floors_of
from .errors import ApiError, invalid

ASSETS = {"viewer.js": "text/javascript; charset=utf-8", "viewer.css": "text/css; charset=utf-8"}
PAGE_PATHS = ("/viewer",)  # the page's relative URLs (assets, API) resolve against it, under any root_path
ASSET_PREFIX = "/viewer/assets/"
PUBLIC_PATHS = PAGE_PATHS  # no token: the page holds no data (its assets are under ASSET_PREFIX)
ENDPOINTS = ("/viewer", "/viewer/assets", "/v1/scans", "/v1/graph", "/v1/episodes")
MAX_EPISODES = 1000


def endpoint_of(path: str) -> str | None:
    """The metrics label of a viewer path (one label for every asset), None for other paths."""
    if path in PAGE_PATHS:
        return "/viewer"
    if path.startswith(ASSET_PREFIX):
        return "/viewer/assets"
    return path if path in ENDPOINTS else None


def is_public(path: str) -> bool:
    return path in PAGE_PATHS or path.startswith(ASSET_PREFIX)


@lru_cache(maxsize=None)
def _asset(name: str) -> bytes:
    return resources.files(__package__).joinpath("viewer_static", name).read_bytes()


def _scan_graph(engine, scan_name: str) -> dict:
    data = engine.data
    if scan_name not in engine.world.scan_index:
        raise invalid("scan", f"unknown scan {scan_name[:80]!r} ({len(engine.world.scans)} scans are served)",
                      "unknown_scan")
    scan = data.scan(scan_name)
    src = np.repeat(np.arange(scan.num_viewpoints), np.diff(scan.nbr_ptr))
    keep = src < scan.nbr_idx  # each undirected edge once
    pos = np.round(scan.positions.astype(float), 3)
    return {"scan": scan_name, "viewpoints": scan.viewpoint_ids.tolist(), "positions": pos.tolist(),
            "floors": floors_of(pos[:, 2]).tolist(), "included": scan.included.astype(bool).tolist(),
            "edges": np.stack([src[keep], scan.nbr_idx[keep]], 1).tolist(), "success_distance": SUCCESS_DISTANCE}


def add_viewer(app: FastAPI, engine, render) -> None:
    """The viewer's routes on ``app``; ``render(request, obj)`` answers JSON or msgpack as the API does."""
    graphs: dict[str, dict] = {}

    @app.get("/viewer", include_in_schema=False)
    async def viewer_page():
        return Response(_asset("index.html"), media_type="text/html; charset=utf-8")

    @app.get("/viewer/assets/{name}", include_in_schema=False)
    async def viewer_asset(name: str):
        if name not in ASSETS:
            raise ApiError(404, "not_found", f"/viewer/assets/{name[:60]}: no such viewer asset")
        return Response(_asset(name), media_type=ASSETS[name], headers={"cache-control": "max-age=3600"})

    @app.get("/v1/scans")
    async def scans(request: Request):
        """The served scans (id, viewpoints, floors) and the data directory's splits (for the viewer)."""
        out = []
        for s in engine.world.scans:
            g = graphs.get(s.name) or graphs.setdefault(s.name, _scan_graph(engine, s.name))
            out.append({"scan": s.name, "viewpoints": len(g["viewpoints"]), "floors": max(g["floors"], default=0) + 1})
        return render(request, {"scans": out, "splits": engine.data.splits()})

    @app.get("/v1/graph")
    async def graph(request: Request, scan: str = Query(..., max_length=128)):
        """One scan's graph: viewpoint ids, positions (m), floor of each, included flags, undirected edges."""
        g = graphs.get(scan) or graphs.setdefault(scan, _scan_graph(engine, scan))
        return render(request, g)

    @app.get("/v1/episodes")
    async def episodes(request: Request, split: str = Query(..., max_length=64), offset: int = Query(0, ge=0),
                       limit: int = Query(200, ge=1, le=MAX_EPISODES)):
        """A split's episodes, ``offset``/``limit`` paged: instruction, scan, start, heading, gold path (null
        where the split has no gold, as for test splits)."""
        if split not in engine.data.splits():
            raise invalid("split", f"unknown split {split[:60]!r} (splits: {', '.join(engine.data.splits())})",
                          "unknown_split")
        eps = [e for e in engine.data.episodes(split) if e.scan in engine.world.scan_index]
        rows = [{"instr_id": e.instr_id, "scan": e.scan, "start": e.start, "heading": e.heading,
                 "instruction": e.instruction, "gold": list(e.path) if e.distance is not None else None}
                for e in eps[offset: offset + limit]]
        return render(request, {"split": split, "total": len(eps), "offset": offset, "episodes": rows})
