"""The connection side of ``vlndist serve`` (uvicorn): what a client may hold open, and for how long.

uvicorn itself bounds idle connections after a response (``timeout_keep_alive``) and the requests and
connections in progress (``limit_concurrency``: over it, uvicorn answers ``503 Service Unavailable`` in plain
text before the app sees the request). It has no deadline for the request head: a connection that sends
nothing, or sends half a header block, stays open for ever, and its httptools parser keeps every header byte
it is sent (no size cap). :func:`protocol_class` adds both to uvicorn's own HTTP protocol (httptools when
installed, h11 otherwise, as uvicorn's ``auto`` picks):

- a **head deadline**: from the moment a connection opens, and again from the end of each response, the
  next request's whole head (request line and headers) must arrive within ``header_timeout_s``; otherwise
  ``408`` (when part of a head came) or a silent close (when nothing came), and the connection is closed;
- a **head size cap**: a request line plus headers over ``max_header_bytes`` is answered ``431`` and the
  connection closed (for h11, uvicorn's ``h11_max_incomplete_event_size``, which answers 400).

The body is bounded by the app (:func:`vlndist.serve.app.read_body`: its size cap and its read deadline).
The refusals here are written before any request exists, so they are counted in ``vlndist_errors_total``
(``header_timeout``, ``header_too_large``) but not in ``vlndist_requests_total``."""

from __future__ import annotations

import json
from collections.abc import Callable

DEFAULT_KEEP_ALIVE_S = 5
DEFAULT_LIMIT_CONCURRENCY = 256
DEFAULT_HEADER_TIMEOUT_S = 10.0
DEFAULT_MAX_HEADER_BYTES = 64 * 1024

_REASONS = {408: b"Request Timeout", 431: b"Request Header Fields Too Large"}


def _refusal(status: int, kind: str, message: str) -> bytes:
    body = json.dumps({"error": {"kind": kind, "field": "headers", "message": message}}).encode()
    return (b"HTTP/1.1 %d %s\r\ncontent-type: application/json\r\ncontent-length: %d\r\nconnection: close\r\n\r\n"
            % (status, _REASONS[status], len(body))) + body


class _HeadDeadline:
    """Mixed into uvicorn's HTTP protocol class (one instance per connection): the head deadline."""

    header_timeout_s: float | None = DEFAULT_HEADER_TIMEOUT_S
    max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES
    on_refusal: Callable[[str], None] | None = None

    _head_timer = None
    _head_cycle = None  # the request cycle current when the deadline was armed
    _head_started = False  # a byte has arrived since the deadline was armed

    def _arm_head_deadline(self) -> None:
        self._disarm_head_deadline()
        self._head_cycle, self._head_started = self.cycle, False
        if self.header_timeout_s:
            self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_deadline_passed)

    def _disarm_head_deadline(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_deadline_passed(self) -> None:
        self._head_timer = None
        if self.transport.is_closing():
            return
        if self.cycle is not None and not self.cycle.response_complete:
            return  # a request whose head did arrive is being answered (a pipelined one)
        if not self._head_started:
            self.transport.close()  # idle: nothing to answer
            return
        self._refuse(408, "header_timeout", f"headers: the request head did not arrive within "
                                            f"{self.header_timeout_s:g} s")

    def _refuse(self, status: int, kind: str, message: str) -> None:
        if self.on_refusal is not None:
            self.on_refusal(kind)
        self.transport.write(_refusal(status, kind, message))
        self.transport.close()

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._arm_head_deadline()

    def connection_lost(self, exc) -> None:
        self._disarm_head_deadline()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._head_timer is not None:
            self._head_started = True
        super().data_received(data)
        if self.cycle is not self._head_cycle:  # a request head was parsed: the request is the app's now
            self._head_cycle = self.cycle
            self._disarm_head_deadline()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_head_deadline()


class _HeadSize:
    """Mixed into uvicorn's httptools protocol: the head size cap (its parser has none). Bytes count from
    the end of a request's body (or the connection's start) to the end of the next head."""

    _in_body = False
    _head_bytes = 0

    def data_received(self, data: bytes) -> None:
        if not self._in_body:
            self._head_bytes += len(data)  # a chunk may run on into the body: the head's end resets the count
        super().data_received(data)
        if not self._in_body and self._head_bytes > self.max_header_bytes and not self.transport.is_closing():
            self._refuse(431, "header_too_large", f"headers: the request head is over {self.max_header_bytes} "
                                                  "bytes")

    def on_headers_complete(self) -> None:
        self._in_body, self._head_bytes = True, 0
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        self._in_body, self._head_bytes = False, 0
        super().on_message_complete()


def _base_protocol():
    try:
        import httptools  # noqa: F401
    except ImportError:
        from uvicorn.protocols.http.h11_impl import H11Protocol

        return H11Protocol
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    return HttpToolsProtocol


def protocol_class(header_timeout_s: float | None = DEFAULT_HEADER_TIMEOUT_S,
                   max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
                   on_refusal: Callable[[str], None] | None = None) -> type:
    """uvicorn's HTTP protocol (httptools, else h11) with the head deadline and size cap; ``on_refusal(kind)``
    is called for each connection refused (``header_timeout``, ``header_too_large``). ``header_timeout_s``
    None or 0: no deadline."""
    base = _base_protocol()
    mixins = (_HeadSize, _HeadDeadline) if base.__name__ == "HttpToolsProtocol" else (_HeadDeadline,)
    attrs = {"header_timeout_s": header_timeout_s, "max_header_bytes": int(max_header_bytes),
             "on_refusal": staticmethod(on_refusal) if on_refusal is not None else None}
    return type(f"Limited{base.__name__}", (*mixins, base), attrs)


def uvicorn_options(timeout_keep_alive: int = DEFAULT_KEEP_ALIVE_S,
                    limit_concurrency: int | None = DEFAULT_LIMIT_CONCURRENCY,
                    header_timeout_s: float | None = DEFAULT_HEADER_TIMEOUT_S,
                    max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
                    on_refusal: Callable[[str], None] | None = None) -> dict:
    """The ``uvicorn.Config`` keyword arguments of these limits (``limit_concurrency`` 0 or None: none)."""
    return {"http": protocol_class(header_timeout_s, max_header_bytes, on_refusal),
            "timeout_keep_alive": int(timeout_keep_alive), "limit_concurrency": limit_concurrency or None,
            "h11_max_incomplete_event_size": int(max_header_bytes)}
