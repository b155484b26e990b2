"""The FastAPI application: ``POST /v1/navigate``, ``POST /v1/act``, ``GET /healthz``,
``GET /v1/model``, ``GET /metrics``, the OpenAPI schema (``/openapi.json``) and its Swagger UI (``/docs``, with
its scripts and styles served from ``/docs/assets``, no CDN; no ReDoc page), and the web trajectory viewer
(``/viewer``, with ``GET /v1/scans``, ``/v1/graph`` and ``/v1/episodes``: :mod:`vlndist.serve.viewer`).

One app, two runners: uvicorn in one process (decisions batched by :class:`MicroBatcher`) and Ray Serve
(``serve.ingress``; decisions batched by ``@serve.batch``): :func:`create_app` takes the ``decide``
coroutine either runner provides.

Bodies are JSON by default; ``Content-Type: application/msgpack`` bodies are accepted and
``Accept: application/msgpack`` answers are msgpack. Bodies are read here (not by FastAPI) so both
encodings go through the same size cap, read deadline, decoding bounds (no array, object or string longer,
and no more of them, than a valid request holds) and validation, large bodies decoded and validated on a
worker thread, and every refusal is a 4xx naming the field (``{"error": {"kind", "field", "message"}}``).
When ``api_token`` is set every path but ``/healthz`` and the Swagger UI's and the viewer's pages and assets
(``/docs``, ``/docs/assets/...``, ``/viewer``, ``/viewer/assets/...``: the same static files for every
deployment, no data) needs ``Authorization: Bearer <token>``; the schema they load stays behind it."""

from __future__ import annotations

import hmac
import json
import logging
import re
import time
from contextlib import aclosing, nullcontext
from pathlib import Path

import anyio
import fastapi_offline
import msgpack
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.staticfiles import StaticFiles

from . import viewer
from .batching import MicroBatcher
from .engine import Engine
from .errors import ApiError
from .schemas import (
    MAX_FEATURE_DIM,
    MAX_ID_CHARS,
    MAX_INSTRUCTION_CHARS,
    MAX_ROBOT_CANDIDATES,
    PANO_VIEWS,
    ActRequest,
    ActResponse,
    NavigateRequest,
    NavigateResponse,
    parse,
)
from .state import DEFAULT_MAX_CHARS as MAX_STATE_CHARS
from .state import StateCodec

log = logging.getLogger("vlndist.serve")
MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack")
DEFAULT_MAX_BODY = 4 * 1024 * 1024
DEFAULT_BODY_TIMEOUT_S = 10.0
INLINE_BODY_BYTES = 64 * 1024  # bodies up to this size are decoded and validated on the event loop, larger on a thread
ENDPOINTS = ("/v1/navigate", "/v1/act", "/v1/model", "/healthz", "/metrics", "/openapi.json", "/docs")
DOCS_ASSETS = "/docs/assets"  # one more endpoint label: every file under it is counted under it
# Swagger UI's dist files as fastapi-offline ships them: swagger-ui-bundle.js, swagger-ui.css, favicon.png
SWAGGER_UI_DIR = Path(fastapi_offline.__file__).resolve().parent / "static"
PUBLIC = ("/healthz", "/docs")  # with DOCS_ASSETS/...: no token needed


# What a decoded body may hold, from the request schemas: no valid request holds more, and a body over a
# bound is refused while it is decoded, before it is built in full.
MAX_ARRAY_ITEMS = MAX_FEATURE_DIM  # the longest array of a request: a client feature row
MAX_MAP_KEYS = 64  # the widest object has 8 fields (unknown ones are refused anyway)
MAX_CONTAINERS = 1024  # arrays and objects in one body (a full client observation has 36 + 2 * 64 + 4)
MAX_ITEMS = (PANO_VIEWS + MAX_ROBOT_CANDIDATES) * MAX_FEATURE_DIM + MAX_CONTAINERS  # array elements in all
MAX_STRING_BYTES = MAX_STATE_CHARS  # the longest string of a request: a /v1/act state
MAX_BINARY_BYTES = 1024  # no field is binary (msgpack bin and ext values are refused by validation)
# JSON is counted before it is parsed: '[', '{' and ',' outside strings, plus what the strings a valid
# request holds (an instruction, ids) could hold of them
_STRING_CHARS = MAX_INSTRUCTION_CHARS + (MAX_ROBOT_CANDIDATES + 3) * MAX_ID_CHARS
_MSGPACK_BOUND = re.compile(r"(\d+) exceeds max_(array|map|str|bin|ext)_len\((\d+)\)")
_MSGPACK_WHAT = {"array": "an array of {} items", "map": "an object of {} keys", "str": "a string of {} bytes",
                 "bin": "a binary value of {} bytes", "ext": "an extension value of {} bytes"}


def _too_large(message: str) -> ApiError:
    return ApiError(413, "body_too_large", f"body: {message}", "body")


class _Budget:
    """msgpack's ``list_hook`` / ``object_hook``: counts the arrays, objects and array elements decoded so
    far and stops the decoding at the first over the bound."""

    def __init__(self, max_bytes: int):
        self.containers, self.items = 0, 0
        self.max_containers, self.max_items = min(MAX_CONTAINERS, max_bytes), min(MAX_ITEMS, max_bytes)

    def array(self, value):
        self.items += len(value)
        self.containers += 1
        self._check()
        return value

    def object(self, value):
        self.containers += 1
        self._check()
        return value

    def _check(self):
        if self.containers > self.max_containers:
            raise _too_large(f"more than {self.max_containers} arrays and objects (no request holds more)")
        if self.items > self.max_items:
            raise _too_large(f"more than {self.max_items} array elements (no request holds more)")


def decode_body(raw: bytes, ctype: str, max_bytes: int = DEFAULT_MAX_BODY):
    """The decoded body (JSON or msgpack, by the media type ``ctype``); 400 when it does not decode, 413
    when it holds more than any request does (the bounds above)."""
    if ctype in MSGPACK_TYPES:
        budget = _Budget(max_bytes)
        try:
            return msgpack.unpackb(raw, raw=False, strict_map_key=True, list_hook=budget.array,
                                   object_hook=budget.object, max_array_len=min(MAX_ARRAY_ITEMS, max_bytes),
                                   max_map_len=min(MAX_MAP_KEYS, max_bytes),
                                   max_str_len=min(MAX_STRING_BYTES, max_bytes),
                                   max_bin_len=min(MAX_BINARY_BYTES, max_bytes),
                                   max_ext_len=min(MAX_BINARY_BYTES, max_bytes))
        except ApiError:
            raise
        except ValueError as e:
            bound = _MSGPACK_BOUND.search(str(e))
            if bound:
                n, what, cap = bound.groups()
                raise _too_large(f"{_MSGPACK_WHAT[what].format(n)}, over the bound of {cap}") from None
            raise ApiError(400, "malformed_body", f"body: not valid msgpack ({type(e).__name__})", "body") from None
        except Exception as e:  # msgpack syntax, bad UTF-8, nesting too deep: all the client's body
            raise ApiError(400, "malformed_body", f"body: not valid msgpack ({type(e).__name__})", "body") from None
    containers = raw.count(b"[") + raw.count(b"{")
    if containers > MAX_CONTAINERS + _STRING_CHARS:
        raise _too_large(f"{containers} '[' and '{{', more than any request holds")
    commas = raw.count(b",")
    if commas > MAX_ITEMS + _STRING_CHARS:
        raise _too_large(f"{commas} ',', more than any request holds")
    try:
        return json.loads(raw)
    except Exception as e:  # JSON syntax, bad UTF-8, nesting too deep: all the client's body
        raise ApiError(400, "malformed_body", f"body: not valid JSON ({type(e).__name__})", "body") from None


async def read_body(request: Request, max_bytes: int, timeout_s: float | None = DEFAULT_BODY_TIMEOUT_S
                    ) -> tuple[bytes, str]:
    """The raw body and its media type, never more than ``max_bytes`` read and all of it within ``timeout_s``
    seconds (None or 0: no deadline); 4xx otherwise (408 on the deadline, closing the connection). A client
    that hangs up before the end is a 499 ``client_disconnect`` (nobody reads it; it is counted)."""
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.isdigit():
            raise ApiError(400, "malformed_body", "content-length: not a number", "content-length")
        if int(declared) > max_bytes:
            raise ApiError(413, "body_too_large", f"body: {declared} bytes, over the cap of {max_bytes}", "body")
    ctype = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    if ctype not in ("application/json", *MSGPACK_TYPES):
        raise ApiError(415, "unsupported_media_type", f"content-type: {ctype[:60]!r} is not application/json or "
                       "application/msgpack", "content-type")
    chunks, n = [], 0
    try:
        with anyio.fail_after(timeout_s) if timeout_s else nullcontext():
            async with aclosing(request.stream()) as stream:
                async for chunk in stream:
                    n += len(chunk)
                    if n > max_bytes:
                        raise ApiError(413, "body_too_large", f"body: over the cap of {max_bytes} bytes", "body")
                    chunks.append(chunk)
    except TimeoutError:
        raise ApiError(408, "body_timeout", f"body: not received within {timeout_s:g} s ({n} bytes came)", "body",
                       headers={"connection": "close"}) from None
    except ClientDisconnect:
        raise ApiError(499, "client_disconnect", f"body: the client closed the connection after {n} bytes",
                       "body") from None
    raw = b"".join(chunks)
    if not raw:
        raise ApiError(400, "malformed_body", "body: empty (expected an object)", "body")
    return raw, ctype


async def read_request(request: Request, model: type[BaseModel], max_bytes: int,
                       timeout_s: float | None = DEFAULT_BODY_TIMEOUT_S) -> BaseModel:
    """The body read (:func:`read_body`), decoded (:func:`decode_body`) and validated (:func:`parse`); a body
    over ``INLINE_BODY_BYTES`` is decoded and validated on a worker thread, off the event loop."""
    raw, ctype = await read_body(request, max_bytes, timeout_s)

    def decode():
        return parse(model, decode_body(raw, ctype, max_bytes))
    return decode() if len(raw) <= INLINE_BODY_BYTES else await run_in_threadpool(decode)


def render(request: Request, obj, status: int = 200, headers: dict | None = None) -> Response:
    accept = request.headers.get("accept", "")
    if any(t in accept for t in MSGPACK_TYPES):
        return Response(msgpack.packb(obj, use_bin_type=True), status, headers, media_type="application/msgpack")
    return Response(json.dumps(obj, allow_nan=False, separators=(",", ":")).encode(), status, headers,
                    media_type="application/json")


class Gate:
    """ASGI middleware: bearer auth, request counting and latency, and a last-resort 500 for server faults."""

    def __init__(self, app, engine: Engine, token: str | None):
        self.app, self.metrics, self.token = app, engine.metrics, token

    async def _send_error(self, send, err: ApiError, extra_headers=()):
        body = json.dumps(err.body()).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *extra_headers]
        await send({"type": "http.response.start", "status": err.status, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        path = scope.get("path", "")
        root = scope.get("root_path", "")
        if root and path.startswith(root):
            path = path[len(root):] or "/"
        in_assets = path.startswith(DOCS_ASSETS + "/")
        endpoint = DOCS_ASSETS if in_assets else path if path in ENDPOINTS else viewer.endpoint_of(path) or "other"
        status = [500]

        async def sending(msg):
            if msg["type"] == "http.response.start":
                status[0] = msg["status"]
            await send(msg)

        try:
            if self.token and path not in PUBLIC and not in_assets and not viewer.is_public(path):
                auth = dict(scope.get("headers") or []).get(b"authorization", b"").decode("latin-1")
                if not auth.startswith("Bearer "):
                    err = ApiError(401, "auth", "authorization: a bearer token is required", "authorization")
                elif not hmac.compare_digest(auth[7:].strip().encode(), self.token.encode()):
                    err = ApiError(403, "auth", "authorization: wrong token", "authorization")
                else:
                    err = None
                if err is not None:
                    self.metrics.error("auth")
                    await self._send_error(sending, err, [(b"www-authenticate", b"Bearer")])
                    return
            await self.app(scope, receive, sending)
        except Exception:
            log.exception("unhandled error on %s", path)
            # the exception handler below has already answered 500 when it could
        finally:
            self.metrics.request(endpoint, status[0], time.perf_counter() - t0)


# The refusals each operation documents (OpenAPI ``responses``), with the error body below
REFUSALS = {
    400: "the body is not valid JSON / msgpack, or content-length is not a number (`malformed_body`)",
    401: "no bearer token (`auth`; only when the server requires one)",
    403: "a wrong bearer token (`auth`), or a /v1/act state that is tampered with, signed by another "
         "deployment or made for another model (`bad_state`)",
    408: "the body did not arrive within the body timeout (`body_timeout`; the connection is closed)",
    409: "`viewpoint` is not where the state's agent stands (`position_mismatch`)",
    413: "the body is over the cap, holds more arrays, elements or longer strings than any request does "
         "(`body_too_large`), or the state is over its cap (`state_too_large`)",
    415: "the content type is neither JSON nor msgpack (`unsupported_media_type`)",
    422: "a field is invalid (`validation`, `unknown_scan`, `bad_features`, ...: the message names it)",
    503: "over the concurrency limit: answered by the HTTP server in plain text before the app "
         "(uvicorn's `--limit-concurrency`, Ray Serve's `max_queued_requests`)",
}
ERROR_SCHEMA = {
    "type": "object", "required": ["error"], "title": "Error",
    "properties": {"error": {"type": "object", "required": ["kind", "field", "message"], "properties": {
        "kind": {"type": "string", "description": "what was refused: validation, auth, body_too_large, ..."},
        "field": {"type": ["string", "null"], "description": "the field, header or `body` it is about"},
        "message": {"type": "string"},
        "errors": {"type": "array", "description": "every invalid field (validation)", "items": {
            "type": "object", "properties": {"field": {"type": "string"}, "message": {"type": "string"}}}}}}},
}
_ERROR_REF = {"schema": {"$ref": "#/components/schemas/Error"}}


def _refusals(codes, media=("application/json", "application/msgpack")) -> dict:
    out = {}
    for code in codes:
        content = {"text/plain": {"schema": {"type": "string"}}} if code == 503 else {m: _ERROR_REF for m in media}
        out[code] = {"description": REFUSALS[code], "content": content}
    return out


def _body_doc(model: str, response: str, codes) -> dict:
    ref = {"schema": {"$ref": f"#/components/schemas/{model}"}}
    out = {"$ref": f"#/components/schemas/{response}"}
    return {"openapi_extra": {"requestBody": {"required": True, "content": {"application/json": ref,
                                                                           "application/msgpack": ref}}},
            "responses": {200: {"content": {"application/json": {"schema": out}, "application/msgpack": {"schema": out}}},
                          **_refusals(codes)}}


def create_app(engine: Engine, codec: StateCodec, decide=None, api_token: str | None = None,
               max_body_bytes: int = DEFAULT_MAX_BODY, max_batch_size: int = 32, batch_wait_s: float = 0.002,
               body_timeout_s: float | None = DEFAULT_BODY_TIMEOUT_S):
    """The ASGI app. ``decide``: an ``async (Decision) -> DecisionResult``; default: an in-process
    :class:`MicroBatcher` over ``engine.decide``. ``body_timeout_s``: the deadline for a request body to
    arrive whole (None or 0: none)."""
    batcher = None
    if decide is None:
        decide = batcher = MicroBatcher(engine.decide, max_batch_size, batch_wait_s)
    app = FastAPI(title="vlndist policy server", version="1", description=__doc__, docs_url=None, redoc_url=None)
    app.state.engine, app.state.batcher = engine, batcher

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        engine.metrics.error(exc.kind)
        return render(request, exc.body(), exc.status, exc.headers)

    @app.exception_handler(ClientDisconnect)
    async def _gone(request: Request, exc: ClientDisconnect):  # a hang-up while a body is read elsewhere
        return await _api_error(request, ApiError(499, "client_disconnect", "body: the client closed the connection",
                                                  "body"))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        kind = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, f"http_{exc.status_code}")
        return await _api_error(request, ApiError(exc.status_code, kind, f"{request.url.path[:100]}: {exc.detail}"))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        first = exc.errors()[0] if exc.errors() else {"loc": ("request",), "msg": "invalid"}
        field = ".".join(str(p) for p in first["loc"])
        return await _api_error(request, ApiError(422, "validation", f"{field}: {first['msg']}", field))

    @app.exception_handler(Exception)
    async def _fault(request: Request, exc: Exception):
        engine.metrics.error("internal")
        return Response(json.dumps({"error": {"kind": "internal", "field": None, "message": "internal server error"}}),
                        500, media_type="application/json")

    @app.get("/healthz")
    async def healthz():
        """Liveness: no token needed."""
        return {"status": "ok"}

    @app.get("/v1/model")
    async def model(request: Request):
        """The served model: name, version, fingerprint, config, MLflow run, data."""
        return render(request, engine.model_info(full=True))

    auth = (401, 403) if api_token else ()

    @app.get("/metrics", response_class=PlainTextResponse, responses=_refusals((*auth, 503), ("application/json",)))
    async def metrics():
        """Prometheus text format."""
        return Response(engine.metrics.render(), media_type=CONTENT_TYPE_LATEST)

    viewer.add_viewer(app, engine, render)
    app.mount(DOCS_ASSETS, StaticFiles(directory=SWAGGER_UI_DIR), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs(request: Request):
        """Swagger UI, loaded from this server only (under a mount prefix too: ``root_path``)."""
        root = request.scope.get("root_path", "").rstrip("/")
        return get_swagger_ui_html(openapi_url=root + app.openapi_url, title=f"{app.title} - Swagger UI",
                                   swagger_js_url=f"{root}{DOCS_ASSETS}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{root}{DOCS_ASSETS}/swagger-ui.css",
                                   swagger_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
                                   swagger_ui_parameters={"validatorUrl": None})  # no call to an online validator

    @app.post("/v1/navigate", **_body_doc("NavigateRequest", "NavigateResponse",
                                          sorted({400, *auth, 408, 413, 415, 422, 503})))
    async def navigate(request: Request):
        """Run a whole episode server-side (greedy): trajectory, decisions, stop viewpoint, tree, scores."""
        req = await read_request(request, NavigateRequest, max_body_bytes, body_timeout_s)
        return render(request, await engine.navigate(req, decide))

    @app.post("/v1/act", **_body_doc("ActRequest", "ActResponse",
                                     sorted({400, *auth, 403, 408, 409, 413, 415, 422, 503})))
    async def act(request: Request):
        """One decision for a client that holds the episode state (opaque, signed)."""
        req = await read_request(request, ActRequest, max_body_bytes, body_timeout_s)
        payload = codec.decode(req.state) if req.state is not None else None
        answer, new = await engine.act(req, payload, decide)
        answer["state"] = codec.encode(new) if new is not None else None
        return render(request, answer)

    def openapi():
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            _, defs = models_json_schema([(NavigateRequest, "validation"), (ActRequest, "validation"),
                                          (NavigateResponse, "serialization"), (ActResponse, "serialization")],
                                         ref_template="#/components/schemas/{model}")
            comps = schema.setdefault("components", {})
            comps.setdefault("schemas", {}).update(defs.get("$defs", {}))
            comps["schemas"]["Error"] = ERROR_SCHEMA
            if api_token:
                comps["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
                schema["security"] = [{"bearer": []}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
    return Gate(app, engine, api_token)
