"""What a request may cost the policy server (both protocols), the errors it answers with, and the
bounded decoding of a request body.

``Limits``: ``max_batch`` rows per request (the served batch sizes, compiled at start-up, are the powers of
two below it and itself); ``max_bytes`` per request body / websocket message; ``max_elements`` decoded
array elements per request; ``workers`` request threads; ``max_connections`` open connections (more are
refused with 503); ``read_timeout`` seconds a connection may stall inside a request (HTTP: also between
requests); ``idle_timeout`` seconds an openpi websocket may stay silent between observations.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from agra_jax.serving.client import ArrayLimitError, unpackb

MAX_LIST = 4096  # the longest msgpack list / map a request may hold (shapes, instruction lists, keys)


class RequestError(ValueError):
    """The client's fault: a malformed request (``status`` 400) or one over a limit (413)."""

    status = 400


class TooLarge(RequestError):
    status = 413


class ServerError(RuntimeError):
    """The server's fault (``status`` 500), e.g. non-finite actions; the message names the cause."""

    status = 500


@dataclasses.dataclass(frozen=True)
class Limits:
    max_batch: int = 4
    max_bytes: int = 16 << 20
    max_elements: int = 1 << 23
    workers: int = 4
    max_connections: int = 16
    read_timeout: float = 30.0
    idle_timeout: float = 600.0

    def __post_init__(self):
        for name in ("max_batch", "max_bytes", "max_elements", "workers", "max_connections"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        for name in ("read_timeout", "idle_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"--{name} must be > 0 seconds, got {getattr(self, name)}")

    def batch_sizes(self) -> tuple[int, ...]:
        """The compiled batch sizes: powers of two below ``max_batch``, and ``max_batch``."""
        sizes = [1 << i for i in range(self.max_batch.bit_length()) if 1 << i < self.max_batch]
        return (*sizes, self.max_batch)

    @staticmethod
    def add_arguments(p: argparse.ArgumentParser) -> None:
        d = Limits()
        p.add_argument("--max_batch", type=int, default=d.max_batch, help="rows per request (compiled at start)")
        p.add_argument("--max_bytes", type=int, default=d.max_bytes, help="bytes per request body / message")
        p.add_argument("--max_elements", type=int, default=d.max_elements, help="decoded array elements per request")
        p.add_argument("--workers", type=int, default=d.workers, help="request worker threads")
        p.add_argument("--max_connections", type=int, default=d.max_connections, help="open connections at most")
        p.add_argument("--read_timeout", type=float, default=d.read_timeout, help="seconds a request may stall")
        p.add_argument("--idle_timeout", type=float, default=d.idle_timeout, help="openpi: seconds between frames")

    @staticmethod
    def from_args(args: argparse.Namespace) -> Limits:
        return Limits(**{f.name: getattr(args, f.name) for f in dataclasses.fields(Limits)})


def decode(body: bytes, limits: Limits) -> Any:
    """A request body -> its msgpack-numpy value, within ``limits`` (``TooLarge`` / ``RequestError``)."""
    if len(body) > limits.max_bytes:
        raise TooLarge(f"request of {len(body)} bytes exceeds --max_bytes={limits.max_bytes}")
    try:
        return unpackb(body, max_elements=limits.max_elements, max_len=MAX_LIST)
    except ArrayLimitError as err:
        raise TooLarge(f"{err} (--max_elements={limits.max_elements})") from None
    except Exception as err:  # noqa: BLE001 -- any decoding failure is the client's
        raise RequestError(f"request is not a msgpack-numpy map: {type(err).__name__}: {err}") from None
