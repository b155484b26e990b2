"""The policy inference HTTP endpoint through real servers: uvicorn on a loopback port (in a
thread) and Ray Serve with a local Ray started from deploy/serve.yaml (slow)."""

from __future__ import annotations

import asyncio
import dataclasses
import random
from argparse import Namespace
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import yaml
from conftest import Client, Server, free_port

from vlndist.data import DataDir
from vlndist.data.synth import SynthConfig, generate_world
from vlndist.data.tokenizer import Vocabulary
from vlndist.models import TreeTransformer, build_policy, load_policy
from vlndist.serve.engine import Decision, Engine
from vlndist.serve.schemas import NavigateRequest, parse
from vlndist.serve.state import StateCodec

TOKEN = "test-token-123"
SECRET = "test-secret"
DIM = 32
MODEL = {"hidden": 32, "heads": 2, "ffn": 64, "language_layers": 1, "cross_layers": 1}
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("serve") / "world"
    generate_world(out, SynthConfig.with_scans(3), seed=0)
    return out


@pytest.fixture(scope="module")
def episode(world):
    return DataDir(world).episodes("val_seen")[0]


@pytest.fixture(scope="module")
def run_dir(world, episode, tmp_path_factory) -> Path:
    """A run directory (RUN/policy + RUN/config.yaml) of an untrained tiny Tree-Transformer whose greedy
    episode is several steps long and uses at least one tree-space x-via-y move (the first such seed)."""
    data = DataDir(world)
    vocab = Vocabulary.build(e.instruction for e in data.episodes("train"))
    run = tmp_path_factory.mktemp("run")
    (run / "config.yaml").write_text(yaml.safe_dump({"data": str(world), "model": "tree_transformer"}))
    req = parse(NavigateRequest, {"scan": episode.scan, "viewpoint": episode.start, "heading": episode.heading,
                                  "instruction": episode.instruction})
    for seed in range(40):
        torch.manual_seed(seed)
        policy = build_policy("tree_transformer", MODEL, len(vocab), DIM)
        policy.save(run / "policy", vocab, {"feature_options": {"dim": DIM}, "env": {"action_space": "tree", "max_steps": 8},
                                            "update": 7})
        engine = Engine.load(run / "policy", world)

        async def decide(item):
            return engine.decide([item])[0]
        out = asyncio.run(engine.navigate(req, decide))
        if out["steps"] >= 3 and any(len(d["walk"]) > 1 for d in out["decisions"]):
            return run
    pytest.fail("no seed gave a multi-step episode with an x-via-y move")


@pytest.fixture(scope="module")
def server(run_dir, monkeypatch_module):
    """``vlndist serve`` as the CLI builds it (token and state secret from the environment), on uvicorn."""
    from vlndist.serve.cli import build_local_app

    monkeypatch_module.setenv("VLNDIST_API_TOKEN", TOKEN)
    monkeypatch_module.setenv("VLNDIST_STATE_SECRET", SECRET)
    args = Namespace(checkpoint=str(run_dir), model_uri=None, data=None, max_body_bytes=1 << 20, max_batch_size=32,
                     batch_wait_ms=2.0, torch_threads=None)
    s = Server(build_local_app(args), token=TOKEN)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


def start_body(ep, **kw):
    return {"scan": ep.scan, "viewpoint": ep.start, "heading": ep.heading, "instruction": ep.instruction, **kw}


def act_episode(srv, ep, **kw) -> tuple[list[str], list[dict]]:
    """Drive /v1/act step by step (greedy) from the start; returns the walked trajectory and the answers."""
    traj, answers, body = [ep.start], [], start_body(ep, **kw)
    for _ in range(200):
        r = srv.call("POST", "/v1/act", body)
        assert r.status_code == 200, r.text
        a = r.json()
        assert a["viewpoint"] == traj[-1]
        answers.append(a)
        traj += a["walk"]
        if a["done"]:
            assert a["state"] is None
            return traj, answers
        body = {"state": a["state"], "viewpoint": traj[-1]}
    raise AssertionError("act episode did not end")


# --- valid calls --------------------------------------------------------------------------------------
def test_health_model_openapi_and_auth(server):
    assert server.call("GET", "/healthz", token=None).json() == {"status": "ok"}
    for path in ("/v1/model", "/metrics", "/openapi.json"):
        r = server.call("GET", path, token=None)
        assert r.status_code == 401 and r.json()["error"]["kind"] == "auth", path
        assert server.call("GET", path, token="wrong").status_code == 403
    r = server.call("POST", "/v1/navigate", {"scan": "x"}, token=None)
    assert r.status_code == 401
    m = server.call("GET", "/v1/model").json()
    assert m["name"] == "tree_transformer" and m["version"] == "update-7" and len(m["fingerprint"]) == 16
    assert m["feature_dim"] == DIM and m["config"]["hidden"] == 32
    spec = server.call("GET", "/openapi.json").json()
    assert {"/v1/navigate", "/v1/act", "/healthz", "/v1/model", "/metrics"} <= set(spec["paths"])
    body = spec["paths"]["/v1/act"]["post"]["requestBody"]["content"]
    assert {"application/json", "application/msgpack"} <= set(body)
    assert "instruction" in spec["components"]["schemas"]["NavigateRequest"]["properties"]


def test_navigate_whole_episode(server, episode):
    r = server.call("POST", "/v1/navigate", start_body(episode))
    assert r.status_code == 200, r.text
    out = r.json()
    traj = out["trajectory"]
    assert traj[0] == episode.start and out["stop_viewpoint"] == traj[-1]
    assert out["steps"] == len(out["decisions"]) >= 3
    assert [episode.start] + [v for d in out["decisions"] for v in d["walk"]] == traj
    for d in out["decisions"]:
        assert abs(sum(c["probability"] for c in d["candidates"]) - 1) < 1e-6
        assert d["candidate"]["index"] == d["action"]
        assert max(d["candidates"], key=lambda c: c["probability"])["index"] == d["action"]  # greedy
    tree = out["tree"]
    assert tree[0]["parent"] == -1 and tree[0]["viewpoint"] == episode.start
    assert all(0 <= n["parent"] < n["node"] for n in tree[1:])
    assert set(traj) == {n["viewpoint"] for n in tree}
    assert out["model"]["name"] == "tree_transformer"


@pytest.mark.parametrize("space", ["tree", "panoramic"])
def test_act_step_by_step_matches_navigate(server, episode, space):
    nav = server.call("POST", "/v1/navigate", start_body(episode, action_space=space)).json()
    traj, answers = act_episode(server, episode, action_space=space)
    assert traj == nav["trajectory"]
    assert [a["action"] for a in answers] == [d["action"] for d in nav["decisions"]]
    if space == "tree":
        assert any(len(a["walk"]) > 1 for a in answers)  # an x-via-y move came back as the walk to execute


def test_msgpack_bodies(server, episode):
    r = server.call("POST", "/v1/navigate", start_body(episode), msgpack_io=True)
    assert r.status_code == 200 and r.headers["content-type"] == "application/msgpack"
    out = msgpack.unpackb(r.content)
    assert out["trajectory"] == server.call("POST", "/v1/navigate", start_body(episode)).json()["trajectory"]
    r = server.call("POST", "/v1/act", {"scan": "nope", "viewpoint": "x", "instruction": "go"}, msgpack_io=True)
    assert r.status_code == 422 and msgpack.unpackb(r.content)["error"]["field"] == "scan"


def robot_body(n_cands=2, dim=DIM, seed=0, **kw):
    rng = np.random.default_rng(seed)
    obs = {"pano": rng.random((36, dim)).tolist(),
           "candidates": [{"id": f"place{i}", "heading": 0.4 * i - 0.5, "elevation": 0.0,
                           "feature": rng.random(dim).tolist()} for i in range(n_cands)]}
    return {"instruction": "walk past the table and stop at the door", "heading": 0.2, "observation": obs, **kw}


def test_act_with_client_features(server):
    r = server.call("POST", "/v1/act", robot_body())
    assert r.status_code == 200, r.text
    a = r.json()
    assert len(a["probabilities"]) == 3 and abs(sum(a["probabilities"]) - 1) < 1e-6
    assert a["stop"] or a["walk"] == [a["candidate"]["viewpoint"]]
    if not a["done"]:
        nxt = robot_body(n_cands=3, seed=1)
        r = server.call("POST", "/v1/act", {"state": a["state"], "heading": 1.0, "observation": nxt["observation"]})
        assert r.status_code == 200, r.text
        assert r.json()["step"] == 1 and len(r.json()["probabilities"]) == 4


def node_frame_copy(policy_dir: Path, out: Path) -> Path:
    """The same weights saved as a Tree-Transformer with ``angle_frame="node"`` (it adds no weights)."""
    policy, vocab, meta = load_policy(policy_dir)
    node = TreeTransformer(dataclasses.replace(policy.config, angle_frame="node"), len(vocab), policy.feature_dim)
    node.load_state_dict(policy.state_dict())
    node.save(out, vocab, {k: v for k, v in meta.items() if k not in ("format", "model", "config", "vocab", "feature_dim")})
    return out


@pytest.mark.parametrize("frame", ["agent", "node"])
def test_engine_batched_forward_equals_single_rows(run_dir, world, episode, frame, tmp_path):
    """Rows of different shapes (tree vs panoramic: different candidate and tree widths) in one forward give
    what each gives alone: padding and stacking change nothing, the node frame's ``node_heading`` included."""
    policy_dir = run_dir / "policy" if frame == "agent" else node_frame_copy(run_dir / "policy", tmp_path / "policy")
    engine = Engine.load(policy_dir, world)
    assert engine.policy.config.angle_frame == frame
    rows = []
    for space in ("tree", "panoramic"):
        env = engine.start(episode.scan, episode.start, episode.heading, engine.env_config(space, None))
        rows.append(Decision(engine.inputs(env.obs), engine.tokens(episode.instruction)))
    rows.append(Decision(rows[0].inputs, engine.tokens("turn left and stop at the bed")))
    # rows given as observations are built inside the batch, grouped by shape, mixed with prebuilt rows
    for space in ("panoramic", "tree", "tree"):
        env = engine.start(episode.scan, episode.start, episode.heading + 1.0, engine.env_config(space, None))
        if space == "tree":
            env.step(np.array([1], dtype=np.int64))
        rows.append(Decision(None, engine.tokens(episode.instruction), obs=env.obs))
    together = engine.decide(rows)
    assert len(together) == 6
    for row, res in zip(rows, together):
        alone = engine.decide([row])[0]
        np.testing.assert_allclose(res.logits, alone.logits, rtol=1e-4, atol=1e-5)
    le8, le4 = (engine.metrics.registry.get_sample_value("vlndist_batch_size_bucket", {"le": le})
                for le in ("8.0", "4.0"))
    assert le8 - le4 >= 1  # a batch of 6 was counted


@pytest.mark.parametrize("space", ["tree", "panoramic"])
def test_act_continuing_a_kept_env_equals_replaying_the_state(run_dir, world, episode, space):
    """/v1/act keeps each episode's env between calls (LRU); a call whose env is gone (another replica's state,
    an eviction) replays the decisions instead. Both give the same answers, step by step."""
    import asyncio

    from vlndist.serve.schemas import ActRequest

    async def play(engine, forget: bool):
        decide = lambda d: asyncio.sleep(0, engine.decide([d])[0])  # noqa: E731
        req = ActRequest(instruction=episode.instruction, scan=episode.scan, viewpoint=episode.start,
                         heading=episode.heading, action_space=space)
        answer, payload, out = None, None, []
        while True:
            answer, payload = await engine.act(req if payload is None else ActRequest(), payload, decide)
            out.append((answer["viewpoint"], answer["action"], [round(p, 5) for p in answer["probabilities"]]))
            if payload is None:
                return out, len(engine._live)
            if forget:
                engine._live.clear()

    kept, n_kept = asyncio.run(play(Engine.load(run_dir / "policy", world), forget=False))
    replayed, _ = asyncio.run(play(Engine.load(run_dir / "policy", world), forget=True))
    assert kept == replayed and len(kept) >= 2
    assert n_kept == 0  # the finished episode's env is not kept


def test_concurrent_acts_are_batched(server, episode):
    before = server.call("GET", "/metrics").text
    with ThreadPoolExecutor(8) as pool:
        rs = list(pool.map(lambda _: server.call("POST", "/v1/act", start_body(episode)), range(16)))
    assert all(r.status_code == 200 for r in rs)
    assert len({r.json()["action"] for r in rs}) == 1  # the same decision whatever the batch

    def counts(text):
        get = lambda name: float(next(l.split()[-1] for l in text.splitlines() if l.startswith(name)))  # noqa: E731
        return get("vlndist_batch_size_count"), get("vlndist_batch_size_sum")
    (c0, s0), (c1, s1) = counts(before), counts(server.call("GET", "/metrics").text)
    assert s1 - s0 == 16 and c1 - c0 < 16  # 16 decisions in fewer forwards


# --- bad input ----------------------------------------------------------------------------------------
def _bad_cases(ep):
    base = start_body(ep)
    nan_feat = robot_body()
    nan_feat["observation"]["candidates"][0]["feature"][3] = float("nan")
    inf_pano = robot_body()
    inf_pano["observation"]["pano"][5][1] = float("inf")
    short_feat = robot_body()
    short_feat["observation"]["candidates"][1]["feature"] = [0.0] * (DIM - 1)
    short_pano = robot_body()
    short_pano["observation"]["pano"] = short_pano["observation"]["pano"][:35]
    return [
        ("/v1/navigate", {**base, "scan": "no-such-scan"}, 422, "scan"),
        ("/v1/navigate", {**base, "viewpoint": "no-such-viewpoint"}, 422, "viewpoint"),
        ("/v1/navigate", {**base, "instruction": "   "}, 422, "instruction"),
        ("/v1/navigate", {**base, "instruction": "go " * 300}, 422, "instruction"),
        ("/v1/navigate", {**base, "instruction": "x" * 3000}, 422, "instruction"),
        ("/v1/navigate", {**base, "heading": "north"}, 422, "heading"),
        ("/v1/navigate", {**base, "heading": float("nan")}, 422, "heading"),
        ("/v1/navigate", {**base, "max_steps": 0}, 422, "max_steps"),
        ("/v1/navigate", {**base, "max_steps": True}, 422, "max_steps"),
        ("/v1/navigate", {**base, "action_space": "diagonal"}, 422, "action_space"),
        ("/v1/navigate", {**base, "surprise": 1}, 422, "surprise"),
        ("/v1/navigate", [1, 2, 3], 422, "body"),
        ("/v1/act", {**base, "scan": "no-such-scan"}, 422, "scan"),
        ("/v1/act", {"instruction": "go"}, 422, "scan"),
        ("/v1/act", nan_feat, 422, "observation.candidates[0].feature"),
        ("/v1/act", inf_pano, 422, "observation.pano"),
        ("/v1/act", short_feat, 422, "observation.candidates[1].feature"),
        ("/v1/act", short_pano, 422, "observation.pano"),
        ("/v1/act", {"state": "not-a-state"}, 422, "state"),
        ("/v1/act", {"state": 12}, 422, "state"),
    ]


def test_each_bad_input_is_a_4xx_naming_the_field(server, episode):
    for path, body, status, field in _bad_cases(episode):
        r = server.call("POST", path, body)
        assert r.status_code == status, (path, body if len(str(body)) < 300 else field, r.text)
        err = r.json()["error"]
        assert err["field"] == field and field in err["message"], (field, err)
    raw_cases = [(b"{not json", "application/json", 400, "body"), (b"", "application/json", 400, "body"),
                 (b"\xc1\xc1", "application/msgpack", 400, "body"), (b"scan=x", "text/plain", 415, "content-type"),
                 (b"[" * 5000 + b"]" * 5000, "application/json", 400, "body"),  # nested too deep
                 (b"[" * 100000 + b"]" * 100000, "application/json", 413, "body"),  # more arrays than any request
                 (b" " * (1 << 20) + b"{}", "application/json", 413, "body")]
    for raw, ctype, status, field in raw_cases:
        r = server.call("POST", "/v1/navigate", raw=raw, headers={"Content-Type": ctype})
        assert r.status_code == status and r.json()["error"]["field"] == field, (raw[:20], r.text)
    assert server.call("GET", "/v1/nowhere").status_code == 404
    assert server.call("GET", "/v1/navigate").status_code == 405
    assert server.call("GET", "/healthz").status_code == 200
    metrics = server.call("GET", "/metrics").text
    for kind in ("validation", "unknown_scan", "unknown_viewpoint", "bad_features", "bad_state", "body_too_large",
                 "malformed_body", "unsupported_media_type", "auth", "instruction_too_long"):
        assert f'vlndist_errors_total{{kind="{kind}"}}' in metrics, kind
    assert 'vlndist_requests_total{endpoint="/v1/navigate",status="422"}' in metrics
    assert 'vlndist_request_seconds_bucket{endpoint="/v1/navigate",le="+Inf"}' in metrics
    assert ',status="500"' not in metrics


def test_tampered_or_foreign_state_is_refused(server, episode, run_dir):
    a = server.call("POST", "/v1/act", start_body(episode)).json()
    assert a["state"] and not a["done"]
    version, payload, tag = a["state"].split(".")
    flipped = payload[:10] + ("A" if payload[10] != "A" else "B") + payload[11:]
    for bad in (f"{version}.{flipped}.{tag}", f"{version}.{payload}.{tag[::-1]}", f"{version}.{payload}"):
        r = server.call("POST", "/v1/act", {"state": bad})
        assert r.status_code in (403, 422) and r.json()["error"]["field"] == "state", r.text
    fp = server.call("GET", "/v1/model").json()["fingerprint"]
    engine_payload = StateCodec(SECRET, fp).decode(a["state"])  # the test knows the secret: a genuine state
    for codec in (StateCodec("another-secret", fp), StateCodec(SECRET, "another-model")):
        r = server.call("POST", "/v1/act", {"state": codec.encode(engine_payload)})
        assert r.status_code == 403 and r.json()["error"]["kind"] == "bad_state"
    r = server.call("POST", "/v1/act", {"state": "v1." + "A" * 300_000 + ".x"})
    assert r.status_code == 413 and r.json()["error"]["field"] == "state"
    # a genuine state still works afterwards, and the position check names the field
    assert server.call("POST", "/v1/act", {"state": a["state"]}).status_code == 200
    if a["walk"]:
        r = server.call("POST", "/v1/act", {"state": a["state"], "viewpoint": episode.start})
        assert r.status_code == 409 and r.json()["error"]["field"] == "viewpoint"


def _mutate(rng: random.Random, body):
    """A random corruption of a JSON body: drop, retype or replace one field, at any depth."""
    junk = [None, True, -1, 0, 10**30, 1e308, -1e308, "", "x" * 5000, [], {}, [1, "a"], {"a": 1}, "NaN", 3.5]
    if isinstance(body, dict) and body:
        key = rng.choice(list(body))
        out = dict(body)
        choice = rng.random()
        if choice < 0.2:
            del out[key]
        elif choice < 0.6:
            out[key] = rng.choice(junk)
        elif choice < 0.8:
            out[key] = _mutate(rng, body[key])
        else:
            out["extra_" + str(rng.randint(0, 9))] = rng.choice(junk)
        return out
    if isinstance(body, list) and body:
        out = list(body)
        i = rng.randrange(len(out))
        out[i] = _mutate(rng, out[i]) if rng.random() < 0.5 else rng.choice(junk)
        return out
    return rng.choice(junk)


def test_fuzz_never_a_5xx(server, episode):
    """A seeded property test (hypothesis is not installed): random corruptions of valid bodies of both
    POST endpoints, in JSON and msgpack; never a 5xx, and the server is alive afterwards."""
    rng = random.Random(7)
    state = server.call("POST", "/v1/act", start_body(episode)).json()["state"]
    seeds = [("/v1/navigate", start_body(episode)), ("/v1/act", start_body(episode)),
             ("/v1/act", {"state": state, "viewpoint": episode.start}), ("/v1/act", robot_body(n_cands=1))]
    for i in range(120):
        path, body = rng.choice(seeds)
        for _ in range(rng.randint(1, 3)):
            body = _mutate(rng, body)
        try:
            packable = msgpack.packb(body) is not None
        except OverflowError:  # 10**30 has no msgpack form: send that one as JSON
            packable = False
        r = server.call("POST", path, body, msgpack_io=packable and i % 3 == 0)
        assert r.status_code < 500, (path, str(body)[:300], r.status_code, r.content[:300])
    assert server.call("GET", "/healthz").status_code == 200
    assert server.call("POST", "/v1/navigate", start_body(episode)).status_code == 200


# --- Ray Serve ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_ray_serve_from_deploy_config(run_dir, episode, monkeypatch):
    """deploy/serve.yaml's application, built by its builder and run by Ray Serve on a local Ray: the same
    API, batched with @serve.batch, and /v1/act step by step equals /v1/navigate across two replicas."""
    ray = pytest.importorskip("ray")
    from ray import serve

    from vlndist.serve.ray_app import build_app

    monkeypatch.setenv("VLNDIST_API_TOKEN", TOKEN)
    monkeypatch.delenv("VLNDIST_STATE_SECRET", raising=False)  # the builder makes one for every replica
    cfg = yaml.safe_load((REPO / "deploy" / "serve.yaml").read_text())
    spec = cfg["applications"][0]
    assert spec["import_path"] == "vlndist.serve.ray_app:build_app"
    args = {**spec["args"], "checkpoint": str(run_dir), "num_replicas": 2, "num_cpus": 0.5}
    port = free_port()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        serve.start(http_options={"host": cfg["http_options"]["host"], "port": port})
        serve.run(build_app(args), name=spec["name"], route_prefix=spec["route_prefix"])
        srv = Client(f"http://127.0.0.1:{port}", token=TOKEN)
        assert srv.call("GET", "/healthz", token=None).status_code == 200
        assert srv.call("GET", "/v1/model", token=None).status_code == 401
        assert srv.call("GET", "/v1/model").json()["name"] == "tree_transformer"
        docs = srv.call("GET", "/docs", token=None)  # Swagger UI from the replica's own files
        assert docs.status_code == 200 and "/docs/assets/swagger-ui-bundle.js" in docs.text
        assert srv.call("GET", "/docs/assets/swagger-ui.css", token=None).headers["content-type"].startswith("text/css")
        nav = srv.call("POST", "/v1/navigate", start_body(episode)).json()
        traj, _ = act_episode(srv, episode)
        assert traj == nav["trajectory"]
        a = srv.call("POST", "/v1/act", start_body(episode)).json()
        v, p, t = a["state"].split(".")
        wrong = t[:5] + ("A" if t[5] != "A" else "B") + t[6:]  # another tag, still canonical base64url
        r = srv.call("POST", "/v1/act", {"state": f"{v}.{p}.{wrong}"})
        assert r.status_code == 403 and r.json()["error"]["field"] == "state"
        r = srv.call("POST", "/v1/navigate", {**start_body(episode), "viewpoint": "nowhere"})
        assert r.status_code == 422 and r.json()["error"]["field"] == "viewpoint"
        with ThreadPoolExecutor(8) as pool:
            rs = list(pool.map(lambda _: srv.call("POST", "/v1/act", start_body(episode)), range(16)))
        assert all(r.status_code == 200 for r in rs) and len({r.json()["action"] for r in rs}) == 1
    finally:
        serve.shutdown()
        ray.shutdown()
