"""``vlndist serve``: the HTTP app in one process under uvicorn. Wired into :mod:`vlndist.cli`
with ``add_serve_parser(subparsers)``; ``run_serve(args)`` is the command."""

from __future__ import annotations

import os

DEFAULT_HOST = "127.0.0.1"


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
    p.add_argument("--max-body-bytes", type=int, default=4 * 1024 * 1024)
    p.add_argument("--torch-threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=run_serve)
    return p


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
    codec = StateCodec(secret, engine.fingerprint)
    return create_app(engine, codec, api_token=os.environ.get("VLNDIST_API_TOKEN") or None,
                      max_body_bytes=args.max_body_bytes, max_batch_size=args.max_batch_size,
                      batch_wait_s=args.batch_wait_ms / 1000.0)


def run_serve(args) -> int:
    """Serve a policy: POST /v1/navigate, POST /v1/act, GET /healthz, /v1/model, /metrics, /docs. Set
    VLNDIST_API_TOKEN to require a bearer token, VLNDIST_STATE_SECRET to share /v1/act states across servers."""
    import uvicorn

    app = build_local_app(args)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"vlndist serve: warning: binding {args.host}: reachable beyond this machine"
              + ("" if os.environ.get("VLNDIST_API_TOKEN") else " and VLNDIST_API_TOKEN is unset"), flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level)
    return 0
