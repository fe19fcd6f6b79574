"""Client of the policy server (``python -m agra_jax.serve``) and the msgpack-numpy wire format.

Wire format: msgpack maps; a numpy array is ``{"__ndarray__": True, "data": bytes, "dtype": str, "shape":
[...]}`` and a numpy scalar ``{"__npgeneric__": True, "data": value, "dtype": str}`` (openpi's layout). Only
numeric and bool dtypes cross the wire (no object arrays, no pickle).

    client = PolicyClient("127.0.0.1", 8000)
    client.metadata()      # image size, state/action dims, embodiments, instructions
    out = client.infer({"image": uint8 [B, H, W, 3], "state": float32 [B, Ds],
                        "instruction": ["put the red cube in the blue box"], "embodiment": "toyworld"}, seed=0)
    out["actions"]         # float32 [B, K, Da] in the embodiment's raw units
"""

from __future__ import annotations

import urllib.error
import urllib.request
from typing import Any

import msgpack
import numpy as np

CONTENT_TYPE = "application/msgpack"


class PolicyServerError(RuntimeError):
    """The server rejected a request (``status`` 4xx) or failed on it (5xx); ``str()`` is its message."""

    def __init__(self, message: str, status: int):
        super().__init__(message)
        self.status = status


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biufc":
            raise TypeError(f"cannot send an array of dtype {obj.dtype} (numeric or bool only)")
        return {"__ndarray__": True, "data": obj.tobytes(), "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {"__npgeneric__": True, "data": obj.item(), "dtype": obj.dtype.str}
    return obj


def _decode(obj: dict) -> Any:
    if obj.get("__ndarray__") is True:
        dtype = np.dtype(obj["dtype"])
        if dtype.kind not in "biufc":
            raise TypeError(f"array dtype {dtype} not allowed (numeric or bool only)")
        shape = tuple(int(s) for s in obj["shape"])
        data = obj["data"]
        if not isinstance(data, bytes) or len(data) != int(np.prod(shape)) * dtype.itemsize:
            raise ValueError(f"array payload of {len(data)} bytes does not match shape {shape} dtype {dtype}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if obj.get("__npgeneric__") is True:
        return np.dtype(obj["dtype"]).type(obj["data"])
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)


class PolicyClient:
    """HTTP client; one request at a time, ``timeout`` seconds each."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, timeout: float = 120.0):
        self.base = f"http://{host}:{port}"
        self.timeout = timeout

    def _request(self, method: str, path: str, body: bytes | None = None) -> Any:
        req = urllib.request.Request(self.base + path, data=body, method=method)
        if body is not None:
            req.add_header("Content-Type", CONTENT_TYPE)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return unpackb(resp.read())
        except urllib.error.HTTPError as err:
            payload = err.read()
            try:
                message = unpackb(payload).get("error", "")
            except Exception:  # noqa: BLE001 -- non-msgpack error page
                message = payload.decode(errors="replace")
            raise PolicyServerError(f"HTTP {err.code}: {message}", err.code) from None

    def health(self) -> dict:
        return self._request("GET", "/healthz")

    def metadata(self) -> dict:
        return self._request("GET", "/metadata")

    def infer(self, obs: dict, seed: int | None = None) -> dict:
        """``obs``: ``image``, ``state``, ``instruction`` (or ``instruction_id``), ``embodiment`` (name or id);
        returns ``{"actions", "embodiment", "server_latency_ms"}``."""
        payload = dict(obs)
        if seed is not None:
            payload["seed"] = int(seed)
        return self._request("POST", "/infer", packb(payload))

    def infer_raw(self, body: bytes) -> dict:
        """POST raw bytes to ``/infer`` (for testing the server's input checks)."""
        return self._request("POST", "/infer", body)
