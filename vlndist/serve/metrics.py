"""Prometheus text exposition (format 0.0.4), written here without a client library (``/metrics``):

- ``vlndist_requests_total{endpoint, status}``: answered requests;
- ``vlndist_request_seconds{endpoint}``: latency histogram;
- ``vlndist_batch_size``: histogram of the decisions per policy forward (what dynamic batching achieves);
- ``vlndist_errors_total{kind}``: refusals and faults by kind (``validation``, ``bad_state``, ``auth``, ...).

One registry per process (per Ray Serve replica). Endpoint labels are route templates, never raw paths,
so a fuzzer cannot grow the label set."""

from __future__ import annotations

import threading
from collections import defaultdict

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)


def _labels(**kv) -> str:
    def esc(v):
        return str(v).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')
    return "{" + ",".join(f'{k}="{esc(v)}"' for k, v in kv.items()) + "}" if kv else ""


class Histogram:
    def __init__(self, buckets):
        self.buckets = tuple(buckets)
        self.counts = [0] * len(self.buckets)
        self.total = 0
        self.sum = 0.0

    def observe(self, value: float) -> None:
        for i, b in enumerate(self.buckets):
            if value <= b:
                self.counts[i] += 1
        self.total += 1
        self.sum += value

    def lines(self, name: str, **labels) -> list[str]:
        out = [f"{name}_bucket{_labels(**labels, le=repr(float(b)) if isinstance(b, float) else b)} {c}"
               for b, c in zip(self.buckets, self.counts)]
        out.append(f"{name}_bucket{_labels(**labels, le='+Inf')} {self.total}")
        out.append(f"{name}_sum{_labels(**labels)} {self.sum!r}")
        out.append(f"{name}_count{_labels(**labels)} {self.total}")
        return out


class Metrics:
    def __init__(self):
        self._lock = threading.Lock()
        self.requests: dict[tuple[str, int], int] = defaultdict(int)
        self.latency: dict[str, Histogram] = {}
        self.batch = Histogram(BATCH_BUCKETS)
        self.errors: dict[str, int] = defaultdict(int)

    def request(self, endpoint: str, status: int, seconds: float) -> None:
        with self._lock:
            self.requests[(endpoint, status)] += 1
            self.latency.setdefault(endpoint, Histogram(LATENCY_BUCKETS)).observe(seconds)

    def error(self, kind: str) -> None:
        with self._lock:
            self.errors[kind] += 1

    def batch_size(self, n: int) -> None:
        with self._lock:
            self.batch.observe(n)

    def render(self) -> str:
        with self._lock:
            out = ["# HELP vlndist_requests_total Requests answered, by endpoint and HTTP status.",
                   "# TYPE vlndist_requests_total counter"]
            out += [f"vlndist_requests_total{_labels(endpoint=e, status=s)} {n}" for (e, s), n in sorted(self.requests.items())]
            out += ["# HELP vlndist_request_seconds Request latency in seconds, by endpoint.",
                    "# TYPE vlndist_request_seconds histogram"]
            for e, h in sorted(self.latency.items()):
                out += h.lines("vlndist_request_seconds", endpoint=e)
            out += ["# HELP vlndist_batch_size Decisions per policy forward.", "# TYPE vlndist_batch_size histogram"]
            out += self.batch.lines("vlndist_batch_size")
            out += ["# HELP vlndist_errors_total Refused or failed requests, by kind.", "# TYPE vlndist_errors_total counter"]
            out += [f"vlndist_errors_total{_labels(kind=k)} {n}" for k, n in sorted(self.errors.items())]
            return "\n".join(out) + "\n"
