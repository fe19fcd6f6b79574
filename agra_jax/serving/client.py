"""Client of the HTTP policy server (``python -m agra_jax.serve``) and the msgpack-numpy wire format.

Wire format (both protocols): msgpack maps in openpi's ``msgpack_numpy`` layout; a numpy array is
``{b"__ndarray__": True, b"data": bytes, b"dtype": str, b"shape": [...]}`` and a numpy scalar
``{b"__npgeneric__": True, b"data": value, b"dtype": str}`` (the keys may also be ``str``). Only bool,
integer and float dtypes cross the wire (no object arrays, no pickle), so openpi-client's ``unpackb`` reads
our frames and we read its frames.

    client = PolicyClient("127.0.0.1", 8000)
    client.metadata()      # image size, state/action dims, embodiments, instructions, limits
    out = client.infer({"image": uint8 [B, H, W, 3], "state": float32 [B, Ds],
                        "instruction": ["put the red cube in the blue box"], "embodiment": "toyworld"}, seed=0)
    out["actions"]         # float32 [B, K, Da] in the embodiment's raw units

(The websocket ``--protocol=openpi`` server is driven by openpi-client's ``WebsocketClientPolicy``.)
"""

from __future__ import annotations

import math
import urllib.error
import urllib.request
from typing import Any

import msgpack
import numpy as np

CONTENT_TYPE = "application/msgpack"
DTYPE_KINDS = "biuf"  # bool, signed / unsigned integer, float


class PolicyServerError(RuntimeError):
    """The server rejected a request (``status`` 4xx) or failed on it (5xx); ``str()`` is its message."""

    def __init__(self, message: str, status: int):
        super().__init__(message)
        self.status = status


class ArrayLimitError(ValueError):
    """A decoded message holds more array elements than the reader allows."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in DTYPE_KINDS:
        raise TypeError(f"cannot send dtype {obj.dtype} (bool, integer or float only)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _field(obj: dict, name: str) -> Any:
    key = name.encode()
    return obj[key] if key in obj else obj[name]


def _has(obj: dict, name: str) -> bool:
    return obj.get(name.encode(), obj.get(name)) is True


class _Decoder:
    """msgpack ``object_hook`` rebuilding arrays; counts their elements against ``max_elements``."""

    def __init__(self, max_elements: int | None):
        self.max_elements = max_elements
        self.elements = 0

    def _dtype(self, obj: dict) -> np.dtype:
        dtype = np.dtype(_field(obj, "dtype"))
        if dtype.kind not in DTYPE_KINDS:
            raise TypeError(f"array dtype {dtype} not allowed (bool, integer or float only)")
        return dtype

    def __call__(self, obj: dict) -> Any:
        if _has(obj, "__ndarray__"):
            dtype = self._dtype(obj)
            shape = _field(obj, "shape")
            if not isinstance(shape, list | tuple) or not all(isinstance(s, int) and s >= 0 for s in shape):
                raise ValueError(f"array shape {shape!r} is not a list of non-negative integers")
            n = math.prod(shape)
            self.elements += n
            if self.max_elements is not None and self.elements > self.max_elements:
                raise ArrayLimitError(
                    f"the message holds more than {self.max_elements} array elements (this array: {tuple(shape)})"
                )
            data = _field(obj, "data")
            if not isinstance(data, bytes) or len(data) != n * dtype.itemsize:
                size = len(data) if isinstance(data, bytes) else type(data).__name__
                raise ValueError(f"array payload of {size} bytes does not match shape {tuple(shape)} dtype {dtype}")
            return np.frombuffer(data, dtype=dtype).reshape(shape)
        if _has(obj, "__npgeneric__"):
            return self._dtype(obj).type(_field(obj, "data"))
        return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes, max_elements: int | None = None, max_len: int | None = None) -> Any:
    """Decode one message; ``max_elements`` caps the array elements it holds in all, ``max_len`` the length of
    any msgpack list or map (both raise ``ValueError``)."""
    lengths = {} if max_len is None else {"max_array_len": max_len, "max_map_len": max_len}
    return msgpack.unpackb(
        data, object_hook=_Decoder(max_elements), raw=False, strict_map_key=False, max_ext_len=0, **lengths
    )


class PolicyClient:
    """HTTP client; one request at a time, ``timeout`` seconds each; ``api_key`` for a server started with one."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, timeout: float = 120.0, api_key: str | None = None):
        self.base = f"http://{host}:{port}"
        self.timeout = timeout
        self.api_key = api_key

    def _request(self, method: str, path: str, body: bytes | None = None) -> Any:
        req = urllib.request.Request(self.base + path, data=body, method=method)
        if body is not None:
            req.add_header("Content-Type", CONTENT_TYPE)
        if self.api_key:
            req.add_header("Authorization", f"Api-Key {self.api_key}")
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
        returns ``{"actions", "embodiment", "server_timing", "server_latency_ms"}``."""
        payload = dict(obs)
        if seed is not None:
            payload["seed"] = int(seed)
        return self._request("POST", "/infer", packb(payload))

    def infer_raw(self, body: bytes) -> dict:
        """POST raw bytes to ``/infer`` (for testing the server's input checks)."""
        return self._request("POST", "/infer", body)
