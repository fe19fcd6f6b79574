"""Soak the policy server on loopback: ``clients`` concurrent clients x ``requests`` requests each, a
``bad_fraction`` of them malformed or oversized, through one protocol, bounded in time.

    python -m agra_jax.serving.soak --checkpoint=WORKDIR [--protocol=http,openpi] [--clients=8] [--requests=40]

Every good request (batch 1, its own seed) must return the actions an in-process call with that seed gives;
every bad one must be refused with its reason (status and message); the server must answer a fresh client
at the end and its resident memory stay bounded. Prints one JSON report per protocol, plus the in-process
latency, with p50/p99 latency per action chunk at batch 1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import sys
import threading
import time

import numpy as np
import websockets.sync.client as ws_client
from websockets.exceptions import ConnectionClosed

from agra_jax.policy import load_policy
from agra_jax.serving.client import PolicyClient, PolicyServerError, packb, unpackb
from agra_jax.serving.http import HTTPPolicyServer
from agra_jax.serving.keymap import ObsMap
from agra_jax.serving.limits import Limits
from agra_jax.serving.openpi import OpenpiPolicyServer
from agra_jax.serving.served_policy import ServedPolicy

SEEDS = (11, 12, 13)
# kind -> (HTTP status, message fragment); openpi answers "<Kind> (<status>): <message>" or closes with 1009
BAD = {
    "state_width": (400, "'state' must be ["),
    "nan_state": (400, "NaN or Inf"),
    "unknown_key": (400, "unknown request keys"),
    "not_msgpack": (400, "not a msgpack-numpy map"),
    "batch": (413, "exceeds --max_batch"),
    "elements": (413, "array elements"),
    "bytes": (413, "exceeds"),
}


def _percentiles(ms: list[float]) -> dict:
    if not ms:
        return {"n": 0}
    return {"n": len(ms), "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


def _rss_mb() -> float:
    """Resident set size of this process now (Linux ``/proc``; elsewhere the peak so far)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10


class _Requests:
    """The soak's request bodies: good ones (with their expected actions) and each kind of bad one."""

    def __init__(self, served: ServedPolicy):
        p, lim = served.policy, served.limits
        obs = p.example_observation(1, seed=1)
        self.emb = p.embodiments[int(obs["embodiment_id"][0])]
        self.good = {
            "image": obs["image"][0],
            "state": obs["state"][0, : self.emb.state_dim],
            "instruction": obs["instruction"][0],
            "embodiment": self.emb.name,
        }
        self.expected = {}
        for seed in SEEDS:
            rng = np.random.default_rng(seed)
            a = rng.standard_normal(p.action_noise_shape(1)).astype(np.float32)
            v = rng.standard_normal(p.video_noise_shape(1)).astype(np.float32)
            batch = {k: obs[k] for k in ("image", "instruction", "embodiment_id")}
            batch["state"] = obs["state"][:, : self.emb.state_dim]
            self.expected[seed] = p.sample_actions(batch, action_noise=a, video_noise=v)[0, :, : self.emb.action_dim]
        side = int(np.sqrt(lim.max_elements / 3)) + 2  # one image just over max_elements
        g = self.good
        self.bad = {
            "state_width": packb({**g, "state": np.zeros(self.emb.state_dim + 1, np.float32)}),
            "nan_state": packb({**g, "state": np.full(self.emb.state_dim, np.nan, np.float32)}),
            "unknown_key": packb({**g, "joint_torques": np.zeros(3, np.float32)}),
            "not_msgpack": b"\xc1\xc1 not msgpack",
            "batch": packb({**g, "image": np.zeros((200_000, 1, 1, 3), np.uint8)}),  # 600 KB asking for B=200000
            "elements": packb({**g, "image": np.zeros((side, side, 3), np.uint8)}),
            "bytes": packb({**g, "image": np.zeros((lim.max_bytes // 3 + 1, 1, 3), np.uint8)}),
        }
        sizes = {k: len(v) for k, v in self.bad.items()}
        if not sizes["batch"] < sizes["elements"] <= lim.max_bytes < sizes["bytes"]:
            raise ValueError(f"the soak needs 600 KB < max_elements (uint8) <= max_bytes; got {lim}")

    def body(self, seed: int) -> bytes:
        return packb({**self.good, "seed": seed})


class _HTTPDriver:
    def __init__(self, port: int):
        self.client = PolicyClient("127.0.0.1", port, timeout=120)

    def ready(self) -> None:
        pass  # a connection per request

    def send(self, body: bytes) -> tuple[int, str, np.ndarray | None]:
        """-> ``(status, error message, actions)``."""
        try:
            return 200, "", self.client.infer_raw(body)["actions"]
        except PolicyServerError as err:
            return err.status, str(err), None

    def close(self) -> None:
        pass


class _OpenpiDriver:
    """What openpi-client's ``WebsocketClientPolicy`` does, on raw frames (to send malformed ones), reconnecting
    after the server closed the connection."""

    def __init__(self, port: int):
        self.uri, self.ws, self.stack = f"ws://127.0.0.1:{port}", None, contextlib.ExitStack()

    def ready(self) -> None:
        if self.ws is None:
            connect = ws_client.connect(self.uri, compression=None, max_size=None, open_timeout=60)
            self.ws = self.stack.enter_context(connect)
            unpackb(self.ws.recv())  # the metadata

    def send(self, body: bytes) -> tuple[int, str, np.ndarray | None]:
        self.ready()
        try:
            self.ws.send(body)
            reply = self.ws.recv()
        except ConnectionClosed as err:
            self.stack.close()
            self.ws = None
            frame = err.rcvd or err.sent
            return (1009 if frame and frame.code == 1009 else 0), str(err), None
        if isinstance(reply, str):
            status = int(reply.split("(", 1)[1].split(")", 1)[0]) if "(" in reply else 0
            return status, reply, None
        return 200, "", unpackb(reply)["actions"]

    def close(self) -> None:
        self.stack.close()


DRIVERS = {"http": _HTTPDriver, "openpi": _OpenpiDriver}
SERVERS = {  # a loopback server on a free port; openpi with the policy's own keys (so requests carry a seed)
    "http": lambda served: HTTPPolicyServer(served, "127.0.0.1", 0),
    "openpi": lambda served: OpenpiPolicyServer(served, ObsMap(), "127.0.0.1", 0),
}


def _check(kind: str, protocol: str, status: int, message: str) -> str | None:
    want_status, fragment = BAD[kind]
    if protocol == "openpi" and kind == "bytes":  # refused by the websocket layer: close 1009 with the reason
        want_status = 1009
    if status != want_status or fragment not in message:
        return f"{kind}: got {status} {message[:200]!r}, want {want_status} with {fragment!r}"
    return None


def soak(
    served: ServedPolicy,
    protocol: str,
    clients: int = 8,
    requests: int = 40,
    bad_fraction: float = 0.2,
    deadline_s: float = 600.0,
) -> dict:
    """Run the soak through ``protocol`` on a fresh loopback server around ``served``; returns the report
    (``failures`` lists every wrong answer; empty means all good and bad requests were answered right)."""
    reqs = _Requests(served)
    server = SERVERS[protocol](served)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    if protocol == "openpi":
        server.wait_ready()
    kinds = sorted(BAD)
    failures, latencies, refused = [], [], dict.fromkeys(kinds, 0)
    lock, t_end = threading.Lock(), time.monotonic() + deadline_s
    rss_before, peak_before = _rss_mb(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10

    def client(c: int) -> None:
        driver, n_bad = DRIVERS[protocol](server.port), 0
        try:
            for i in range(requests):
                if time.monotonic() > t_end:
                    with lock:
                        failures.append(f"client {c}: deadline reached after {i} requests")
                    return
                if int((i + 1) * bad_fraction) > int(i * bad_fraction):  # evenly spread
                    kind, n_bad = kinds[(c + n_bad * clients) % len(kinds)], n_bad + 1  # the clients share the kinds
                    status, message, _ = driver.send(reqs.bad[kind])
                    problem = _check(kind, protocol, status, message)
                    with lock:
                        refused[kind] += problem is None
                        failures.extend([f"client {c} request {i}: {problem}"] if problem else [])
                    continue
                s = SEEDS[(c + i) % len(SEEDS)]
                driver.ready()
                t0 = time.perf_counter()
                status, message, actions = driver.send(reqs.body(s))
                dt = (time.perf_counter() - t0) * 1e3
                ok = status == 200 and np.allclose(actions, reqs.expected[s], rtol=1e-5, atol=1e-5)
                with lock:
                    latencies.append(dt)
                    failures.extend([] if ok else [f"client {c} request {i}: good request got {status} {message}"])
        except Exception as err:  # noqa: BLE001 -- a crashed client is a failure of the soak, reported
            with lock:
                failures.append(f"client {c}: {type(err).__name__}: {err}")
        finally:
            driver.close()

    t0 = time.monotonic()
    threads = [threading.Thread(target=client, args=(c,), daemon=True) for c in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(max(0.0, t_end - time.monotonic()) + 5)
    wall = time.monotonic() - t0
    failures += [f"client thread {i} still running after the deadline" for i, t in enumerate(threads) if t.is_alive()]
    fresh = DRIVERS[protocol](server.port)
    status, message, actions = fresh.send(reqs.body(SEEDS[0]))
    fresh.close()
    alive = status == 200 and np.allclose(actions, reqs.expected[SEEDS[0]], rtol=1e-5, atol=1e-5)
    failures += [] if alive else [f"server not answering after the soak: {status} {message}"]
    server.shutdown()
    thread.join(30)
    server.server_close()
    return {
        "protocol": protocol,
        "clients": clients,
        "requests_per_client": requests,
        "good": len(latencies),
        "refused": refused,
        "failures": failures,
        "alive": alive,
        "wall_s": wall,
        "latency_batch1": _percentiles(latencies),
        "rss_mb": {"before": rss_before, "after": _rss_mb()},
        "peak_rss_growth_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10 - peak_before,
    }


def in_process_latency(served: ServedPolicy, n: int = 50) -> dict:
    """p50/p99 of ``served.infer`` at batch 1 in this process (no transport)."""
    reqs, ms = _Requests(served), []
    for i in range(n):
        t0 = time.perf_counter()
        served.infer({**reqs.good, "seed": i})
        ms.append((time.perf_counter() - t0) * 1e3)
    return {"protocol": "in-process", **_percentiles(ms)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agra_jax.serving.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--protocol", default=",".join(SERVERS), help="comma-separated, of " + ", ".join(SERVERS))
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--requests", type=int, default=40, help="per client")
    p.add_argument("--bad_fraction", type=float, default=0.2)
    p.add_argument("--sequential", type=int, default=100, help="requests of the latency-only runs (one client)")
    p.add_argument("--deadline", type=float, default=900.0, help="seconds per protocol")
    Limits.add_arguments(p)
    p.set_defaults(max_bytes=2 << 20, max_elements=1 << 20, max_connections=64)
    args = p.parse_args(argv)
    served = ServedPolicy(load_policy(args.checkpoint), Limits.from_args(args))
    reports = [in_process_latency(served, args.sequential)]
    for protocol in args.protocol.split(","):
        reports.append(soak(served, protocol, 1, args.sequential, 0.0, args.deadline))  # latency alone
        reports.append(soak(served, protocol, args.clients, args.requests, args.bad_fraction, args.deadline))
    for r in reports:
        print(json.dumps(r))
    return int(any(r.get("failures") for r in reports))


if __name__ == "__main__":
    sys.exit(main())
