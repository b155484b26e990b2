"""Property-based fuzz of the HTTP API (no 5xx from any input, the server alive
afterwards), with hypothesis, against a real uvicorn server on a loopback port (the module fixture of
tests/test_serve.py, imported: same app, token and state secret).

Bodies for ``POST /v1/navigate`` and ``POST /v1/act`` are drawn field by field from a mix of valid values
(real scans, viewpoints, instructions, genuine /v1/act states, well-shaped robot observations) and
ill-typed or hostile ones (wrong types, NaN / infinities / huge numbers, empty, over-long and odd strings,
lone surrogates, nested junk, missing and extra fields), sent as JSON or msgpack; plus random bytes as
msgpack / JSON bodies, tampered states and genuinely signed states with corrupted payloads (a bug in the
replay of a state must be a 4xx too). The property: every answer is < 500, and afterwards ``/healthz``
answers, a valid call still succeeds and ``/metrics`` has counted no 5xx. And hostile bodies under the 4 MiB
cap (millions of empty arrays) sent to ``vlndist serve`` with its default limits while another thread times
``/healthz``: refused (4xx) within 3 s each, ``/healthz`` p99 under 100 ms meanwhile.

Bounded and reproducible: ``derandomize=True``, no example database, ``max_examples`` per test (150 by
default; ``VLNDIST_FUZZ_EXAMPLES`` overrides it), every test under a time limit (pytest-timeout), every
request with a timeout, and loopback only: the servers bind 127.0.0.1 and nothing else is called."""

from __future__ import annotations

import json
import os
import threading
import time
from argparse import Namespace

import msgpack
import numpy as np
import pytest
import requests

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import test_serve  # noqa: E402
from conftest import Server  # noqa: E402
from test_serve import DIM, SECRET, TOKEN, robot_body, start_body  # noqa: E402

from vlndist.data import DataDir  # noqa: E402
from vlndist.serve.state import StateCodec  # noqa: E402

# tests/test_serve.py's module fixtures, used by name: the world, its episode, the run, its server
world, episode, run_dir, server = test_serve.world, test_serve.episode, test_serve.run_dir, test_serve.server
monkeypatch_module = test_serve.monkeypatch_module

EXAMPLES = int(os.environ.get("VLNDIST_FUZZ_EXAMPLES", "150"))
pytestmark = pytest.mark.timeout(max(180, 2 * EXAMPLES))  # seconds per test, server start included
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])

# --- value strategies --------------------------------------------------------------------------------------
ODD_STRINGS = ["", " ", "\t\n", "\x00", "\x00abc", "\u202egnirts", "\ud800", "a\udfffb", "\ufeff", "💥" * 50,
               "NaN", "Infinity", "-0", "null", "true", "{}", "[]", "../../etc/passwd", "%s%n%x", "<script>",
               "' OR 1=1 --", "x" * 2001, "go " * 400, "é" * 1000, "v1.", "v1..", "v1.a.b", "v1.a.b.c",
               "v2.AAAA.BBBB", "v1.____.----", "v1." + "A" * 5000 + ".x"]
SPECIAL_FLOATS = [float("nan"), float("inf"), float("-inf"), 1e308, -1e308, 5e-324, -0.0, 0.0, 1e-300,
                  3.14159, 2 ** 53 + 1.0]
SPECIAL_INTS = [0, -1, 1, 2, 15, 100, 101, 2 ** 31, 2 ** 63 - 1, -(2 ** 63), 2 ** 64, 10 ** 30, -(10 ** 30)]

odd_text = st.one_of(st.sampled_from(ODD_STRINGS), st.text(max_size=40),
                     st.text(min_size=1, max_size=300))
numbers = st.one_of(st.sampled_from(SPECIAL_FLOATS), st.sampled_from(SPECIAL_INTS), st.integers(),
                    st.floats(allow_nan=True, allow_infinity=True))
scalars = st.one_of(st.none(), st.booleans(), numbers, odd_text, st.binary(max_size=40))
junk = st.recursive(scalars, lambda inner: st.lists(inner, max_size=6) | st.dictionaries(
    st.one_of(odd_text, st.sampled_from(["scan", "viewpoint", "state", "feature", "pano", "candidates"])),
    inner, max_size=5), max_leaves=12)


def weighted(*choices: tuple[int, st.SearchStrategy]) -> st.SearchStrategy:
    """One of the strategies with these weights (``st.one_of`` deduplicates equal branches, so repeating a
    branch does not weight it)."""
    table = [strat for w, strat in choices for _ in range(w)]
    return st.integers(0, len(table) - 1).flatmap(lambda i: table[i])


def or_junk(good: st.SearchStrategy, p_good: int = 8) -> st.SearchStrategy:
    """Mostly the well-typed strategy, sometimes anything at all."""
    return weighted((p_good, good), (1, junk))


@st.composite
def float_array(draw, shape: tuple):
    """A float array of (usually) the right shape, sometimes the wrong one, sometimes with a NaN/inf/huge
    entry, sometimes with a non-number in it."""
    kind = draw(st.sampled_from(["ok"] * 12 + ["special", "shape", "ragged", "typed", "empty", "nested"]))
    if kind == "shape":
        shape = tuple(max(0, d + draw(st.integers(-2, 2))) for d in shape)
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    arr = rng.random(shape).astype(np.float64)
    out = arr.tolist()
    if kind == "empty":
        return []
    if kind == "nested":
        return [out]
    flat_ref = out if len(shape) == 1 else (out[draw(st.integers(0, max(0, shape[0] - 1)))] if shape[0] else None)
    if flat_ref:
        j = draw(st.integers(0, len(flat_ref) - 1))
        if kind == "special":
            flat_ref[j] = draw(st.sampled_from(SPECIAL_FLOATS + [10 ** 30, True]))
        elif kind == "typed":
            flat_ref[j] = draw(scalars)
        elif kind == "ragged" and len(shape) == 2:
            out[0] = out[0][:-1]
    return out


@st.composite
def robot_observation(draw):
    n = draw(st.integers(0, 4)) if draw(st.integers(0, 9)) else draw(st.integers(60, 70))  # > 64 is refused
    cands = []
    for i in range(n):
        cand = {"id": draw(or_junk(st.sampled_from([f"place{i}", f"place{i % 2}", "x" * 129]))),
                "heading": draw(or_junk(st.floats(-7, 7), 4)),
                "elevation": draw(or_junk(st.floats(-1, 1), 4)),
                "feature": draw(float_array((DIM,)) if n < 10 else st.just([0.5] * DIM))}
        cands.append(draw(drop_or_extend(cand)))
    obs = {"pano": draw(st.one_of(float_array((36, DIM)), st.none(), junk)) if draw(st.booleans()) else None,
           "candidates": cands}
    if obs["pano"] is None and draw(st.booleans()):
        del obs["pano"]
    return draw(drop_or_extend(obs))


@st.composite
def drop_or_extend(draw, body: dict):
    """Maybe drop some keys, maybe add unknown ones."""
    body = dict(body)
    for key in list(body):
        if draw(st.integers(0, 19)) == 0:
            del body[key]
    for _ in range(draw(st.sampled_from([0] * 9 + [1, 2]))):
        body[draw(st.one_of(odd_text, st.sampled_from(["extra", "token", "__proto__", "State"])))] = draw(junk)
    return body


class Known:
    """What valid values the server knows: episodes (scans, viewpoints, instructions); genuine states, each
    with the viewpoint it puts the agent at (None for a robot state)."""

    def __init__(self, world_dir, srv, ep):
        data = DataDir(world_dir)
        self.episodes = data.episodes("val_seen")[:20] + data.episodes("train")[:20]
        self.scans = sorted({e.scan for e in self.episodes})
        self.viewpoints = sorted({v for e in self.episodes for v in e.path})
        self.instructions = [e.instruction for e in self.episodes]
        fp = srv.call("GET", "/v1/model").json()["fingerprint"]
        self.codec = StateCodec(SECRET, fp)
        self.states: list[tuple[str, str | None]] = []
        body = start_body(ep)
        for _ in range(4):  # the states of one graph episode, step by step
            a = srv.call("POST", "/v1/act", body).json()
            if a.get("done") or not a.get("state"):
                break
            here = a["walk"][-1] if a["walk"] else a["viewpoint"]
            self.states.append((a["state"], here))
            body = {"state": a["state"], "viewpoint": here}
        a = srv.call("POST", "/v1/act", robot_body()).json()  # a robot (client features) state
        if a.get("state"):
            self.states.append((a["state"], None))
        assert len(self.states) >= 2, "no genuine /v1/act states to fuzz with"
        self.payloads = [self.codec.decode(s) for s, _ in self.states]


@pytest.fixture(scope="module")
def known(world, server, episode) -> Known:
    assert server.server.config.host == "127.0.0.1" and server.url.startswith("http://127.0.0.1:")  # loopback only
    return Known(world, server, episode)


@st.composite
def body_of(draw, required: dict, optional: dict):
    """A body: each required field present (1 in 20 missing), each optional one present half the time, every
    value mostly well-typed (``or_junk``), and now and then unknown fields."""
    body = {}
    for name, good in required.items():
        if draw(st.integers(0, 19)):
            body[name] = draw(or_junk(good))
    for name, good in optional.items():
        if draw(st.booleans()):
            body[name] = draw(or_junk(good))
    for _ in range(draw(st.sampled_from([0] * 9 + [1, 2]))):
        body[draw(st.one_of(odd_text, st.sampled_from(["extra", "token", "__proto__", "State"])))] = draw(junk)
    return body


HEADINGS = weighted((6, st.floats(-10, 10)), (1, st.sampled_from(SPECIAL_FLOATS)))
MAX_STEPS = weighted((6, st.integers(1, 20)), (1, st.integers(-3, 120)), (1, st.sampled_from(SPECIAL_INTS)))
SPACES = st.sampled_from(["tree", "panoramic", "tree", "panoramic", "Tree", "", "diagonal"])


@st.composite
def episode_fields(draw, k: Known) -> dict:
    """scan / viewpoint / instruction of one known episode (mostly coherent, sometimes mixed up or odd)."""
    e = draw(st.sampled_from(k.episodes))
    return {"scan": st.just(e.scan) if draw(st.integers(0, 9)) else st.sampled_from(k.scans) | odd_text,
            "viewpoint": st.sampled_from(e.path) if draw(st.integers(0, 9)) else st.sampled_from(k.viewpoints) | odd_text,
            "instruction": st.just(e.instruction) if draw(st.integers(0, 4)) else st.sampled_from(k.instructions) | odd_text}


@st.composite
def navigate_body(draw, k: Known):
    req = draw(episode_fields(k))
    return draw(body_of(req, {"heading": HEADINGS, "max_steps": MAX_STEPS, "action_space": SPACES}))


@st.composite
def tampered_state(draw, k: Known):
    s = draw(st.sampled_from(k.states))[0]
    how = draw(st.sampled_from(["flip", "truncate", "swap_tag", "append", "parts"]))
    if how == "flip":
        i = draw(st.integers(3, len(s) - 1))
        c = draw(st.sampled_from("AB_-.=+/0\x00é"))
        return s[:i] + c + s[i + 1:]
    if how == "truncate":
        return s[: draw(st.integers(0, len(s) - 1))]
    if how == "swap_tag":
        v, p, t = s.split(".")
        return f"{v}.{p}.{t[::-1]}"
    if how == "append":
        return s + draw(st.sampled_from(["", ".", "==", "A", "." + s]))
    return ".".join(draw(st.permutations(s.split("."))))


@st.composite
def signed_weird_state(draw, k: Known):
    """A genuinely signed state (the test knows the secret) whose payload is corrupted: must still be a 4xx."""
    payload = dict(draw(st.sampled_from(k.payloads)))
    for key in draw(st.lists(st.sampled_from(sorted(payload) + ["a", "k", "new"]), min_size=1, max_size=3)):
        choice = draw(st.integers(0, 3))
        if choice == 0:
            payload.pop(key, None)
        elif choice == 1 and key == "a":
            payload["a"] = draw(st.lists(st.one_of(st.integers(-5, 70), st.sampled_from(SPECIAL_INTS[:-2]),
                                                   st.floats(), st.text(max_size=3)), max_size=20))
        elif choice == 2 and key == "tok":
            payload["tok"] = draw(st.lists(st.integers(-(2 ** 63), 2 ** 63 - 1), max_size=300))
        else:
            payload[key] = draw(junk)
    try:
        return k.codec.encode(payload)
    except Exception:  # not msgpack-able (a huge int, a lone surrogate) or over the state cap: a genuine one
        return draw(st.sampled_from(k.states))[0]


@st.composite
def act_body(draw, k: Known):
    """A first call on a known graph, a first call with client features, or a later call with a state."""
    kind = draw(st.sampled_from(["graph", "robot", "later", "later", "later"]))
    if kind == "graph":
        return draw(body_of(draw(episode_fields(k)), {"heading": HEADINGS, "max_steps": MAX_STEPS,
                                                      "action_space": SPACES, "observation": robot_observation()}))
    if kind == "robot":
        e = draw(st.sampled_from(k.episodes))
        return draw(body_of({"instruction": st.just(e.instruction) | odd_text, "observation": robot_observation()},
                            {"heading": HEADINGS, "viewpoint": st.sampled_from(k.viewpoints) | odd_text}))
    state, here = draw(st.sampled_from(k.states))
    how = draw(st.sampled_from(["genuine"] * 4 + ["tampered", "signed", "signed", "junk"]))
    if how == "tampered":
        state = draw(tampered_state(k))
    elif how == "signed":
        state = draw(signed_weird_state(k))
    elif how == "junk":
        state = draw(junk | odd_text)
    optional = {"viewpoint": (st.just(here) if here else st.sampled_from(k.viewpoints)) | st.sampled_from(k.viewpoints),
                "heading": HEADINGS, "observation": robot_observation()}
    body = draw(body_of({"state": st.just(state)}, optional))
    if draw(st.integers(0, 9)) == 0:  # a field only the first call may carry
        name = draw(st.sampled_from(["instruction", "scan", "action_space", "max_steps"]))
        body[name] = draw(st.none() | st.sampled_from(k.scans + k.instructions + ["tree"]) | MAX_STEPS)
    return body


# --- sending -----------------------------------------------------------------------------------------------
def encode(body, how: str) -> tuple[bytes, str]:
    """(bytes, content type): JSON (NaN / Infinity allowed on purpose) or msgpack, whichever can hold it."""
    if how == "msgpack":
        try:
            return msgpack.packb(body, use_bin_type=True), "application/msgpack"
        except (OverflowError, TypeError, ValueError, UnicodeEncodeError):
            pass
    try:
        return json.dumps(body).encode(), "application/json"
    except (TypeError, ValueError):  # bytes in the body: only msgpack can carry it
        pass
    try:
        return msgpack.packb(body, use_bin_type=True), "application/msgpack"
    except (OverflowError, TypeError, ValueError, UnicodeEncodeError):  # a huge int next to bytes
        return json.dumps(body, default=lambda b: b.decode("latin-1")).encode(), "application/json"


def post(srv, path: str, body, how: str, accept: str):
    raw, ctype = encode(body, how)
    r = srv.call("POST", path, raw=raw, headers={"Content-Type": ctype, "Accept": accept})
    assert r.status_code < 500, (path, ctype, accept, repr(body)[:400], r.status_code, r.content[:400])
    if accept == "application/json":
        assert r.headers["content-type"].startswith("application/json"), r.headers
        r.json()  # the answer itself is valid JSON (no NaN)
    return r


ENCODINGS = st.sampled_from(["json", "json", "msgpack"])
ACCEPTS = st.sampled_from(["application/json", "application/json", "application/msgpack"])


def still_alive(srv, ep) -> None:
    assert srv.call("GET", "/healthz", token=None).json() == {"status": "ok"}
    assert srv.call("POST", "/v1/navigate", start_body(ep)).status_code == 200
    assert srv.call("POST", "/v1/act", start_body(ep)).status_code == 200
    assert ',status="5' not in srv.call("GET", "/metrics").text  # no 5xx was ever answered


# --- the properties ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("path, bodies", [("/v1/navigate", navigate_body), ("/v1/act", act_body)])
def test_fuzz_endpoint(server, known, episode, path, bodies):
    @FUZZ
    @given(body=weighted((4, bodies(known)), (1, junk)), how=ENCODINGS, accept=ACCEPTS)
    def prop(body, how, accept):
        post(server, path, body, how, accept)

    prop()
    still_alive(server, episode)


def test_fuzz_raw_bytes(server, episode):
    """Random bytes (and random bytes after a valid prefix) as msgpack, JSON or odd content types."""
    prefixes = [b"", b"\x81", b"\x82\xa4scan", b"\xdf\xff\xff\xff\xff", b"\xdd\xff\xff\xff\xff", b"{", b'{"scan":',
                msgpack.packb(start_body(episode))[:-3]]

    @FUZZ
    @given(path=st.sampled_from(["/v1/navigate", "/v1/act"]), prefix=st.sampled_from(prefixes),
           raw=st.binary(min_size=0, max_size=300),
           ctype=st.sampled_from(["application/msgpack", "application/msgpack", "application/x-msgpack",
                                  "application/json", "application/json; charset=latin-1", "text/plain", "",
                                  "application/msgpack; q=1, */*"]),
           accept=ACCEPTS)
    def prop(path, prefix, raw, ctype, accept):
        r = server.call("POST", path, raw=prefix + raw, headers={"Content-Type": ctype, "Accept": accept})
        assert r.status_code < 500, (path, ctype, (prefix + raw)[:200], r.status_code, r.content[:300])

    prop()
    still_alive(server, episode)


def test_fuzz_concurrent_mixed_instructions(server, known, episode):
    """Concurrent /v1/act and /v1/navigate calls with different instructions, gathered by the batcher into
    one forward: rows whose instructions were encoded in different batches (different widths) must batch
    together (this was a 500 under load, found by benchmarks/serve_load.py)."""
    from concurrent.futures import ThreadPoolExecutor

    words = st.sampled_from("walk past the table turn left stop at door go up stairs and wait by bed".split())
    instruction = weighted((3, st.sampled_from(known.instructions)),
                           (2, st.lists(words, min_size=1, max_size=60).map(" ".join)))
    call = st.tuples(st.sampled_from(known.episodes), instruction, st.sampled_from(["tree", "panoramic"]),
                     st.sampled_from(["/v1/act", "/v1/act", "/v1/act", "/v1/navigate"]))

    @settings(FUZZ, max_examples=max(10, EXAMPLES // 5))
    @given(calls=st.lists(call, min_size=2, max_size=12))
    def prop(calls):
        def send(c):
            e, text, space, path = c
            body = {"scan": e.scan, "viewpoint": e.start, "heading": e.heading, "instruction": text,
                    "action_space": space}
            return server.call("POST", path, body)
        with ThreadPoolExecutor(len(calls)) as pool:
            rs = list(pool.map(send, calls))
        assert all(r.status_code == 200 for r in rs), [(r.status_code, r.text[:200]) for r in rs]

    prop()
    still_alive(server, episode)


# --- hostile bodies against the default limits ----------------------------------------------------------
HEALTHZ_CALLS = 50  # at least this many /healthz timings during the hostile requests
HOSTILE_ROUNDS = 5  # hostile requests, one after the other
HOSTILE = {
    "msgpack": lambda: (msgpack.packb({"instruction": "go", "observation": {"pano": [[]] * 4_000_000,
                                                                            "candidates": []}}),
                        "application/msgpack"),
    "json": lambda: (b'{"instruction":"go","observation":{"candidates":[],"pano":[' + b"[]," * 1_300_000
                     + b"[]]}}", "application/json"),
}


@pytest.fixture(scope="module")
def served(run_dir, monkeypatch_module):
    """``vlndist serve`` with every default: the 4 MiB body cap and the connection limits it passes uvicorn."""
    from vlndist.serve.app import DEFAULT_MAX_BODY
    from vlndist.serve.cli import DEFAULTS, build_local_app, server_options

    monkeypatch_module.setenv("VLNDIST_API_TOKEN", TOKEN)
    monkeypatch_module.setenv("VLNDIST_STATE_SECRET", SECRET)
    args = Namespace(checkpoint=str(run_dir), model_uri=None, data=None, max_body_bytes=DEFAULT_MAX_BODY,
                     max_batch_size=32, batch_wait_ms=2.0, torch_threads=None, **DEFAULTS)
    app = build_local_app(args)
    s = Server(app, token=TOKEN, config=server_options(args, app))
    assert s.server.config.host == "127.0.0.1"  # loopback only
    yield s
    s.stop()


@pytest.mark.parametrize("encoding", sorted(HOSTILE))
def test_hostile_body_is_refused_fast_and_healthz_stays_fast(served, encoding):
    """``pano = [[]] * 4_000_000`` (msgpack; 1.3 million in JSON): under the body cap, and it used to take
    seconds of decoding and validation on the event loop, stalling every other request."""
    raw, ctype = HOSTILE[encoding]()
    assert len(raw) <= 4 << 20
    timings, stop, failures = [], threading.Event(), []

    def probe():
        session = requests.Session()
        while not stop.is_set() or len(timings) < HEALTHZ_CALLS:
            t0 = time.perf_counter()
            r = session.get(served.url + "/healthz", timeout=10)
            timings.append(time.perf_counter() - t0)
            if r.status_code != 200:
                failures.append(r.status_code)
            time.sleep(0.005)

    prober = threading.Thread(target=probe, daemon=True)
    prober.start()
    deadline = time.monotonic() + 10
    while not timings:  # the prober is answered once before the hostile body goes out
        assert time.monotonic() < deadline, "no /healthz answer within 10 s"
        time.sleep(0.005)
    refusals, session = [], requests.Session()
    headers = {"Content-Type": ctype, "Authorization": f"Bearer {TOKEN}"}
    try:
        for _ in range(HOSTILE_ROUNDS):
            t0 = time.perf_counter()
            r = session.post(served.url + "/v1/act", data=raw, headers=headers, timeout=30)
            refusals.append((time.perf_counter() - t0, r.status_code, r.content[:200]))
    finally:
        stop.set()
        prober.join(30)
    lat = np.array(timings) * 1000
    p50, p99 = np.percentile(lat, 50), np.percentile(lat, 99)
    print(f"hostile {encoding} body ({len(raw)} bytes): refused {[s for _, s, _ in refusals]} in "
          f"{max(t for t, _, _ in refusals):.3f} s at most; /healthz x{len(lat)}: p50 {p50:.1f} ms, "
          f"p99 {p99:.1f} ms, max {lat.max():.1f} ms")
    assert all(400 <= status < 500 for _, status, _ in refusals), refusals
    assert max(t for t, _, _ in refusals) < 3.0, refusals
    assert not failures and len(lat) >= HEALTHZ_CALLS
    assert p99 < 100, f"/healthz p99 {p99:.1f} ms during hostile requests"
    assert ',status="5' not in served.call("GET", "/metrics").text
