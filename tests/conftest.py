"""Shared fixtures: an isolated cache directory, the real R2R sample (skipped with a message when absent),
and a tiny hand-built data directory in the R2R layout; and a uvicorn server of an app on a loopback port."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from pathlib import Path

import pytest

from vlndist.data.paths import r2r_dir


@pytest.fixture(autouse=True, scope="session")
def _isolated_cache(tmp_path_factory):
    """Tests never write to the user's ~/.cache: one cache directory for the whole session."""
    if not os.environ.get("VLNDIST_CACHE"):
        os.environ["VLNDIST_CACHE"] = str(tmp_path_factory.mktemp("vlndist-cache"))
    yield


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray with two CPUs for the tests of one module (``ray.init(num_cpus=2)``)."""
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def r2r() -> Path:
    path = r2r_dir()
    if path is None or not (path / "connectivity").is_dir():
        pytest.skip(f"real R2R sample not found: set VLNDIST_R2R_DIR to its directory (now "
                    f"{os.environ.get('VLNDIST_R2R_DIR') or 'unset'}; .ci/run sets ../shared/data/r2r)")
    return path


def pose_at(x: float, y: float, z: float) -> list[float]:
    return [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]


def write_world(root: Path, scan: str, positions: dict, edges, splits: dict) -> Path:
    """A data directory with one scan: ``positions`` viewpoint -> (x, y, z) camera position, ``edges``
    pairs of viewpoints, ``splits`` split name -> list of annotation records."""
    names = list(positions)
    edges = {tuple(e) for e in edges}
    recs = []
    for v in names:
        unob = [((v, w) in edges or (w, v) in edges) for w in names]
        recs.append({"image_id": v, "pose": pose_at(*positions[v]), "included": True, "visible": unob,
                     "unobstructed": unob, "height": 1.5})
    (root / "connectivity").mkdir(parents=True, exist_ok=True)
    (root / "connectivity" / f"{scan}_connectivity.json").write_text(json.dumps(recs))
    (root / "annotations").mkdir(exist_ok=True)
    for name, data in splits.items():
        (root / "annotations" / f"R2R_{name}.json").write_text(json.dumps(data))
    return root


def write_tiny_world(root: Path) -> Path:
    """Scan ``tiny``: a-b-c in a line along +y (2 m apart), d off b to the right (+x, 1 m up a step),
    e included but with no edge, f not included. One train path a-b-c, one val_seen path a-b-d."""
    vps = {"a": (0, 0, 1.5), "b": (0, 2, 1.5), "c": (0, 4, 1.5), "d": (2, 2, 2.5), "e": (9, 9, 1.5), "f": (5, 5, 1.5)}
    names = list(vps)
    edges = {("a", "b"), ("b", "c"), ("b", "d")}
    recs = []
    for v in names:
        unob = [((v, w) in edges or (w, v) in edges) for w in names]
        recs.append({"image_id": v, "pose": pose_at(*vps[v]), "included": v != "f", "visible": unob,
                     "unobstructed": unob, "height": 1.5})
    (root / "connectivity").mkdir(parents=True)
    (root / "connectivity" / "tiny_connectivity.json").write_text(json.dumps(recs))
    (root / "annotations").mkdir()
    d_bd = (4 + 1) ** 0.5
    train = [{"distance": 4.0, "scan": "tiny", "path_id": 1, "path": ["a", "b", "c"], "heading": 0.0,
              "instructions": ["walk straight past the sofa and stop at the lamp", "go forward twice"]}]
    val = [{"distance": round(2 + d_bd, 2), "scan": "tiny", "path_id": 2, "path": ["a", "b", "d"], "heading": 1.0,
            "instructions": ["walk forward then turn right up the step", "go right", "stop at the bed"]}]
    test = [{"scan": "tiny", "path_id": 3, "path": ["c"], "heading": 0.5, "instructions": ["find the kitchen"]}]
    for name, data in (("train", train), ("val_seen", val), ("test", test)):
        (root / "annotations" / f"R2R_{name}.json").write_text(json.dumps(data))
    return root


@pytest.fixture(scope="session")
def default_world(tmp_path_factory) -> tuple[Path, dict]:
    """The default synthetic world (seed 0), generated once per test session, and its statistics."""
    from vlndist.data.synth import generate_world

    out = tmp_path_factory.mktemp("synth_default") / "world"
    return out, generate_world(out, seed=0)


@pytest.fixture
def tiny(tmp_path) -> Path:
    return write_tiny_world(tmp_path / "tiny")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_DEFAULT = object()


class Client:
    """HTTP calls to a server at ``url``: ``call`` sends one request (JSON or msgpack body) with the bearer
    ``token`` given here unless the call names another (None: no header)."""

    def __init__(self, url: str, token: str | None = None):
        import requests

        self.url, self.token, self.http = url, token, requests.Session()

    def call(self, method: str, path: str, body=None, token=_DEFAULT, raw: bytes | None = None,
             headers: dict | None = None, msgpack_io: bool = False):
        import msgpack

        token = self.token if token is _DEFAULT else token
        h = dict(headers or {})
        if token:
            h["Authorization"] = f"Bearer {token}"
        data = raw
        if body is not None and raw is None:
            if msgpack_io:
                data = msgpack.packb(body)
                h.setdefault("Content-Type", "application/msgpack")
                h["Accept"] = "application/msgpack"
            else:
                data = json.dumps(body).encode()  # NaN / Infinity allowed on purpose (the server must refuse them)
                h.setdefault("Content-Type", "application/json")
        return self.http.request(method, self.url + path, data=data, headers=h, timeout=60)


class Server(Client):
    """An ASGI app served by uvicorn on a free loopback port, in a thread, and a :class:`Client` of it;
    ``config``: more ``uvicorn.Config`` arguments (the connection limits ``vlndist serve`` passes)."""

    def __init__(self, app, token: str | None = None, config: dict | None = None):
        import uvicorn

        self.port = free_port()
        super().__init__(f"http://127.0.0.1:{self.port}", token)
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning",
                                                    **(config or {})))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.time() + 20
        while not self.server.started:
            assert time.time() < deadline, "uvicorn did not start"
            time.sleep(0.02)

    def stop(self):
        self.server.should_exit = True
        self.thread.join(10)
