"""``vlndist serve``: the HTTP app in one process under uvicorn. Wired into :mod:`vlndist.cli`
with ``add_serve_parser(subparsers)``; ``run_serve(args)`` is the command."""

from __future__ import annotations

import argparse
import os

from . import transport
from .state import DEFAULT_TTL_S

DEFAULT_HOST = "127.0.0.1"
# the connection limits of run_serve (docs/SERVING.md, "Limits and timeouts")
DEFAULTS = {"body_timeout": 10.0, "header_timeout": transport.DEFAULT_HEADER_TIMEOUT_S,
            "max_header_bytes": transport.DEFAULT_MAX_HEADER_BYTES, "timeout_keep_alive": transport.DEFAULT_KEEP_ALIVE_S,
            "limit_concurrency": transport.DEFAULT_LIMIT_CONCURRENCY}


def add_serve_parser(subparsers):
    p = subparsers.add_parser("serve", help="serve a trained policy over HTTP (uvicorn, one process)",
                              description=run_serve.__doc__)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="RUN", help="a run directory written by vlndist train (RUN/policy/)")
    src.add_argument("--model-uri", metavar="URI", help="an MLflow model, e.g. models:/NAME@ALIAS (its artifacts "
                     "must hold policy/ as Policy.save writes it)")
    p.add_argument("--data", help="data directory (default: the one in the run's config.yaml)")
    p.add_argument("--host", default=DEFAULT_HOST, help="bind address (default: %(default)s, loopback only)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--max-batch-size", type=int, default=32, help="decisions per policy forward (1: no batching)")
    p.add_argument("--batch-wait-ms", type=float, default=2.0, help="how long a batch waits to fill (default 2)")
    p.add_argument("--max-body-bytes", type=int, default=4 * 1024 * 1024, help="body size cap (default 4 MiB)")
    lim = p.add_argument_group("limits and timeouts (docs/SERVING.md)")
    lim.add_argument("--body-timeout", type=float, default=DEFAULTS["body_timeout"], metavar="S",
                     help="a request body must arrive whole within S seconds, else 408 (default %(default)g; 0: none)")
    lim.add_argument("--header-timeout", type=float, default=DEFAULTS["header_timeout"], metavar="S",
                     help="a request head must arrive within S seconds of the connection's start or the previous "
                          "response, else 408 and close (default %(default)g; 0: none)")
    lim.add_argument("--max-header-bytes", type=int, default=DEFAULTS["max_header_bytes"], metavar="N",
                     help="request line plus headers, at most N bytes, else 431 and close (default %(default)d)")
    lim.add_argument("--timeout-keep-alive", type=int, default=DEFAULTS["timeout_keep_alive"], metavar="S",
                     help="close a connection idle S seconds after a response (uvicorn; default %(default)d)")
    lim.add_argument("--limit-concurrency", type=int, default=DEFAULTS["limit_concurrency"], metavar="N",
                     help="connections and requests in progress, at most N; over it uvicorn answers 503 "
                          "(default %(default)d; 0: no limit)")
    p.add_argument("--state-ttl", type=_seconds, default=DEFAULT_TTL_S, metavar="SECONDS",
                   help="refuse /v1/act states issued longer ago (default: %(default)s, a day; 0: never)")
    p.add_argument("--torch-threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=run_serve)
    return p


def _seconds(text: str) -> float:
    """An argparse type: a number of seconds >= 0."""
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0, got {text!r}")
    return value


def build_local_app(args):
    """The app ``run_serve`` runs (also used by the tests): engine, state codec, batcher, auth."""
    import torch

    from .app import create_app
    from .loading import load_engine
    from .state import StateCodec, state_secret

    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    engine = load_engine(args.checkpoint, args.model_uri, args.data)
    secret = state_secret("using a random secret: /v1/act states will not survive a restart and no other "
                          "server will accept them")
    codec = StateCodec(secret, engine.fingerprint, ttl_s=getattr(args, "state_ttl", DEFAULT_TTL_S) or None)
    return create_app(engine, codec, api_token=os.environ.get("VLNDIST_API_TOKEN") or None,
                      max_body_bytes=args.max_body_bytes, max_batch_size=args.max_batch_size,
                      batch_wait_s=args.batch_wait_ms / 1000.0,
                      body_timeout_s=getattr(args, "body_timeout", DEFAULTS["body_timeout"]))


def server_options(args, app=None) -> dict:
    """The ``uvicorn.Config`` keyword arguments of the connection limits in ``args`` (the defaults for those
    it lacks); ``app``: the app :func:`build_local_app` made, whose error counter counts the connections
    refused before a request exists."""
    opt = {k: getattr(args, k, v) for k, v in DEFAULTS.items()}
    metrics = getattr(app, "metrics", None)
    return transport.uvicorn_options(timeout_keep_alive=opt["timeout_keep_alive"],
                                     limit_concurrency=opt["limit_concurrency"],
                                     header_timeout_s=opt["header_timeout"], max_header_bytes=opt["max_header_bytes"],
                                     on_refusal=metrics.error if metrics is not None else None)


def run_serve(args) -> int:
    """Serve a policy: POST /v1/navigate, POST /v1/act, GET /healthz, /v1/model, /metrics, /docs. Set
    VLNDIST_API_TOKEN to require a bearer token, VLNDIST_STATE_SECRET to share /v1/act states across servers."""
    import uvicorn

    app = build_local_app(args)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"vlndist serve: warning: binding {args.host}: reachable beyond this machine"
              + ("" if os.environ.get("VLNDIST_API_TOKEN") else " and VLNDIST_API_TOKEN is unset"), flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, **server_options(args, app))
    return 0
