"""Policy server: ``python -m agra_jax.serve --checkpoint=WORKDIR [--host 127.0.0.1] [--port 8000]``.

HTTP + msgpack-numpy (see :mod:`agra_jax.serve_client` for the wire format and the client).

* ``GET /healthz`` -> ``{"ok": true}``; ``GET /metadata`` -> image size, dims, horizon, embodiments, instructions;
* ``POST /infer`` with a map ``{image: uint8 [B, H, W, 3] or [H, W, 3], state: float [B, Ds] or [Ds],
  instruction: str | [str] (or instruction_id: int | int [B]), embodiment: name | id, seed?: int}`` ->
  ``{actions: float32 [B, K, Da] (or [K, Da] for an unbatched request), embodiment, server_latency_ms}``
  in the embodiment's raw units. ``seed`` makes the sample reproducible; otherwise the server's seeded
  stream is used.

Malformed requests (not msgpack, unknown keys, wrong dtypes/shapes, unknown embodiments or instructions)
get HTTP 400 with ``{"error": message}``; the server keeps serving. Every request's latency is logged.
Binds to localhost by default; inference runs one request at a time.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from agra_jax.serve_client import CONTENT_TYPE, packb, unpackb

log = logging.getLogger("agra_jax.serve")
KEYS = {"image", "state", "instruction", "instruction_id", "embodiment", "embodiment_id", "seed"}
MAX_BODY = 256 * 1024 * 1024


class RequestError(ValueError):
    """A malformed request (HTTP 400)."""


def _embodiment(policy, payload: dict):
    key = "embodiment" if "embodiment" in payload else "embodiment_id" if "embodiment_id" in payload else None
    if key is None:
        raise RequestError("missing 'embodiment' (name or id)")
    value = payload[key]
    if isinstance(value, np.generic | np.ndarray) and np.ndim(value) == 0:
        value = value.item()
    by_name = {e.name: e for e in policy.embodiments.values()}
    known = {e.name: e.embodiment_id for e in policy.embodiments.values()}
    if isinstance(value, str) and value in by_name:
        return by_name[value]
    if isinstance(value, int) and not isinstance(value, bool) and value in policy.embodiments:
        return policy.embodiments[value]
    raise RequestError(f"unknown embodiment {value!r}; known (name: id) {known}")


def parse_request(policy, payload) -> tuple[dict, bool, int | None, object]:
    """Validate a decoded request -> ``(policy observation, batched, seed, embodiment assets)``."""
    if not isinstance(payload, dict):
        raise RequestError(f"request must be a msgpack map, got {type(payload).__name__}")
    unknown = sorted(set(payload) - KEYS)
    if unknown:
        raise RequestError(f"unknown request keys {unknown}; allowed {sorted(KEYS)}")
    emb = _embodiment(policy, payload)
    image = payload.get("image")
    if not isinstance(image, np.ndarray):
        raise RequestError("'image' must be a numpy array uint8 [B, H, W, 3] or [H, W, 3]")
    if image.dtype != np.uint8:
        raise RequestError(f"'image' must be uint8, got {image.dtype}")
    batched = image.ndim == 4
    if image.ndim not in (3, 4) or image.shape[-1] != 3 or min(image.shape) == 0:
        raise RequestError(f"'image' must be [B, H, W, 3] or [H, W, 3], got shape {image.shape}")
    image = image if batched else image[None]
    b = image.shape[0]
    state = payload.get("state")
    if not isinstance(state, np.ndarray) or state.dtype.kind != "f":
        got = state.dtype if isinstance(state, np.ndarray) else type(state).__name__
        raise RequestError(f"'state' must be a float32/float64 array, got {got}")
    state = state if batched else state[None]
    if state.ndim != 2 or state.shape[0] != b or not emb.state_dim <= state.shape[1] <= policy.state_dim:
        raise RequestError(
            f"'state' must be [{b}, {emb.state_dim}] for embodiment {emb.name!r}, got {payload['state'].shape}"
        )
    if not np.all(np.isfinite(state)):
        raise RequestError("'state' holds NaN or Inf")
    obs = {"image": image, "state": state.astype(np.float32), "embodiment_id": np.full((b,), emb.embodiment_id)}
    if "instruction_id" in payload:
        ids = np.asarray(payload["instruction_id"]).reshape(-1)
        if ids.dtype.kind not in "iu" or len(ids) != b:
            raise RequestError(f"'instruction_id' must be {b} integer(s), got {payload['instruction_id']!r}")
        if ids.min() < 0 or ids.max() >= len(policy.instructions):
            raise RequestError(f"'instruction_id' out of range [0, {len(policy.instructions)})")
        obs["instruction_id"] = ids.astype(np.int32)
    elif "instruction" in payload:
        text = payload["instruction"]
        texts = [text] if isinstance(text, str) else text
        if not isinstance(texts, list | tuple) or not all(isinstance(t, str) for t in texts) or len(texts) != b:
            raise RequestError(f"'instruction' must be a string or a list of {b} strings")
        if policy.config.text.kind != "hashed":
            bad = [t for t in texts if t not in policy.instructions]
            if bad:
                raise RequestError(f"instruction(s) not in the policy's text cache: {bad[:3]}")
        obs["instruction"] = list(texts)
    else:
        raise RequestError("missing 'instruction' (or 'instruction_id')")
    seed = payload.get("seed")
    if isinstance(seed, np.generic):
        seed = seed.item()
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise RequestError(f"'seed' must be a non-negative integer, got {seed!r}")
    return obs, batched, seed, emb


class PolicyServer(ThreadingHTTPServer):
    """The HTTP server around one loaded :class:`agra_jax.policy.Policy`."""

    daemon_threads = True

    def __init__(self, policy, host: str = "127.0.0.1", port: int = 8000, seed: int = 0):
        super().__init__((host, port), _Handler)
        self.policy = policy
        self.lock = threading.Lock()
        self.rng = np.random.default_rng(seed)
        self.requests = 0
        self.max_requests: int | None = None
        self.count_lock = threading.Lock()

    @property
    def port(self) -> int:
        return self.server_address[1]

    def metadata(self) -> dict:
        p = self.policy
        return {
            "image_size": list(p.image_size),
            "state_dim": p.state_dim,
            "action_dim": p.action_dim,
            "action_horizon": p.cfg.action.action_horizon,
            "embodiments": {
                e.name: {"id": e.embodiment_id, "state_dim": e.state_dim, "action_dim": e.action_dim}
                for e in p.embodiments.values()
            },
            "instructions": list(p.instructions),
            "text_kind": p.config.text.kind,
        }

    def infer(self, payload) -> dict:
        obs, batched, seed, emb = parse_request(self.policy, payload)
        p, b = self.policy, obs["image"].shape[0]
        with self.lock:
            rng = self.rng if seed is None else np.random.default_rng(seed)
            a_noise = rng.standard_normal(p.action_noise_shape(b)).astype(np.float32)
            v_noise = rng.standard_normal(p.video_noise_shape(b)).astype(np.float32)
            try:
                actions = p.sample_actions(obs, action_noise=a_noise, video_noise=v_noise)
            except ValueError as err:  # the policy's own input checks
                raise RequestError(str(err)) from err
        actions = actions[..., : emb.action_dim].astype(np.float32)
        return {"actions": actions if batched else actions[0], "embodiment": emb.name}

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
    server: PolicyServer
    protocol_version = "HTTP/1.1"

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
        self.end_headers()
        self.wfile.write(body)
        self.server.count_request()
        log.info("%s %s -> %d in %.1f ms%s", self.command, self.path, status, latency,
                 f" ({payload['error']})" if "error" in payload else "")  # fmt: skip

    def do_GET(self) -> None:  # noqa: N802
        t0 = time.perf_counter()
        if self.path == "/healthz":
            self._reply(200, {"ok": True}, t0)
        elif self.path == "/metadata":
            self._reply(200, self.server.metadata(), t0)
        else:
            self._reply(404, {"error": f"unknown path {self.path}; use GET /healthz, /metadata or POST /infer"}, t0)

    def do_POST(self) -> None:  # noqa: N802
        t0 = time.perf_counter()
        if self.path != "/infer":
            self._reply(404, {"error": f"unknown path {self.path}; POST /infer"}, t0)
            return
        try:
            n = int(self.headers.get("Content-Length", "0"))
        except ValueError:
            n = -1
        if n <= 0 or n > MAX_BODY:
            self.close_connection = True
            self._reply(413 if n > MAX_BODY else 400, {"error": f"body of {n} bytes (1..{MAX_BODY} expected)"}, t0)
            return
        body = self.rfile.read(n)
        try:
            payload = unpackb(body)
        except Exception as err:  # noqa: BLE001 -- any decoding failure is the client's
            self._reply(400, {"error": f"body is not a msgpack-numpy map: {err}"}, t0)
            return
        try:
            self._reply(200, self.server.infer(payload), t0)
        except RequestError as err:
            self._reply(400, {"error": str(err)}, t0)
        except Exception as err:  # noqa: BLE001 -- keep serving; report the failure
            log.exception("inference failed")
            self._reply(500, {"error": f"{type(err).__name__}: {err}"}, t0)


def make_server(policy, host: str = "127.0.0.1", port: int = 8000, seed: int = 0) -> PolicyServer:
    """Bind (``port=0``: a free port, see ``.port``); call ``.serve()`` or ``.serve_forever()`` to answer."""
    return PolicyServer(policy, host, port, seed)


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    p = argparse.ArgumentParser(prog="python -m agra_jax.serve", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max_requests", "--max-requests", type=int, default=None)
    p.add_argument("--no_warmup", "--no-warmup", action="store_true", help="skip the compile-on-start request")
    args = p.parse_args(argv)
    from agra_jax.policy import load_policy

    try:
        loopback = ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        loopback = args.host == "localhost"
    if not loopback:
        log.warning(
            "binding %s: the policy server has no authentication; expose it only on trusted networks", args.host
        )
    policy = load_policy(args.checkpoint)
    server = make_server(policy, args.host, args.port, args.seed)
    if not args.no_warmup:
        t0 = time.perf_counter()
        obs = policy.example_observation(1)
        policy.sample_actions(
            obs,
            action_noise=np.zeros(policy.action_noise_shape(1), np.float32),
            video_noise=np.zeros(policy.video_noise_shape(1), np.float32),
        )
        log.info("warm-up (compile) %.1f s", time.perf_counter() - t0)
    log.info(
        "serving %s on http://%s:%d (POST /infer, GET /metadata, /healthz)", args.checkpoint, args.host, server.port
    )
    try:
        server.serve(args.max_requests)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


if __name__ == "__main__":
    main()
