"""The same app under Ray Serve: a deployment whose replicas each load the engine and answer
through ``serve.ingress`` (the app is built per replica by ``__serve_build_asgi_app__``), with decisions
batched by ``@serve.batch``.

``build_app(args)`` is the application builder named in ``deploy/serve.yaml``
(``import_path: vlndist.serve.ray_app:build_app``). Args: ``checkpoint`` or ``model_uri``, ``data``,
``num_replicas`` (default 1), ``num_cpus`` per replica (default 1), ``max_batch_size`` (default 32; 1 turns
batching off), ``batch_wait_timeout_s`` (default 0.002), ``max_body_bytes``, ``torch_threads``, and the limits:
``body_timeout_s`` (default 10: a body must arrive whole within it, else 408), ``max_ongoing_requests`` (default
128: requests a replica runs at once) and ``max_queued_requests`` (default 256: requests waiting for a replica;
over it Ray Serve answers 503). The proxy's own limits are in the config's ``http_options``
(``request_timeout_s``: 408 past it; ``keep_alive_timeout_s``).

The ``/v1/act`` state secret: ``VLNDIST_STATE_SECRET`` when set where the builder runs, otherwise one
random secret made here, at deploy time, and handed to every replica, so any replica verifies a state any
other signed (no session affinity). ``VLNDIST_API_TOKEN`` is read here too and handed to the replicas."""

from __future__ import annotations

import asyncio
import os

from ray import serve

from .state import SECRET_ENV, state_secret

DEFAULT_MAX_ONGOING = 128
DEFAULT_MAX_QUEUED = 256


@serve.deployment(name="vlndist-policy", max_ongoing_requests=DEFAULT_MAX_ONGOING,
                  max_queued_requests=DEFAULT_MAX_QUEUED)
@serve.ingress()
class PolicyDeployment:
    def __init__(self, checkpoint=None, model_uri=None, data=None, state_secret: bytes = b"", api_token=None,
                 max_batch_size: int = 32, batch_wait_timeout_s: float = 0.002, max_body_bytes: int = 4 << 20,
                 torch_threads: int | None = None, body_timeout_s: float | None = 10.0):
        import torch

        from .loading import load_engine
        from .state import StateCodec

        if torch_threads:
            torch.set_num_threads(int(torch_threads))
        self.engine = load_engine(checkpoint, model_uri, data)
        self.codec = StateCodec(state_secret, self.engine.fingerprint)
        self.api_token, self.max_body_bytes = api_token, int(max_body_bytes)
        self.body_timeout_s = float(body_timeout_s) if body_timeout_s else None
        self._decide.set_max_batch_size(int(max_batch_size))
        self._decide.set_batch_wait_timeout_s(float(batch_wait_timeout_s))

    @serve.batch(max_batch_size=32, batch_wait_timeout_s=0.002)
    async def _decide(self, items):
        # the forward runs on a worker thread so the replica's event loop keeps queueing the next batch
        return await asyncio.to_thread(self.engine.decide, items)

    def __serve_build_asgi_app__(self):
        from .app import create_app

        return create_app(self.engine, self.codec, decide=self._decide, api_token=self.api_token,
                          max_body_bytes=self.max_body_bytes, body_timeout_s=self.body_timeout_s)


def build_app(args: dict):
    """Serve application builder (``serve run`` / ``serve deploy`` with ``deploy/serve.yaml``)."""
    args = dict(args or {})
    known = {"checkpoint", "model_uri", "data", "num_replicas", "num_cpus", "max_batch_size",
             "batch_wait_timeout_s", "max_body_bytes", "torch_threads", "body_timeout_s", "max_ongoing_requests",
             "max_queued_requests"}
    unknown = sorted(set(args) - known)
    if unknown:
        raise ValueError(f"vlndist serve app: unknown arg(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    if not args.get("checkpoint") and not args.get("model_uri"):
        raise ValueError("vlndist serve app: give args.checkpoint (a run directory) or args.model_uri")
    secret = state_secret() if os.environ.get(SECRET_ENV) else state_secret(
        "one random secret was made at deploy time and given to every replica (states do not survive a redeploy)")
    dep = PolicyDeployment.options(num_replicas=int(args.get("num_replicas", 1)),
                                   ray_actor_options={"num_cpus": float(args.get("num_cpus", 1))},
                                   max_ongoing_requests=int(args.get("max_ongoing_requests", DEFAULT_MAX_ONGOING)),
                                   max_queued_requests=int(args.get("max_queued_requests", DEFAULT_MAX_QUEUED)))
    return dep.bind(checkpoint=args.get("checkpoint"), model_uri=args.get("model_uri"), data=args.get("data"),
                    state_secret=secret, api_token=os.environ.get("VLNDIST_API_TOKEN") or None,
                    max_batch_size=int(args.get("max_batch_size", 32)),
                    batch_wait_timeout_s=float(args.get("batch_wait_timeout_s", 0.002)),
                    max_body_bytes=int(args.get("max_body_bytes", 4 << 20)), torch_threads=args.get("torch_threads"),
                    body_timeout_s=float(args.get("body_timeout_s", 10.0)))
