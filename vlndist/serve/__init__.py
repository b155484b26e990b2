"""Policy inference over HTTP: one FastAPI app (:mod:`vlndist.serve.app`) run by uvicorn in one
process (:mod:`vlndist.serve.cli`) or by Ray Serve (:mod:`vlndist.serve.ray_app`).

- :mod:`.engine`: the loaded policy, graph and features, composing :mod:`.batch_forward` (a batch of
  decisions in one policy forward), :mod:`.graph_episodes` (``/v1/navigate`` and ``/v1/act`` on a known
  graph), :mod:`.robot` (``/v1/act`` on client features) and :mod:`.validation` (checks of client input);
- :mod:`.batching`: the in-process dynamic batcher (Ray Serve uses ``@serve.batch`` instead);
- :mod:`.state`: the client-held ``/v1/act`` state, msgpack signed with HMAC-SHA256;
- :mod:`.schemas`: request bodies (pydantic) and the field-naming validation errors;
- :mod:`.transport`: the connection limits ``vlndist serve`` gives uvicorn (head deadline and size cap,
  keep-alive, concurrency);
- :mod:`.metrics`: Prometheus metrics with ``prometheus_client`` (requests, latency, batch sizes, errors by kind);
- :mod:`.loading`: a run directory or an MLflow model URI -> a policy source and an engine, without
  unpickling anything.
"""
