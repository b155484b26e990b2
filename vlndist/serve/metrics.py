"""Prometheus metrics of the policy server (``/metrics``), kept and written by ``prometheus_client``:

- ``vlndist_requests_total{endpoint, status}``: answered requests;
- ``vlndist_request_seconds{endpoint}``: latency histogram;
- ``vlndist_batch_size``: histogram of the decisions per policy forward (what dynamic batching achieves);
- ``vlndist_errors_total{kind}``: refusals and faults by kind (``validation``, ``bad_state``, ``auth``, ...).

One :class:`~prometheus_client.CollectorRegistry` per :class:`Metrics` (so per engine, and per Ray Serve
replica), never the library's global one: several engines in one process keep separate counts. Endpoint
labels are route templates, never raw paths, so a fuzzer cannot grow the label set.

The exposition is ``prometheus_client``'s own (``generate_latest``) less the library's ``_created`` samples
(the Unix time each counter and histogram series started, which the text format can only carry as one more
gauge series per series): they are dropped from this registry's families as they are written, not turned
off process-wide with ``prometheus_client.disable_created_metrics()``."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)


class _WithoutCreated:
    """A registry's families as it collects them, less their ``*_created`` samples."""

    def __init__(self, registry: CollectorRegistry):
        self.registry = registry

    def collect(self):
        for family in self.registry.collect():  # fresh Metric objects on every collect
            family.samples = [s for s in family.samples if not s.name.endswith("_created")]
            yield family


class Metrics:
    """The server's counters and histograms in a registry of their own (thread-safe, as the library is)."""

    def __init__(self):
        self.registry = CollectorRegistry()
        # a Counter named NAME is exposed as NAME_total
        self.requests = Counter("vlndist_requests", "Requests answered, by endpoint and HTTP status.",
                                ("endpoint", "status"), registry=self.registry)
        self.latency = Histogram("vlndist_request_seconds", "Request latency in seconds, by endpoint.",
                                 ("endpoint",), buckets=LATENCY_BUCKETS, registry=self.registry)
        self.batch = Histogram("vlndist_batch_size", "Decisions per policy forward.", buckets=BATCH_BUCKETS,
                               registry=self.registry)
        self.errors = Counter("vlndist_errors", "Refused or failed requests, by kind.", ("kind",),
                              registry=self.registry)

    def request(self, endpoint: str, status: int, seconds: float) -> None:
        self.requests.labels(endpoint=endpoint, status=str(status)).inc()
        self.latency.labels(endpoint=endpoint).observe(seconds)

    def error(self, kind: str) -> None:
        self.errors.labels(kind=kind).inc()

    def batch_size(self, n: int) -> None:
        self.batch.observe(n)

    def render(self) -> str:
        """The text exposition (``prometheus_client.CONTENT_TYPE_LATEST``)."""
        return generate_latest(_WithoutCreated(self.registry)).decode("utf-8")
