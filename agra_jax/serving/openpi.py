"""openpi's websocket policy protocol (what openpi-client's ``WebsocketClientPolicy`` speaks).

On connect the server sends the policy's metadata (a msgpack map, see :meth:`OpenpiPolicyServer.metadata`);
then each binary frame is a msgpack-numpy observation (openpi's ``msgpack_numpy`` layout), translated by the
observation-key map (:mod:`agra_jax.serving.keymap`) and answered with ``{"actions": float32 [K, Da] (raw
units), "server_timing": {"infer_ms", "queue_ms", "prev_total_ms"}}``. A refused or failed observation is
answered with a text frame ``"<RequestError|TooLarge|ServerError> (<status>): <message>"`` (openpi-client
raises it as ``RuntimeError``) and the connection stays open. A frame over ``max_bytes`` closes the connection
with code 1009 and the reason. ``GET /healthz`` answers ``OK``; with an API key every websocket must send
``Authorization: Api-Key <key>`` (401 otherwise). A connection beyond ``max_connections`` is closed at once
(1013, "server busy"); one silent for ``idle_timeout`` seconds is closed (1000, with the reason).
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from agra_jax.serving.client import packb
from agra_jax.serving.keymap import ObsMap
from agra_jax.serving.limits import RequestError, ServerError, decode
from agra_jax.serving.served_policy import ServedPolicy

log = logging.getLogger("agra_jax.serve")


class OpenpiPolicyServer:
    """``served`` over openpi's websocket protocol on ``(host, port)`` (``port=0``: a free one, see ``.port``)."""

    def __init__(
        self,
        served: ServedPolicy,
        obs_map: ObsMap | None = None,
        host: str = "127.0.0.1",
        port: int = 8000,
        api_key: str | None = None,
    ):
        self.served, self.limits, self.api_key = served, served.limits, api_key
        self.obs_map = obs_map or ObsMap()
        embodiments = list(served.policy.embodiments.values())
        if self.obs_map.embodiment is None and len(embodiments) == 1:  # openpi clients never name one
            self.obs_map = ObsMap(**{**self.obs_map.describe(), "embodiment": embodiments[0].name})
        known = {e.name for e in embodiments} | {e.embodiment_id for e in embodiments}
        if self.obs_map.embodiment is not None and self.obs_map.embodiment not in known:
            names = {e.name: e.embodiment_id for e in embodiments}
            raise ValueError(f"--embodiment {self.obs_map.embodiment!r} is not the policy's; known (name: id) {names}")
        self.sock = socket.create_server((host, port))
        self.pool = ThreadPoolExecutor(self.limits.workers, thread_name_prefix="agra-serve-openpi")
        self.requests, self.active = 0, 0
        self.max_requests: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def metadata(self) -> dict:
        """Sent on connect: the policy's metadata plus the protocol and the observation map in use."""
        return {**self.served.metadata(), "protocol": "openpi", "observation_map": self.obs_map.describe()}

    # ---------------------------------------------------------------- connection handling
    def _process_request(self, connection: ServerConnection, request):
        if request.path == "/healthz":
            return connection.respond(200, "OK\n")
        key = self.api_key
        given = request.headers.get("Authorization", "")
        if key is not None and not hmac.compare_digest(given.encode(), f"Api-Key {key}".encode()):
            return connection.respond(401, "missing or wrong 'Authorization: Api-Key <key>' header\n")
        return None

    def _infer(self, message: bytes) -> dict:
        return self.served.infer(self.obs_map.apply(decode(message, self.limits)))

    async def _handler(self, ws: ServerConnection) -> None:
        self.active += 1  # on the event loop thread only
        try:
            if self.active > self.limits.max_connections:
                log.warning("refused %s: --max_connections=%d reached", ws.remote_address, self.limits.max_connections)
                await ws.close(1013, f"server busy: {self.limits.max_connections} connections open")
                return
            await ws.send(packb(self.metadata()))
            await self._answer(ws)
        except ConnectionClosed as err:
            frame = err.sent or err.rcvd
            if frame is not None and frame.code not in (1000, 1001):
                log.warning("closed %s: %s", ws.remote_address, err)  # e.g. 1009: a frame over --max_bytes
        finally:
            self.active -= 1

    async def _answer(self, ws: ServerConnection) -> None:
        """Answer observations until the client closes or stays silent for ``idle_timeout``."""
        loop, peer, prev_total_ms = asyncio.get_running_loop(), ws.remote_address, None
        while True:
            try:
                message = await asyncio.wait_for(ws.recv(), self.limits.idle_timeout)
            except TimeoutError:
                await ws.close(1000, f"idle for {self.limits.idle_timeout:g} s (--idle_timeout)")
                return
            t0 = time.perf_counter()
            try:
                if isinstance(message, str):
                    raise RequestError("expected a binary msgpack frame (openpi-client's Packer), got a text frame")
                out = await loop.run_in_executor(self.pool, self._infer, message)
            except (RequestError, ServerError) as err:
                log.log(logging.ERROR if isinstance(err, ServerError) else logging.INFO, "openpi %s: %s", peer, err)
                await ws.send(f"{type(err).__name__} ({err.status}): {err}")
                continue
            except Exception as err:  # noqa: BLE001 -- keep serving; report the failure
                log.exception("inference failed")
                await ws.send(f"ServerError (500): {type(err).__name__}: {err}")
                continue
            timing = dict(out["server_timing"])
            if prev_total_ms is not None:
                timing["prev_total_ms"] = prev_total_ms
            await ws.send(packb({"actions": out["actions"], "server_timing": timing}))
            prev_total_ms = (time.perf_counter() - t0) * 1e3
            shape = [np.shape(a) for a in out["actions"]] if isinstance(out["actions"], list) else out["actions"].shape
            log.info("openpi %s -> actions %s in %.1f ms", peer, shape, prev_total_ms)
            self._count()

    def _count(self) -> None:
        self.requests += 1  # on the event loop thread only
        if self.max_requests is not None and self.requests >= self.max_requests:
            self._stop.set()

    # ---------------------------------------------------------------- life cycle
    async def _main(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        lim = self.limits
        async with serve(
            self._handler,
            sock=self.sock,
            process_request=self._process_request,
            compression=None,
            max_size=lim.max_bytes,
            max_queue=2,  # frames buffered per connection; then the socket is not read
            open_timeout=lim.read_timeout,
            close_timeout=lim.read_timeout,
        ):
            self._ready.set()
            await self._stop.wait()

    def serve(self, max_requests: int | None = None) -> None:
        """Serve (this thread runs the event loop) until :meth:`shutdown` or ``max_requests`` answers."""
        self.max_requests = max_requests
        try:
            asyncio.run(self._main())
        finally:
            self._ready.set()

    def wait_ready(self, timeout: float = 30.0) -> None:
        if not self._ready.wait(timeout):
            raise TimeoutError(f"openpi server not listening after {timeout} s")

    def shutdown(self) -> None:
        """Stop :meth:`serve` from another thread (open connections are closed with 1001)."""
        self.wait_ready()
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stop.set)

    def server_close(self) -> None:
        self.sock.close()
        self.pool.shutdown(wait=False, cancel_futures=True)
