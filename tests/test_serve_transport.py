"""The server's transport limits through a real uvicorn server on a loopback port, configured as
``vlndist serve`` configures it (:func:`vlndist.serve.cli.server_options`) but with short limits: the body read
deadline (408), the request head deadline and size cap (408 / 431, the connection closed), the keep-alive
timeout, the concurrency limit (503), the decoding bounds of hostile bodies (413, decoded no further), a
client hanging up mid-body (499 ``client_disconnect``, not a 500 with a traceback), and the OpenAPI schema
documenting exactly the statuses the server answers. Raw sockets, so every byte sent is the test's own."""

from __future__ import annotations

import json
import logging
import socket
import time
from argparse import Namespace

import msgpack
import pytest
import requests
import test_serve
from conftest import Server
from test_serve import TOKEN, robot_body, start_body

from vlndist.serve import transport
from vlndist.serve.app import decode_body
from vlndist.serve.cli import build_local_app, server_options
from vlndist.serve.errors import ApiError
from vlndist.serve.schemas import ActRequest

# tests/test_serve.py's module fixtures, used by name
world, episode, run_dir = test_serve.world, test_serve.episode, test_serve.run_dir
monkeypatch_module = test_serve.monkeypatch_module

BODY_TIMEOUT, HEADER_TIMEOUT, KEEP_ALIVE, LIMIT, MAX_HEADER = 1.0, 1.5, 1, 6, 8192
SLACK = 1.5  # seconds on top of a deadline before the test calls it missed (2 shared cores)


@pytest.fixture(scope="module")
def limited(run_dir, monkeypatch_module):
    """``vlndist serve`` (token, state secret, 1 MiB body cap) with short limits."""
    monkeypatch_module.setenv("VLNDIST_API_TOKEN", TOKEN)
    monkeypatch_module.setenv("VLNDIST_STATE_SECRET", test_serve.SECRET)
    args = Namespace(checkpoint=str(run_dir), model_uri=None, data=None, max_body_bytes=1 << 20, max_batch_size=32,
                     batch_wait_ms=2.0, torch_threads=None, body_timeout=BODY_TIMEOUT, header_timeout=HEADER_TIMEOUT,
                     timeout_keep_alive=KEEP_ALIVE, limit_concurrency=LIMIT, max_header_bytes=MAX_HEADER)
    app = build_local_app(args)
    s = Server(app, token=TOKEN, config=server_options(args, app))
    yield s
    s.stop()


# --- raw connections ---------------------------------------------------------------------------------
def connect(srv, data: bytes = b"") -> socket.socket:
    s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
    if data:
        s.sendall(data)
    return s


def head(method: str, path: str, length: int | None = None, ctype: str = "application/json",
         token: str | None = TOKEN) -> bytes:
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", f"Content-Type: {ctype}"]
    if token:
        lines.append(f"Authorization: Bearer {token}")
    if length is not None:
        lines.append(f"Content-Length: {length}")
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def answer(sock: socket.socket, within: float) -> tuple[float, bytes, bool]:
    """(seconds until the server answered or closed, what it sent, whether it closed the connection), reading
    for at most ``within`` seconds."""
    t0, got = time.monotonic(), b""
    while time.monotonic() - t0 < within:
        sock.settimeout(max(0.01, within - (time.monotonic() - t0)))
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            break
        except ConnectionResetError:
            return time.monotonic() - t0, got, True
        if not chunk:
            return time.monotonic() - t0, got, True
        got += chunk
        if b"\r\n\r\n" in got:
            hdr, _, rest = got.partition(b"\r\n\r\n")
            length = next((int(line.split(b":")[1]) for line in hdr.split(b"\r\n")
                           if line.lower().startswith(b"content-length:")), None)
            if length is not None and len(rest) >= length:
                # the whole answer came: a close follows at once when the server means to close
                sock.settimeout(0.5)
                try:
                    closed = sock.recv(1) == b""
                except TimeoutError:
                    closed = False
                except ConnectionResetError:
                    closed = True
                return time.monotonic() - t0, got, closed
    return time.monotonic() - t0, got, False


def status_of(raw: bytes) -> int:
    return int(raw.split(b" ", 2)[1]) if raw.startswith(b"HTTP/1.1 ") else 0


def error_of(raw: bytes) -> dict:
    return json.loads(raw.partition(b"\r\n\r\n")[2])["error"]


def metric(srv, line_start: str) -> float:
    text = srv.call("GET", "/metrics").text
    return sum(float(line.split()[-1]) for line in text.splitlines() if line.startswith(line_start))


# --- timeouts ------------------------------------------------------------------------------------------
def test_half_sent_body_is_answered_408_and_closed(limited):
    before = metric(limited, 'vlndist_errors_total{kind="body_timeout"}')
    s = connect(limited, head("POST", "/v1/act", 100) + b'{"instruction": "wa')
    took, raw, closed = answer(s, BODY_TIMEOUT + SLACK + 2)
    assert status_of(raw) == 408, raw[:300]
    assert BODY_TIMEOUT * 0.8 <= took <= BODY_TIMEOUT + SLACK, took
    err = error_of(raw)
    assert err["kind"] == "body_timeout" and err["field"] == "body" and "body" in err["message"]
    assert closed, "the connection stays open after the 408"
    assert metric(limited, 'vlndist_errors_total{kind="body_timeout"}') == before + 1
    assert metric(limited, 'vlndist_requests_total{endpoint="/v1/act",status="408"}') >= 1


def test_half_sent_header_block_is_answered_408_and_closed(limited):
    s = connect(limited, b"POST /v1/act HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
    took, raw, closed = answer(s, HEADER_TIMEOUT + SLACK + 2)
    assert status_of(raw) == 408 and closed, raw[:300]
    assert HEADER_TIMEOUT * 0.8 <= took <= HEADER_TIMEOUT + SLACK, took
    assert error_of(raw)["kind"] == "header_timeout"
    assert metric(limited, 'vlndist_errors_total{kind="header_timeout"}') >= 1


def test_header_block_trickled_byte_by_byte_still_meets_the_deadline(limited):
    """The deadline is for the whole head, not per read: a client sending one byte every 0.2 s is cut off."""
    s = connect(limited)
    t0, line = time.monotonic(), b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 100
    try:
        for b in line:
            s.sendall(bytes([b]))
            time.sleep(0.2)
            if time.monotonic() - t0 > HEADER_TIMEOUT + SLACK:
                break
    except OSError:
        pass  # closed by the server, as it should be
    _, raw, closed = answer(s, 1.0)
    assert closed and time.monotonic() - t0 <= HEADER_TIMEOUT + SLACK + 1.5
    assert status_of(raw) in (408, 0), raw[:200]  # 408 written, unless the close came first


def test_idle_connections_are_closed(limited):
    fresh = connect(limited)  # never sends a byte
    took, raw, closed = answer(fresh, HEADER_TIMEOUT + SLACK + 2)
    assert closed and raw == b"" and took <= HEADER_TIMEOUT + SLACK, (took, raw)
    kept = connect(limited, head("GET", "/healthz"))  # one request, then idle on a keep-alive connection
    _, raw, closed = answer(kept, 5)
    assert status_of(raw) == 200 and not closed
    took, raw, closed = answer(kept, KEEP_ALIVE + SLACK + 2)
    assert closed and raw == b"" and took <= KEEP_ALIVE + SLACK, (took, raw)


def test_oversized_header_block_is_answered_431_and_closed(limited):
    """431 from the httptools protocol; under h11 (no httptools installed) uvicorn's own cap answers 400."""
    expected = 431 if transport._base_protocol().__name__ == "HttpToolsProtocol" else 400
    s = connect(limited, b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
    try:
        for i in range(64):
            s.sendall(b"X-Pad-%d: %s\r\n" % (i, b"a" * 1024))
    except OSError:
        pass  # closed by the server mid-send
    _, raw, closed = answer(s, 5)
    assert status_of(raw) == expected and closed, raw[:300]
    if expected == 431:
        assert error_of(raw)["kind"] == "header_too_large"
    # a long value that never ends is cut off too (the parser would otherwise keep it all)
    s = connect(limited, b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Endless: ")
    try:
        for _ in range(64):
            s.sendall(b"a" * 1024)
    except OSError:
        pass
    _, raw, closed = answer(s, 5)
    assert status_of(raw) == expected and closed, raw[:300]
    assert limited.call("GET", "/healthz").status_code == 200


def test_more_slow_requests_than_the_limit_get_503(limited):
    """``--limit-concurrency``: connections and requests in progress count; past the limit, uvicorn's 503."""
    slow = [connect(limited, head("POST", "/v1/act", 100) + b"{") for _ in range(LIMIT + 4)]
    got = [answer(s, 0.8) for s in slow]
    refused = [raw for _, raw, _ in got if status_of(raw) == 503]
    assert len(refused) >= 4, [raw[:60] for _, raw, _ in got]
    for s in slow:
        s.close()
    deadline = time.monotonic() + 5
    while limited.call("GET", "/healthz").status_code != 200:  # the slots come back
        assert time.monotonic() < deadline
        time.sleep(0.1)


# --- a client that hangs up -----------------------------------------------------------------------------
class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


def test_client_hanging_up_mid_body_is_a_499_not_a_server_error(limited):
    def count(kind_or_status):
        return metric(limited, kind_or_status)

    before = {k: count(k) for k in ('vlndist_requests_total{endpoint="/v1/act",status="499"}',
                                    'vlndist_errors_total{kind="client_disconnect"}')}
    handler = _Records()
    loggers = [logging.getLogger(n) for n in ("vlndist.serve", "uvicorn.error", "uvicorn")]
    for lg in loggers:
        lg.addHandler(handler)
    try:
        for _ in range(20):
            s = connect(limited, head("POST", "/v1/act", 200) + b'{"instruction": "go')
            time.sleep(0.02)
            s.close()
        key = 'vlndist_errors_total{kind="client_disconnect"}'
        deadline = time.monotonic() + 5
        while count(key) < before[key] + 20:
            assert time.monotonic() < deadline, count(key) - before[key]
            time.sleep(0.1)
    finally:
        for lg in loggers:
            lg.removeHandler(handler)
    for k, v in before.items():
        assert count(k) == v + 20, k
    metrics = limited.call("GET", "/metrics").text
    assert ',status="500"' not in metrics and 'kind="internal"' not in metrics
    assert not [r for r in handler.records if r.exc_info], [r.getMessage() for r in handler.records][:3]


# --- hostile bodies: bounded decoding --------------------------------------------------------------------
HOSTILE = {
    "msgpack [[]] * 4M": (lambda: msgpack.packb({"instruction": "go", "observation": {
        "pano": [[]] * 4_000_000, "candidates": []}}), "application/msgpack"),
    "msgpack 976 x 4096 empty arrays": (lambda: msgpack.packb({"instruction": "go", "observation": {
        "pano": [[[]] * 4096] * 976, "candidates": []}}), "application/msgpack"),
    "msgpack 1000 x 4096 numbers": (lambda: msgpack.packb({"instruction": "go", "observation": {
        "pano": [[0] * 4096] * 1000, "candidates": []}}), "application/msgpack"),
    "msgpack 300 kB string": (lambda: msgpack.packb({"state": "v1." + "A" * 300_000}), "application/msgpack"),
    "JSON 1.3M empty arrays": (lambda: b'{"instruction":"go","observation":{"candidates":[],"pano":['
                               + b"[]," * 1_300_000 + b"[]]}}", "application/json"),
    "JSON 2M numbers": (lambda: b'{"instruction":"go","observation":{"candidates":[],"pano":[['
                        + b"0," * 2_000_000 + b"0]]}}", "application/json"),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_bodies_are_refused_while_decoding(name):
    """Each body is under the default 4 MiB cap yet holds far more than any request: refused (413) by the
    decoding bounds, in a small fraction of what decoding it whole costs."""
    make, ctype = HOSTILE[name]
    raw = make()
    assert len(raw) < 4 << 20
    t0 = time.perf_counter()
    with pytest.raises(ApiError) as info:
        decode_body(raw, ctype, 4 << 20)
    took = time.perf_counter() - t0
    err = info.value
    assert err.status == 413 and err.kind == "body_too_large" and err.field == "body", err
    assert took < 0.5, f"{name}: {took:.2f} s to refuse"


def test_request_schemas_bound_every_list():
    """The documented schema carries the bounds: 36 panorama views, at most 4096 values per feature row
    (the engine then checks the model's exact feature_dim), at most 64 candidates."""
    schema = ActRequest.model_json_schema()
    obs, cand = schema["$defs"]["RobotObservation"]["properties"], schema["$defs"]["RobotCandidate"]["properties"]
    pano = next(o for o in obs["pano"]["anyOf"] if o.get("type") == "array")
    assert pano["maxItems"] == 36 and pano["items"]["maxItems"] == 4096
    assert cand["feature"]["maxItems"] == 4096 and obs["candidates"]["maxItems"] == 64


def test_bounds_do_not_refuse_valid_bodies(limited):
    """A valid body padded past the inline size (decoded on a worker thread), in both encodings, and one with
    a 5000-value feature row (refused by the schema, naming the row)."""
    body = robot_body()
    raw = json.dumps(body).encode() + b" " * (200 * 1024)
    assert limited.call("POST", "/v1/act", raw=raw, headers={"Content-Type": "application/json"}).status_code == 200
    r = limited.call("POST", "/v1/act", body, msgpack_io=True)
    assert r.status_code == 200, r.content[:300]
    long_row = robot_body()
    long_row["observation"]["candidates"][1]["feature"] = [0.5] * 5000
    r = limited.call("POST", "/v1/act", long_row)
    assert r.status_code == 422 and r.json()["error"]["field"] == "observation.candidates[1].feature", r.text
    too_many_views = robot_body()
    too_many_views["observation"]["pano"] = too_many_views["observation"]["pano"] * 2
    r = limited.call("POST", "/v1/act", too_many_views)
    assert r.status_code == 422 and r.json()["error"]["field"] == "observation.pano", r.text


# --- the OpenAPI schema says what the server answers ------------------------------------------------------
def test_documented_statuses_are_the_ones_the_server_answers(limited, episode):
    spec = limited.call("GET", "/openapi.json").json()
    ops = {("post", "/v1/navigate"): spec["paths"]["/v1/navigate"]["post"],
           ("post", "/v1/act"): spec["paths"]["/v1/act"]["post"],
           ("get", "/metrics"): spec["paths"]["/metrics"]["get"]}
    documented = {k: {int(c) for c in op["responses"]} for k, op in ops.items()}
    assert "text/plain" in ops[("get", "/metrics")]["responses"]["200"]["content"]
    for op in ops.values():
        assert set(op["responses"]["503"]["content"]) == {"text/plain"}
        for code, resp in op["responses"].items():
            if code.startswith("4"):
                assert resp["content"]["application/json"]["schema"]["$ref"] == "#/components/schemas/Error"
    assert "Error" in spec["components"]["schemas"]

    seen = {k: set() for k in ops}
    good = {"/v1/navigate": start_body(episode), "/v1/act": start_body(episode)}
    first = limited.call("POST", "/v1/act", start_body(episode)).json()
    here = first["walk"][-1] if first["walk"] else first["viewpoint"]
    elsewhere = next(v for v in [*episode.path, episode.start] if v != here)
    for path in good:
        key = ("post", path)
        seen[key].add(limited.call("POST", path, good[path]).status_code)
        seen[key].add(limited.call("POST", path, raw=b"{not json", headers={"Content-Type": "application/json"})
                      .status_code)
        seen[key].add(limited.call("POST", path, good[path], token=None).status_code)
        seen[key].add(limited.call("POST", path, good[path], token="wrong").status_code)
        seen[key].add(limited.call("POST", path, raw=b" " * (2 << 20), headers={"Content-Type": "application/json"})
                      .status_code)
        seen[key].add(limited.call("POST", path, raw=b"scan=x", headers={"Content-Type": "text/plain"}).status_code)
        seen[key].add(limited.call("POST", path, {**good[path], "surprise": 1}).status_code)
        _, raw, _ = answer(connect(limited, head("POST", path, 100) + b"{"), BODY_TIMEOUT + SLACK + 2)
        seen[key].add(status_of(raw))
    key = ("post", "/v1/act")
    seen[key].add(limited.call("POST", "/v1/act", {"state": first["state"][:-4] + "AAAA"}).status_code)
    seen[key].add(limited.call("POST", "/v1/act", {"state": first["state"], "viewpoint": elsewhere}).status_code)
    key = ("get", "/metrics")
    for token in (TOKEN, None, "wrong"):
        seen[key].add(limited.call("GET", "/metrics", token=token).status_code)
    # the concurrency limit, filled with slow requests
    slow = [connect(limited, head("POST", "/v1/act", 100) + b"{") for _ in range(LIMIT)]
    time.sleep(0.2)
    for (method, path) in ops:
        r = requests.request(method.upper(), limited.url + path, data=b"{}", timeout=10,
                             headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
        seen[(method, path)].add(r.status_code)
        if r.status_code == 503:
            assert r.headers["content-type"].startswith("text/plain")
    for s in slow:
        s.close()
    time.sleep(0.3)
    for key in ops:
        assert seen[key] == documented[key], (key, sorted(seen[key]), sorted(documented[key]))
