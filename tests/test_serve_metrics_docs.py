"""``/metrics`` read back with prometheus_client's own parser, and the Swagger UI at ``/docs`` served with
no CDN (its page, scripts and styles from this server, at the root and under a mount prefix), through a
fresh app on uvicorn (a loopback port) per test, so the counts start at zero."""

from __future__ import annotations

from html.parser import HTMLParser

import pytest
import test_serve
from conftest import Server
from prometheus_client import CONTENT_TYPE_LATEST
from prometheus_client.parser import text_string_to_metric_families
from test_serve import SECRET, TOKEN, start_body

from vlndist.serve.app import DOCS_ASSETS, ENDPOINTS, create_app
from vlndist.serve.engine import Engine
from vlndist.serve.state import StateCodec

# tests/test_serve.py's module fixtures: the synthetic world, its first val_seen episode, a tiny policy's run
world, episode, run_dir = test_serve.world, test_serve.episode, test_serve.run_dir


def fresh_server(run_dir, world, prefix: str = "") -> Server:
    """A new engine (so a new metrics registry) behind the token; ``prefix``: mounted there, as a proxy or
    Ray Serve's route prefix does (``root_path`` set, the path given whole)."""
    engine = Engine.load(run_dir / "policy", world)
    app = create_app(engine, StateCodec(SECRET, engine.fingerprint), api_token=TOKEN)
    if prefix:
        inner = app

        async def app(scope, receive, send):
            if scope["type"] == "http":
                assert scope["path"].startswith(prefix + "/"), scope["path"]
                scope = dict(scope, root_path=prefix)
            await inner(scope, receive, send)
    return Server(app, token=TOKEN)


@pytest.fixture()
def server(run_dir, world):
    s = fresh_server(run_dir, world)
    yield s
    s.stop()


def families(text: str) -> dict:
    return {f.name: f for f in text_string_to_metric_families(text)}


def value(family, sample: str, **labels) -> float:
    found = [s.value for s in family.samples if s.name == sample and s.labels == labels]
    assert len(found) == 1, (sample, labels, family.samples)
    return found[0]


# --- /metrics -----------------------------------------------------------------------------------------------
def test_metrics_parse_with_prometheus_client_and_count_by_label(server, episode):
    good = [server.call("POST", "/v1/navigate", start_body(episode)) for _ in range(2)]
    assert all(r.status_code == 200 for r in good), good[0].text
    refused = server.call("POST", "/v1/navigate", {**start_body(episode), "scan": "no-such-scan"})
    assert refused.status_code == 422 and refused.json()["error"]["kind"] == "unknown_scan"
    assert server.call("GET", "/v1/model", token=None).status_code == 401
    assert server.call("GET", "/v1/nowhere").status_code == 404

    r = server.call("GET", "/metrics")
    assert r.status_code == 200 and r.headers["content-type"] == CONTENT_TYPE_LATEST
    fams = families(r.text)
    assert {"vlndist_requests", "vlndist_request_seconds", "vlndist_batch_size", "vlndist_errors"} == set(fams)
    assert [fams[n].type for n in ("vlndist_requests", "vlndist_request_seconds", "vlndist_batch_size",
                                   "vlndist_errors")] == ["counter", "histogram", "histogram", "counter"]
    assert fams["vlndist_requests"].documentation == "Requests answered, by endpoint and HTTP status."
    assert not [s for f in fams.values() for s in f.samples if s.name.endswith("_created")]

    # requests by endpoint and status (this /metrics call is counted once answered, so not in its own body)
    requests = fams["vlndist_requests"]
    by_label = {(s.labels["endpoint"], s.labels["status"]): s.value for s in requests.samples}
    assert by_label == {("/v1/navigate", "200"): 2, ("/v1/navigate", "422"): 1, ("/v1/model", "401"): 1,
                        ("other", "404"): 1}
    assert value(requests, "vlndist_requests_total", endpoint="/v1/navigate", status="422") == 1
    errors = {s.labels["kind"]: s.value for s in fams["vlndist_errors"].samples}
    assert errors == {"unknown_scan": 1, "auth": 1, "not_found": 1}

    # the latency histogram: one observation per answered request, buckets cumulative up to +Inf
    latency = fams["vlndist_request_seconds"]
    assert value(latency, "vlndist_request_seconds_count", endpoint="/v1/navigate") == 3
    assert value(latency, "vlndist_request_seconds_bucket", endpoint="/v1/navigate", le="+Inf") == 3
    assert value(latency, "vlndist_request_seconds_count", endpoint="/v1/model") == 1
    assert value(latency, "vlndist_request_seconds_sum", endpoint="/v1/navigate") > 0
    les = [s.labels["le"] for s in latency.samples
           if s.name == "vlndist_request_seconds_bucket" and s.labels["endpoint"] == "/v1/navigate"]
    assert les == ["0.001", "0.0025", "0.005", "0.01", "0.025", "0.05", "0.1", "0.25", "0.5", "1.0", "2.5",
                   "5.0", "10.0", "+Inf"]

    # the batch histogram: every decision of the two episodes went through a forward
    batch = fams["vlndist_batch_size"]
    decisions = sum(len(g.json()["decisions"]) for g in good)
    assert value(batch, "vlndist_batch_size_sum") == decisions
    assert 1 <= value(batch, "vlndist_batch_size_count") <= decisions
    assert value(batch, "vlndist_batch_size_bucket", le="+Inf") == value(batch, "vlndist_batch_size_count")


def test_each_engine_keeps_its_own_counts(server, run_dir, world, episode):
    other = fresh_server(run_dir, world)
    try:
        assert other.call("POST", "/v1/navigate", start_body(episode)).status_code == 200
        assert other.call("GET", "/healthz").status_code == 200
        mine = families(server.call("GET", "/metrics").text)
        assert mine["vlndist_requests"].samples == [] and mine["vlndist_errors"].samples == []
        assert value(mine["vlndist_batch_size"], "vlndist_batch_size_count") == 0
        theirs = families(other.call("GET", "/metrics").text)
        assert value(theirs["vlndist_requests"], "vlndist_requests_total", endpoint="/v1/navigate",
                     status="200") == 1
    finally:
        other.stop()


# --- /docs --------------------------------------------------------------------------------------------------
class _Refs(HTMLParser):
    """``<script src>`` and ``<link href>`` of a page, as ``(kind, url)``."""

    def __init__(self):
        super().__init__()
        self.refs = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "script" and a.get("src"):
            self.refs.append(("script", a["src"]))
        elif tag == "link" and a.get("href"):
            self.refs.append(("icon" if "icon" in (a.get("rel") or "") else "style", a["href"]))


def docs_refs(srv, prefix: str = "") -> list[tuple[str, str]]:
    r = srv.call("GET", prefix + "/docs", token=None)  # the page and its assets need no token
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html"), r.text[:300]
    parser = _Refs()
    parser.feed(r.text)
    kinds = [k for k, _ in parser.refs]
    assert kinds.count("script") == 1 and kinds.count("style") == 1 and kinds.count("icon") == 1, parser.refs
    for _, url in parser.refs:
        assert not url.lower().startswith(("http://", "https://", "//")), url
        assert url.startswith(prefix + DOCS_ASSETS + "/"), url
    assert f"url: '{prefix}/openapi.json'" in r.text
    return parser.refs


def check_assets(srv, refs) -> None:
    expect = {"script": ("javascript", 100_000), "style": ("text/css", 10_000), "icon": ("image/", 100)}
    for kind, url in refs:
        r = srv.call("GET", url, token=None)
        ctype, least = expect[kind]
        assert r.status_code == 200 and ctype in r.headers["content-type"], (url, r.status_code, r.headers)
        assert len(r.content) >= least, (url, len(r.content))


def test_docs_page_and_assets_are_served_here_without_a_token(server):
    refs = docs_refs(server)
    check_assets(server, refs)
    # the schema the page loads stays behind the token; the ReDoc page is off (it would load a CDN)
    assert server.call("GET", "/openapi.json", token=None).status_code == 401
    assert server.call("GET", "/openapi.json").json()["openapi"].startswith("3.")
    assert server.call("GET", "/redoc").status_code == 404
    assert server.call("GET", DOCS_ASSETS + "/no-such-file.js", token=None).status_code == 404
    assert server.call("GET", DOCS_ASSETS + "/../../metrics", token=None).status_code in (401, 404)

    # every asset under one endpoint label; no path of theirs became a label
    text = server.call("GET", "/metrics").text
    requests = families(text)["vlndist_requests"]
    endpoints = {s.labels["endpoint"] for s in requests.samples}
    assert endpoints <= set(ENDPOINTS) | {DOCS_ASSETS, "other"}, endpoints
    assert value(requests, "vlndist_requests_total", endpoint=DOCS_ASSETS, status="200") == len(refs)
    assert value(requests, "vlndist_requests_total", endpoint=DOCS_ASSETS, status="404") >= 1
    assert value(requests, "vlndist_requests_total", endpoint="/docs", status="200") == 1
    assert "swagger-ui" not in text


def test_docs_under_a_mount_prefix_point_inside_it(run_dir, world):
    srv = fresh_server(run_dir, world, prefix="/policy")
    try:
        refs = docs_refs(srv, "/policy")
        check_assets(srv, refs)
        assert srv.call("GET", "/policy/openapi.json").status_code == 200
        assert srv.call("GET", "/policy/openapi.json", token=None).status_code == 401
        requests = families(srv.call("GET", "/policy/metrics").text)["vlndist_requests"]
        assert value(requests, "vlndist_requests_total", endpoint=DOCS_ASSETS, status="200") == len(refs)
    finally:
        srv.stop()
