"""Policy inference over HTTP (issue 7): one FastAPI app (:mod:`vlndist.serve.app`) run by uvicorn in one
process (:mod:`vlndist.serve.cli`) or by Ray Serve (:mod:`vlndist.serve.ray_app`).

- :mod:`.engine`: the loaded policy, graph and features; builds one decision's inputs and runs a batch of
  decisions in one policy forward;
- :mod:`.batching`: the in-process dynamic batcher (Ray Serve uses ``@serve.batch`` instead);
- :mod:`.state`: the client-held ``/v1/act`` state, msgpack signed with HMAC-SHA256;
- :mod:`.schemas`: request bodies (pydantic) and the field-naming validation errors;
- :mod:`.metrics`: Prometheus text exposition (requests, latency, batch sizes, errors by kind);
- :mod:`.loading`: a run directory or an MLflow model URI -> an engine, without unpickling anything.
"""
