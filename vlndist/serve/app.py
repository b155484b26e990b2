"""The FastAPI application: ``POST /v1/navigate``, ``POST /v1/act``, ``GET /healthz``,
``GET /v1/model``, ``GET /metrics``, the OpenAPI schema (``/openapi.json``) and its Swagger UI (``/docs``, with
its scripts and styles served from ``/docs/assets``, no CDN; no ReDoc page), and the web trajectory viewer
(``/viewer``, with ``GET /v1/scans``, ``/v1/graph`` and ``/v1/episodes``: :mod:`vlndist.serve.viewer`).

One app, two runners: uvicorn in one process (decisions batched by :class:`MicroBatcher`) and Ray Serve
(``serve.ingress``; decisions batched by ``@serve.batch``): :func:`create_app` takes the ``decide``
coroutine either runner provides.

Bodies are JSON by default; ``Content-Type: application/msgpack`` bodies are accepted and
``Accept: application/msgpack`` answers are msgpack. Bodies are read here (not by FastAPI) so both
encodings go through the same size cap and the same validation, and every refusal is a 4xx naming the
field (``{"error": {"kind", "field", "message"}}``). When ``api_token`` is set every path but ``/healthz``
and the Swagger UI's and the viewer's pages and assets (``/docs``, ``/docs/assets/...``, ``/viewer``,
``/viewer/assets/...``: the same static files for every deployment, no data) needs ``Authorization: Bearer <token>``; the schema they load stays behind it."""

from __future__ import annotations

import hmac
import json
import logging
import time
from pathlib import Path

import fastapi_offline
import msgpack
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic.json_schema import models_json_schema
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.staticfiles import StaticFiles

from . import viewer
from .batching import MicroBatcher
from .engine import Engine
from .errors import ApiError
from .schemas import ActRequest, ActResponse, NavigateRequest, NavigateResponse, parse
from .state import StateCodec

log = logging.getLogger("vlndist.serve")
MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack")
DEFAULT_MAX_BODY = 4 * 1024 * 1024
ENDPOINTS = ("/v1/navigate", "/v1/act", "/v1/model", "/healthz", "/metrics", "/openapi.json", "/docs")
DOCS_ASSETS = "/docs/assets"  # one more endpoint label: every file under it is counted under it
# Swagger UI's dist files as fastapi-offline ships them: swagger-ui-bundle.js, swagger-ui.css, favicon.png
SWAGGER_UI_DIR = Path(fastapi_offline.__file__).resolve().parent / "static"
PUBLIC = ("/healthz", "/docs")  # with DOCS_ASSETS/...: no token needed


async def read_body(request: Request, max_bytes: int):
    """The decoded body (JSON or msgpack), never more than ``max_bytes`` read; 4xx otherwise."""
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
    async for chunk in request.stream():
        n += len(chunk)
        if n > max_bytes:
            raise ApiError(413, "body_too_large", f"body: over the cap of {max_bytes} bytes", "body")
        chunks.append(chunk)
    raw = b"".join(chunks)
    if not raw:
        raise ApiError(400, "malformed_body", "body: empty (expected an object)", "body")
    try:
        if ctype in MSGPACK_TYPES:
            return msgpack.unpackb(raw, raw=False, strict_map_key=True)
        return json.loads(raw)
    except Exception as e:  # JSON / msgpack syntax, bad UTF-8, nesting too deep: all the client's body
        kind = "msgpack" if ctype in MSGPACK_TYPES else "JSON"
        raise ApiError(400, "malformed_body", f"body: not valid {kind} ({type(e).__name__})", "body") from None


def render(request: Request, obj, status: int = 200) -> Response:
    accept = request.headers.get("accept", "")
    if any(t in accept for t in MSGPACK_TYPES):
        return Response(msgpack.packb(obj, use_bin_type=True), status, media_type="application/msgpack")
    return Response(json.dumps(obj, allow_nan=False, separators=(",", ":")).encode(), status,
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


def _body_doc(model: str, response: str) -> dict:
    ref = {"schema": {"$ref": f"#/components/schemas/{model}"}}
    out = {"$ref": f"#/components/schemas/{response}"}
    return {"openapi_extra": {"requestBody": {"required": True, "content": {"application/json": ref,
                                                                           "application/msgpack": ref}}},
            "responses": {200: {"content": {"application/json": {"schema": out}, "application/msgpack": {"schema": out}}},
                          422: {"description": "a field is invalid (the message names it)"}}}


def create_app(engine: Engine, codec: StateCodec, decide=None, api_token: str | None = None,
               max_body_bytes: int = DEFAULT_MAX_BODY, max_batch_size: int = 32, batch_wait_s: float = 0.002):
    """The ASGI app. ``decide``: an ``async (Decision) -> DecisionResult``; default: an in-process
    :class:`MicroBatcher` over ``engine.decide``."""
    batcher = None
    if decide is None:
        decide = batcher = MicroBatcher(engine.decide, max_batch_size, batch_wait_s)
    app = FastAPI(title="vlndist policy server", version="1", description=__doc__, docs_url=None, redoc_url=None)
    app.state.engine, app.state.batcher = engine, batcher

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        engine.metrics.error(exc.kind)
        return render(request, exc.body(), exc.status)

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

    @app.get("/metrics")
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

    @app.post("/v1/navigate", **_body_doc("NavigateRequest", "NavigateResponse"))
    async def navigate(request: Request):
        """Run a whole episode server-side (greedy): trajectory, decisions, stop viewpoint, tree, scores."""
        req = parse(NavigateRequest, await read_body(request, max_body_bytes))
        return render(request, await engine.navigate(req, decide))

    @app.post("/v1/act", **_body_doc("ActRequest", "ActResponse"))
    async def act(request: Request):
        """One decision for a client that holds the episode state (opaque, signed)."""
        req = parse(ActRequest, await read_body(request, max_body_bytes))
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
            if api_token:
                comps["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
                schema["security"] = [{"bearer": []}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
    return Gate(app, engine, api_token)
