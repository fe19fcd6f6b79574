"""The HTTP + msgpack-numpy transport of the policy server, on a bounded worker pool.

* ``GET /healthz`` -> ``{"ok": true}``; ``GET /metadata`` -> :meth:`ServedPolicy.metadata`;
* ``POST /infer`` with a request map (:mod:`agra_jax.serving.served_policy`) -> its answer plus ``server_latency_ms``.

Errors are ``{"error": message}`` with 400 (malformed), 401 (API key), 404, 408 (body not in within
``read_timeout``), 413 (over ``max_bytes``, ``max_elements`` or ``max_batch``), 500
(e.g. non-finite actions) or 503 (``max_connections`` open for 0.25 s). ``workers`` threads serve the connections; a
connection silent for ``read_timeout`` seconds is closed.
"""

from __future__ import annotations

import hmac
import logging
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, HTTPServer

from agra_jax.serving.client import CONTENT_TYPE, packb
from agra_jax.serving.limits import RequestError, ServerError, decode
from agra_jax.serving.served_policy import ServedPolicy

log = logging.getLogger("agra_jax.serve")
CHUNK = 1 << 16
UNAUTHORIZED = "missing or wrong 'Authorization: Api-Key <key>' header"
LINGER_S = 2.0  # after refusing a body unread: drain (and discard) it this long so the client reads the answer
# a full server waits this long for a slot before answering 503: a client that reads its answer and reconnects at
# once (one request per connection, as urllib does) must not race the closing of its previous connection
SLOT_GRACE_S = 0.25


def _busy_response(message: str) -> bytes:
    body = packb({"error": message})
    head = f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: {CONTENT_TYPE}\r\nContent-Length: {len(body)}\r\n"
    return (head + "Connection: close\r\n\r\n").encode() + body


class HTTPPolicyServer(HTTPServer):
    """``served`` over HTTP on ``(host, port)`` (``port=0``: a free one, see ``.port``)."""

    def __init__(self, served: ServedPolicy, host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None):
        super().__init__((host, port), _Handler)
        self.served, self.limits, self.api_key = served, served.limits, api_key
        self.pool = ThreadPoolExecutor(self.limits.workers, thread_name_prefix="agra-serve-http")
        self.slots = threading.BoundedSemaphore(self.limits.max_connections)
        self.requests = 0
        self.max_requests: int | None = None
        self.count_lock = threading.Lock()

    @property
    def port(self) -> int:
        return self.server_address[1]

    def process_request(self, request, client_address) -> None:
        if not self.slots.acquire(timeout=SLOT_GRACE_S):
            request.settimeout(1.0)
            try:
                request.sendall(_busy_response(f"server busy: {self.limits.max_connections} connections open"))
            except OSError:
                pass
            self.shutdown_request(request)
            log.warning("refused a connection from %s: --max_connections reached", client_address[0])
            return
        self.pool.submit(self._work, request, client_address)

    def _work(self, request, client_address) -> None:
        try:
            self.finish_request(request, client_address)
        except Exception:  # noqa: BLE001 -- one connection's failure must not end the worker
            self.handle_error(request, client_address)
        finally:
            self.shutdown_request(request)
            self.slots.release()

    def server_close(self) -> None:
        super().server_close()
        self.pool.shutdown(wait=False, cancel_futures=True)

    def serve(self, max_requests: int | None = None) -> None:
        """Serve forever, or until ``max_requests`` requests have been answered."""
        self.max_requests = max_requests
        self.serve_forever()

    def count_request(self) -> None:
        with self.count_lock:
            self.requests += 1
            done = self.max_requests is not None and self.requests == self.max_requests
        if done:
            threading.Thread(target=self.shutdown, daemon=True).start()


class _Handler(BaseHTTPRequestHandler):
    server: HTTPPolicyServer
    protocol_version = "HTTP/1.1"

    def setup(self) -> None:
        self.timeout = self.server.limits.read_timeout  # per read; StreamRequestHandler applies it
        super().setup()

    def log_message(self, fmt, *args):  # route http.server's own lines to logging
        log.debug(fmt, *args)

    def _reply(self, status: int, payload: dict, t0: float) -> None:
        payload = dict(payload)
        latency = (time.perf_counter() - t0) * 1e3
        if status == 200 and self.path == "/infer":
            payload["server_latency_ms"] = latency
        body = packb(payload)
        self.send_response(status)
        self.send_header("Content-Type", CONTENT_TYPE)
        self.send_header("Content-Length", str(len(body)))
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(body)
        self.server.count_request()
        log.info("%s %s -> %d in %.1f ms%s", self.command, self.path, status, latency,
                 f" ({payload['error']})" if "error" in payload else "")  # fmt: skip

    def _authorized(self) -> bool:
        key = self.server.api_key
        given = self.headers.get("Authorization", "")
        return key is None or hmac.compare_digest(given.encode(), f"Api-Key {key}".encode())

    def do_GET(self) -> None:  # noqa: N802
        t0 = time.perf_counter()
        if self.path == "/healthz":
            self._reply(200, {"ok": True}, t0)
        elif not self._authorized():
            self._reply(401, {"error": UNAUTHORIZED}, t0)
        elif self.path == "/metadata":
            self._reply(200, self.server.served.metadata(), t0)
        else:
            self._reply(404, {"error": f"unknown path {self.path}; use GET /healthz, /metadata or POST /infer"}, t0)

    def _body(self, n: int, t0: float) -> bytes | None:
        """Read ``n`` bytes within ``read_timeout`` of the request's start (``None``: answered 408, or the
        client left)."""
        deadline, parts, left = t0 + self.server.limits.read_timeout, [], n
        try:
            while left:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    raise TimeoutError
                self.connection.settimeout(remaining)
                part = self.rfile.read1(min(left, CHUNK))
                if not part:  # the client went away mid-body: nobody to answer
                    self.close_connection = True
                    return None
                parts.append(part)
                left -= len(part)
        except TimeoutError:
            self.close_connection = True
            limit = self.server.limits.read_timeout
            self._reply(408, {"error": f"body not received within --read_timeout={limit:g} s"}, t0)
            return None
        self.connection.settimeout(self.server.limits.read_timeout)
        return b"".join(parts)

    def _refuse_unread(self, status: int, message: str, t0: float) -> None:
        """Answer a POST without reading its body, then close: half-close and discard what the client still
        sends for ``LINGER_S`` (an unread body would make the kernel reset the connection before the client
        reads the answer, or be parsed as the next request)."""
        self.close_connection = True
        self._reply(status, {"error": message}, t0)
        self.wfile.flush()
        deadline, scratch = time.perf_counter() + LINGER_S, bytearray(CHUNK)
        try:
            self.connection.shutdown(socket.SHUT_WR)
            while (remaining := deadline - time.perf_counter()) > 0:
                self.connection.settimeout(remaining)
                if not self.connection.recv_into(scratch):
                    break
        except OSError:  # timeouts included: the client had its chance
            pass

    def do_POST(self) -> None:  # noqa: N802
        t0 = time.perf_counter()
        if not self._authorized():
            self._refuse_unread(401, UNAUTHORIZED, t0)
            return
        if self.path != "/infer":
            self._refuse_unread(404, f"unknown path {self.path}; POST /infer", t0)
            return
        try:
            n = int(self.headers.get("Content-Length", "0"))
        except ValueError:
            n = -1
        max_bytes = self.server.limits.max_bytes
        if n <= 0 or n > max_bytes:
            message = f"body of {n} bytes exceeds --max_bytes={max_bytes}" if n > 0 else "missing or empty body"
            self._refuse_unread(413 if n > 0 else 400, message, t0)
            return
        body = self._body(n, t0)
        if body is None:
            return
        try:
            self._reply(200, self.server.served.infer(decode(body, self.server.limits)), t0)
        except (RequestError, ServerError) as err:
            if isinstance(err, ServerError):
                log.error("inference failed: %s", err)
            self._reply(err.status, {"error": str(err)}, t0)
        except Exception as err:  # noqa: BLE001 -- keep serving; report the failure
            log.exception("inference failed")
            self._reply(500, {"error": f"{type(err).__name__}: {err}"}, t0)
