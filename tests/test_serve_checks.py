"""The value checks of the policy server, through a real uvicorn server (the module fixture of
tests/test_serve.py, imported: same app, token and state secret): the magnitude bound on client features,
states validated like requests whoever signed them (hostile payloads are signed here with the real secret),
strict base64 and the expiry of states, what ``/v1/model`` shows, no temporary directory left behind by
``--model-uri``, and an OpenAPI schema that refuses the bodies the server refuses."""

from __future__ import annotations

import base64
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import Server

import test_serve
from test_serve import DIM, SECRET, TOKEN, robot_body, start_body

# the module fixtures of tests/test_serve.py, by name: the same run, app, token and state secret
episode, monkeypatch_module, run_dir, server, world = (test_serve.episode, test_serve.monkeypatch_module,
                                                       test_serve.run_dir, test_serve.server, test_serve.world)
from vlndist.serve.state import StateCodec

BOUND = 1e4  # the documented bound on client feature values


def codec_of(srv, **kw) -> StateCodec:
    """The server's own state codec: the test knows the secret, so what it signs is genuine."""
    return StateCodec(SECRET, srv.call("GET", "/v1/model").json()["fingerprint"], **kw)


def robot_start(srv, **kw) -> dict:
    """The answer to a first client-features call that does not end the episode (the first seed whose
    greedy decision is a move)."""
    for seed in range(60):
        r = srv.call("POST", "/v1/act", robot_body(n_cands=3, seed=seed, max_steps=20, **kw))
        assert r.status_code == 200, r.text
        if r.json()["state"]:
            return r.json()
    pytest.skip("no seed gave a robot episode longer than one decision")


def later_robot(state: str, seed: int = 1, **obs) -> dict:
    return {"state": state, "heading": 0.5, "observation": {**robot_body(n_cands=2, seed=seed)["observation"], **obs}}


def assert_refused(r, status: int, kind: str, field: str | None = None, in_message: str | None = None):
    assert r.status_code == status, r.text[:500]
    err = r.json()["error"]
    assert err["kind"] == kind, err
    if field is not None:
        assert err["field"] == field and field in err["message"], err
    if in_message is not None:
        assert in_message in err["message"], err
    return err


def no_5xx(srv):
    assert ',status="5' not in srv.call("GET", "/metrics").text


# --- client feature magnitudes ---------------------------------------------------------------------------
def test_huge_features_are_refused_naming_the_field_and_index(server):
    cases = []
    body = robot_body()
    body["observation"]["pano"][5][1] = 1e5
    cases.append((body, "observation.pano", "[5][1]"))
    body = robot_body()
    body["observation"]["pano"] = [[3e38] * DIM for _ in range(36)]
    cases.append((body, "observation.pano", "[0][0]"))
    body = robot_body()
    body["observation"]["candidates"][1]["feature"][7] = 1e30
    cases.append((body, "observation.candidates[1].feature", "[7]"))
    body = robot_body()
    body["observation"]["candidates"][0]["feature"][0] = -(BOUND * (1 + 1e-6))
    cases.append((body, "observation.candidates[0].feature", "[0]"))
    body = robot_body()
    body["observation"]["candidates"][0]["feature"][2] = 1e39  # finite in JSON, over float32's range
    cases.append((body, "observation.candidates[0].feature", "[2]"))
    for body, field, index in cases:
        err = assert_refused(server.call("POST", "/v1/act", body), 422, "bad_features", field, index)
        assert "10000" in err["message"], err  # the bound is in the message
    # the same check on a later call of an episode
    a = robot_start(server)
    later = later_robot(a["state"])
    later["observation"]["pano"][0][3] = 65504.0  # float16's largest value: over the bound all the same
    assert_refused(server.call("POST", "/v1/act", later), 422, "bad_features", "observation.pano", "[0][3]")
    no_5xx(server)


def test_features_at_the_bound_give_finite_scores_on_every_step(server):
    """Features of +-1e4 everywhere (pano and candidates, first and later calls): every score is a number,
    the probabilities a distribution, and the state's stored node features stay finite."""
    rng = np.random.default_rng(3)

    def obs(k):
        return {"pano": (np.sign(rng.standard_normal((36, DIM))) * BOUND).tolist(),
                "candidates": [{"id": f"place{rng.integers(4)}", "heading": float(rng.uniform(-3, 3)),
                                "feature": (np.sign(rng.standard_normal(DIM)) * BOUND).tolist()} for _ in range(k)]}

    codec = codec_of(server)
    found_move = False
    for attempt in range(20):  # until an episode moves at least once (the greedy first choice may be STOP)
        body = {"instruction": "walk past the table and stop at the door", "heading": 0.2, "observation": obs(3),
                "max_steps": 6}
        for _ in range(6):
            r = server.call("POST", "/v1/act", body)
            assert r.status_code == 200, r.text
            a = r.json()
            assert all(isinstance(c["score"], float) and math.isfinite(c["score"]) for c in a["candidates"]), a
            assert abs(sum(a["probabilities"]) - 1) < 1e-9 and all(p >= 0 for p in a["probabilities"])
            if a["done"]:
                break
            found_move = True
            nf = np.frombuffer(codec.decode(a["state"])["nf"], dtype=np.float16)
            assert np.isfinite(nf).all() and np.abs(nf).max() <= BOUND
            body = {"state": a["state"], "heading": 1.0, "observation": obs(2)}
        if found_move:
            break
    assert found_move


def test_scores_and_probabilities_of_logits():
    """A valid candidate the model rules out (-inf, e.g. a vetoed STOP) gets probability 0 and a null score;
    NaN or +inf from the model is a fault, never a uniform distribution."""
    from vlndist.serve.batch_forward import scores_and_probabilities

    scores, probs = scores_and_probabilities(np.array([1.0, -np.inf, 3.0], np.float32))
    assert scores[0] == 1.0 and scores[1] is None and probs[1] == 0.0
    assert abs(sum(probs) - 1) < 1e-12 and probs[2] > probs[0] > 0
    scores, probs = scores_and_probabilities(np.array([3e38, -3e38], np.float32))  # finite extremes
    assert probs == [1.0, 0.0] and None not in scores
    for bad in ([np.nan, 1.0], [np.inf, 1.0], [-np.inf, -np.inf]):
        with pytest.raises(RuntimeError):
            scores_and_probabilities(np.array(bad, np.float32))


# --- states validated like requests ----------------------------------------------------------------------
def graph_payload(srv, ep) -> dict:
    """A genuine graph state one decision in (``a`` holds one action)."""
    a = srv.call("POST", "/v1/act", start_body(ep)).json()
    assert a["state"], a
    return codec_of(srv).decode(a["state"])


def signed(srv, payload: dict, drop: tuple = (), **changes) -> str:
    out = {k: v for k, v in {**payload, **changes}.items() if k not in drop}
    return codec_of(srv).encode(out)


def test_hostile_graph_states_signed_with_the_real_secret_are_4xx(server, episode):
    g = graph_payload(server, episode)
    assert g["k"] == "graph" and len(g["a"]) == 1 and g["ms"] == 8
    cases = [
        ({"ms": 10 ** 9}, "state.ms"), ({"ms": 0}, "state.ms"), ({"ms": 101}, "state.ms"), ({"ms": "8"}, "state.ms"),
        ({"ms": 1}, "state.a"),  # a state holds fewer decisions than its budget
        ({"a": [99]}, "state.a[0]"), ({"a": [-1]}, "state.a[0]"), ({"a": [2 ** 63 - 1]}, "state.a[0]"),
        ({"a": "x"}, "state.a"), ({"a": [0] * 200}, "state.a"),
        ({"tok": []}, "state.tok"), ({"tok": [10 ** 6]}, "state.tok[0]"), ({"tok": [0]}, "state.tok[0]"),
        ({"tok": "go"}, "state.tok"), ({"tok": [1] * 1000}, "state.tok"),
        ({"h": float("nan")}, "state.h"), ({"h": 100.0}, "state.h"), ({"h": "0"}, "state.h"),
        ({"scan": "x" * 1000}, "state.scan"), ({"scan": 5}, "state.scan"), ({"scan": "no-such-scan"}, "state.scan"),
        ({"start": None}, "state.start"), ({"start": "no-such-viewpoint"}, "state.start"),
        ({"sp": "diagonal"}, "state.sp"),
        ({"rs": {"shape": [1], "f32": b"\0\0\0\0"}}, "state.rs"),  # a recurrent state for a stateless model
        ({"zz": 1}, "state.zz"), ({"k": "other"}, "state.k"), ({"k": None}, "state.k"),
    ]
    for change, field in cases:
        t0 = time.perf_counter()
        r = server.call("POST", "/v1/act", {"state": signed(server, g, **change)})
        assert_refused(r, 422, "bad_state", field)
        assert time.perf_counter() - t0 < 10, change
    assert_refused(server.call("POST", "/v1/act", {"state": signed(server, g, drop=("start",))}), 422,
                   "bad_state", "state.start")
    assert server.call("POST", "/v1/act", {"state": signed(server, g)}).status_code == 200  # the genuine one
    no_5xx(server)


def test_hostile_robot_states_signed_with_the_real_secret_are_4xx(server):
    a = robot_start(server)
    r0 = codec_of(server).decode(a["state"])
    assert r0["k"] == "robot" and r0["a"] == 1 and r0["hist"] == [0] and len(r0["nodes"]) == 1
    node = list(r0["nodes"][0])
    inf_nf = np.full(DIM, np.inf, np.float16).tobytes()
    big_nf = np.full(DIM, 6e4, np.float16).tobytes()
    cases = [
        ({"ptr": 99}, "state.ptr"), ({"ptr": -5}, "state.ptr"), ({"ptr": 1.5}, "state.ptr"),
        ({"hist": "x"}, "state.hist"), ({"hist": [0, 0]}, "state.hist"), ({"hist": [7]}, "state.hist[0]"),
        ({"hist": []}, "state.hist"),
        ({"nodes": [[node[0], 5, 0, 0.0, 0.0]]}, "state.nodes[0]"), ({"nodes": []}, "state.nodes"),
        ({"nodes": [["x" * 1000, -1, 0, 0.0, 0.0]]}, "state.nodes[0][0]"), ({"nodes": "x"}, "state.nodes"),
        ({"nodes": [[node[0], -1, 3, 0.0, 0.0]]}, "state.nodes[0]"), ({"nodes": [node[:3]]}, "state.nodes[0][3]"),
        ({"nodes": [node, [node[0], 0, 1, 0.0, 0.0]]}, "state.nodes"),  # more nodes than decisions so far
        ({"nf": b""}, "state.nf"), ({"nf": inf_nf}, "state.nf"), ({"nf": big_nf}, "state.nf"), ({"nf": "abc"}, "state.nf"),
        ({"pend": None}, "state.pend"), ({"pend": ["x", float("nan"), 0.0]}, "state.pend[1]"),
        ({"pend": ["", 0.0, 0.0]}, "state.pend[0]"), ({"pend": "x"}, "state.pend"),
        ({"a": 0}, "state.a"), ({"a": 10 ** 9}, "state.a"), ({"a": 2}, "state.hist"), ({"ms": 10 ** 9}, "state.ms"),
        ({"ms": 1}, "state.a"),
        ({"tok": [10 ** 6]}, "state.tok[0]"), ({"rs": "x"}, "state.rs"), ({"extra": 1}, "state.extra"),
    ]
    for change, field in cases:
        r = server.call("POST", "/v1/act", later_robot(signed(server, r0, **change)))
        assert_refused(r, 422, "bad_state", field)
    r = server.call("POST", "/v1/act", later_robot(signed(server, r0, drop=("ptr",))))
    assert_refused(r, 422, "bad_state", "state.ptr")
    assert server.call("POST", "/v1/act", later_robot(a["state"])).status_code == 200  # the genuine one
    no_5xx(server)


def test_a_recurrent_state_must_be_finite():
    from vlndist.serve.batch_forward import unpack_state

    template = torch.zeros(1, 2)
    ok = {"shape": [1, 2], "f32": np.array([[0.5, -1.0]], np.float32).tobytes()}
    assert torch.equal(unpack_state(ok, template), torch.tensor([[0.5, -1.0]]))
    for bad in ([[np.nan, 0.0]], [[np.inf, 0.0]], [[1e30, 0.0]]):
        with pytest.raises(ValueError):
            unpack_state({"shape": [1, 2], "f32": np.array(bad, np.float32).tobytes()}, template)


# --- strict base64, expiry -------------------------------------------------------------------------------
def test_state_base64_is_strict(server, episode):
    state = server.call("POST", "/v1/act", start_body(episode)).json()["state"]
    v, p, t = state.split(".")
    assert server.call("POST", "/v1/act", {"state": state}).status_code == 200
    raw = base64.urlsafe_b64decode(p + "=" * (-len(p) % 4))
    same_bytes = [c for c in "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_" if c != p[-1]
                  and base64.urlsafe_b64decode(p[:-1] + c + "=" * (-len(p) % 4)) == raw]
    bad = [f"{v}.{p[:7]}!!{p[7:]}.{t}", f"{v}.{p}.{t[:5]}!!{t[5:]}", f"{v}.{p} .{t}", f"{v}.{p}.{t}=",
           f"{v}.{p}==.{t}", f"{v}.{p[:9]}\n{p[9:]}.{t}", f"{v}.{p}.{t[:-1]}+", f"{v}.{p[:-1]}/.{t}"]
    bad += [f"{v}.{p[:-1]}{c}.{t}" for c in same_bytes[:2]]  # another spelling of the same bytes
    for s in bad:
        assert_refused(server.call("POST", "/v1/act", {"state": s}), 422, "bad_state", "state", "base64url")
    no_5xx(server)


def test_states_expire(server, episode):
    codec = codec_of(server)
    payload = graph_payload(server, episode)
    now = time.time()
    assert server.call("POST", "/v1/act", {"state": codec.encode(payload, issued_at=now - 3600)}).status_code == 200
    r = server.call("POST", "/v1/act", {"state": codec.encode(payload, issued_at=now - 2 * 86400)})
    assert_refused(r, 422, "state_expired", "state", "86400")
    r = server.call("POST", "/v1/act", {"state": codec.encode(payload, issued_at=now + 86400)})
    assert_refused(r, 422, "bad_state", "state.iat")
    # a state with no issue time (or a bad one) cannot be dated
    import msgpack

    from vlndist.serve.state import _b64

    for iat in (None, "yesterday", -1, 2 ** 40):
        body = {**payload} if iat is None else {**payload, "iat": iat}
        raw = msgpack.packb(body, use_bin_type=True)
        text = f"v1.{_b64(raw)}.{_b64(codec._tag(raw))}"
        r = server.call("POST", "/v1/act", {"state": text})
        assert r.status_code == 422 and r.json()["error"]["kind"] in ("state_expired", "bad_state"), r.text
    no_5xx(server)


def test_state_codec_ttl():
    codec = StateCodec("s", "fp", ttl_s=60)
    assert codec.decode(codec.encode({"k": "x"}, issued_at=time.time() - 30)) == {"k": "x"}
    with pytest.raises(Exception) as e:
        codec.decode(codec.encode({"k": "x"}, issued_at=time.time() - 61))
    assert e.value.kind == "state_expired" and e.value.status == 422
    never = StateCodec("s", "fp", ttl_s=None)
    assert never.decode(never.encode({"k": "x"}, issued_at=time.time() - 10 * 365 * 86400)) == {"k": "x"}


@pytest.fixture(scope="module")
def short_ttl_server(run_dir, monkeypatch_module):
    """``vlndist serve --state-ttl 60`` as the CLI parses and builds it."""
    from vlndist.cli import build_parser
    from vlndist.serve.cli import build_local_app

    monkeypatch_module.setenv("VLNDIST_API_TOKEN", TOKEN)
    monkeypatch_module.setenv("VLNDIST_STATE_SECRET", SECRET)
    args = build_parser().parse_args(["serve", "--checkpoint", str(run_dir), "--state-ttl", "60"])
    assert args.state_ttl == 60
    s = Server(build_local_app(args), token=TOKEN)
    yield s
    s.stop()


def test_serve_state_ttl_option(short_ttl_server, episode):
    from vlndist.cli import build_parser

    srv = short_ttl_server
    codec = codec_of(srv)
    payload = graph_payload(srv, episode)
    assert srv.call("POST", "/v1/act", {"state": codec.encode(payload, issued_at=time.time() - 30)}).status_code == 200
    r = srv.call("POST", "/v1/act", {"state": codec.encode(payload, issued_at=time.time() - 61)})
    assert_refused(r, 422, "state_expired", "state", "60")
    assert build_parser().parse_args(["serve", "--checkpoint", "x"]).state_ttl == 86400
    assert build_parser().parse_args(["serve", "--checkpoint", "x", "--state-ttl", "0"]).state_ttl == 0
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--checkpoint", "x", "--state-ttl", "-5"])


# --- /v1/model, --model-uri --------------------------------------------------------------------------------
def _strings(obj):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield str(k)
            yield from _strings(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _strings(v)
    elif isinstance(obj, str):
        yield obj


def test_model_shows_names_not_paths(server, run_dir, world):
    m = server.call("GET", "/v1/model").json()
    assert m["source"] == run_dir.name and m["data"] == world.name
    text = json.dumps(m)
    assert str(run_dir) not in text and str(world) not in text and str(Path.home()) not in text
    assert not [s for s in _strings(m) if s.startswith("/")]


def test_model_info_reduces_sources_and_feature_paths_to_names(run_dir, world):
    from vlndist.serve.engine import Engine

    engine = Engine.load(run_dir / "policy", world, {"source": str(run_dir)})
    assert engine.model_info(full=True)["source"] == run_dir.name
    for given, shown in (("models:/vlndist@champion", "models:/vlndist@champion"), ("runs:/abc/model", "runs:/abc/model"),
                         (f"file://{run_dir}/", run_dir.name), ("s3://bucket/models/m1", "m1"), ("mlflow", "mlflow")):
        engine.info["source"] = given
        assert engine.model_info(full=True)["source"] == shown, given
    engine.meta = {**engine.meta, "feature_options": {"kind": "tsv", "path": str(world / "features" / "x.tsv")}}
    assert engine.model_info(full=True)["feature_options"] == {"kind": "tsv", "path": "x.tsv"}


def test_model_uri_leaves_no_temporary_directory(run_dir, world, episode, tmp_path, monkeypatch):
    from vlndist.serve.cli import build_local_app
    from vlndist.serve.loading import load_engine

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    engine = load_engine(model_uri=str(run_dir), data=str(world))
    assert list(tmp.iterdir()) == []
    assert engine.model_info(full=True)["source"] == run_dir.name
    # the loaded policy is in memory: it still decides with the download gone
    src_engine = load_engine(checkpoint=str(run_dir))
    assert engine.fingerprint == src_engine.fingerprint
    with pytest.raises(ValueError):  # a failed download leaves nothing behind either
        load_engine(model_uri=str(tmp_path / "no-such-model"), data=str(world))
    assert list(tmp.iterdir()) == []
    monkeypatch.setenv("VLNDIST_STATE_SECRET", SECRET)
    monkeypatch.delenv("VLNDIST_API_TOKEN", raising=False)
    from vlndist.cli import build_parser

    app = build_local_app(build_parser().parse_args(["serve", "--model-uri", str(run_dir), "--data", str(world)]))
    assert list(tmp.iterdir()) == []
    srv = Server(app)
    try:
        r = srv.call("POST", "/v1/navigate", start_body(episode))
        assert r.status_code == 200, r.text
        assert srv.call("GET", "/v1/model").json()["source"] == run_dir.name
    finally:
        srv.stop()


# --- the OpenAPI schema refuses what the server refuses ----------------------------------------------------
def test_openapi_schema_agrees_with_the_server(server, episode):
    jsonschema = pytest.importorskip("jsonschema")
    spec = server.call("GET", "/openapi.json").json()

    def validator(name):
        return jsonschema.Draft202012Validator({"$ref": f"#/components/schemas/{name}",
                                                "components": spec["components"]})

    nav, act = validator("NavigateRequest"), validator("ActRequest")
    first = server.call("POST", "/v1/act", start_body(episode)).json()
    state, here = first["state"], (first["walk"] or [episode.start])[-1]
    robot = robot_body()
    cases = [
        (nav, "/v1/navigate", start_body(episode)),
        (nav, "/v1/navigate", {**start_body(episode), "instruction": ""}),
        (act, "/v1/act", {}),
        (act, "/v1/act", start_body(episode)),
        (act, "/v1/act", {**start_body(episode), "instruction": ""}),
        (act, "/v1/act", {k: v for k, v in start_body(episode).items() if k != "instruction"}),
        (act, "/v1/act", {"instruction": "go"}),
        (act, "/v1/act", {"instruction": "go", "scan": episode.scan}),
        (act, "/v1/act", {"scan": episode.scan, "viewpoint": episode.start}),
        (act, "/v1/act", {"heading": 0.5}),
        (act, "/v1/act", {"state": state}),
        (act, "/v1/act", {"state": state, "viewpoint": here}),
        (act, "/v1/act", {"state": state, "instruction": None, "scan": None}),
        (act, "/v1/act", {"state": state, "instruction": "go"}),
        (act, "/v1/act", {"state": state, "scan": episode.scan}),
        (act, "/v1/act", {"state": state, "max_steps": 3}),
        (act, "/v1/act", {"state": state, "action_space": "tree"}),
        (act, "/v1/act", {"state": None, **start_body(episode)}),
        (act, "/v1/act", robot),
        (act, "/v1/act", {**robot, "instruction": ""}),
        (act, "/v1/act", {**robot, "scan": episode.scan}),
        (act, "/v1/act", {**robot, "scan": None}),
        (act, "/v1/act", {k: v for k, v in robot.items() if k != "instruction"}),
        (act, "/v1/act", {**start_body(episode), "observation": robot["observation"]}),
    ]
    for v, path, body in cases:
        accepted = server.call("POST", path, body).status_code == 200
        assert v.is_valid(body) == accepted, (path, {k: (x if len(str(x)) < 80 else "...") for k, x in body.items()},
                                              accepted, [e.message[:200] for e in v.iter_errors(body)])
    assert sum(v.is_valid(b) for v, _, b in cases) >= 8  # the valid bodies are valid
    # the schema's rules are the ones pydantic-free clients can read: instruction must be non-empty
    props = spec["components"]["schemas"]["NavigateRequest"]["properties"]["instruction"]
    assert props.get("minLength") == 1
