"""The policy server over HTTP: a client round trip on 127.0.0.1 (free port) equal to the in-process policy,
padded batches, malformed / oversized / heavy requests refused with their reason while the server keeps
serving, nothing compiled while serving, non-finite actions as server errors, the API key, the bounded
connection pool and read timeouts; and unique embodiment ids across a config's data sources."""

import copy
import dataclasses
import socket
import threading
import time

import jax
import msgpack
import numpy as np
import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.data.config import DataConfig
from agra_jax.serve import make_server
from agra_jax.serving.client import PolicyClient, PolicyServerError, packb, unpackb
from agra_jax.serving.served_policy import ServedPolicy
from tests.helpers import demo_policy
from tests.serving.shared import LIMITS, example, in_process, running, served_policy


@pytest.fixture(scope="module")
def served(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    with running(served_policy(demo_checkpoint)) as server:
        yield policy, server, PolicyClient("127.0.0.1", server.port, timeout=300)


def test_codec_round_trip():
    x = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(3), "c": ["x", 1]}
    y = unpackb(packb(x))
    np.testing.assert_array_equal(y["a"], x["a"])
    assert y["a"].dtype == np.float32 and y["b"] == 3 and y["c"] == ["x", 1]
    with pytest.raises(TypeError, match="dtype"):
        packb({"a": np.asarray(["s"], object)})
    str_keys = msgpack.packb({"__ndarray__": True, "data": b"\x00\x00\x80?", "dtype": "<f4", "shape": [1]})
    assert unpackb(str_keys).tolist() == [1.0]  # the layout with str keys reads too
    with pytest.raises(ValueError, match="more than 5 array elements"):
        unpackb(packb([np.zeros(3), np.zeros(3)]), max_elements=5)


def test_round_trip_matches_policy(served):
    policy, server, client = served
    assert client.health() == {"ok": True}
    meta = client.metadata()
    assert meta["image_size"] == list(policy.image_size) and meta["action_horizon"] == policy.cfg.action.action_horizon
    assert meta["batch_sizes"] == [1, 2, 4] and meta["limits"]["max_batch"] == 4
    req, batch, emb = example(policy)
    out = client.infer(req, seed=7)
    k = policy.cfg.action.action_horizon
    assert out["actions"].shape == (k, emb.action_dim) and out["actions"].dtype == np.float32
    assert out["embodiment"] == emb.name and out["server_latency_ms"] > 0 and out["server_timing"]["infer_ms"] > 0
    want = in_process(policy, batch, 7)[0, :, : emb.action_dim]
    np.testing.assert_allclose(out["actions"], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(client.infer(req, seed=7)["actions"], out["actions"])  # reproducible


def test_batches_are_padded_to_a_compiled_size(served):
    policy, server, client = served
    for b in (2, 3):  # 3 rows run on the compiled size 4
        req, batch, emb = example(policy, b)
        out = client.infer(req, seed=5)["actions"]
        assert out.shape == (b, policy.cfg.action.action_horizon, emb.action_dim)
        rng = np.random.default_rng(5)  # the server's noise for the b rows; each row alone at batch 1 (compiled)
        a_noise = rng.standard_normal(policy.action_noise_shape(b)).astype(np.float32)
        v_noise = rng.standard_normal(policy.video_noise_shape(b)).astype(np.float32)
        for i in range(b):
            row = {k: v[i : i + 1] for k, v in batch.items()}
            want = policy.sample_actions(row, action_noise=a_noise[i : i + 1], video_noise=v_noise[i : i + 1])
            np.testing.assert_allclose(out[i], want[0, :, : emb.action_dim], rtol=1e-4, atol=1e-5)


def test_nothing_compiles_while_serving(served):
    policy, server, client = served
    traced, recording = [], threading.Event()
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, _secs, **_kw: traced.append(name) if recording.is_set() and "trace" in name else None
    )
    recording.set()
    try:
        for b in (None, 1, 2, 3, 4):
            req, _, _ = example(policy, b, seed=b or 0)
            client.infer(req, seed=1)
            by_id = {k: v for k, v in req.items() if k != "instruction"}
            client.infer({**by_id, "instruction_id": np.zeros(b or (), np.int64)}, seed=1)
    finally:
        recording.clear()
    assert traced == [], f"requests compiled: {traced}"


def _expect(client, body: bytes, status: int, fragment: str) -> None:
    with pytest.raises(PolicyServerError) as err:
        client.infer_raw(body)
    assert err.value.status == status and fragment in str(err.value), (status, fragment, str(err.value))


def test_malformed_and_heavy_requests_are_refused_and_server_survives(served):
    policy, server, client = served
    req, _, emb = example(policy)
    array = {"__ndarray__": True, "data": b"12", "dtype": "|u1", "shape": [9]}
    cases = {
        "not msgpack": (b"\xc1\xc1 garbage", 400, "msgpack"),
        "not a map": (packb([1, 2, 3]), 400, "map"),
        "unknown key": (packb({**req, "foo": 1}), 400, "unknown request keys"),
        "float image": (packb({**req, "image": req["image"].astype(np.float32)}), 400, "uint8"),
        "image shape": (packb({**req, "image": req["image"][..., :2]}), 400, "[H, W, 3]"),
        "state dtype": (packb({**req, "state": req["state"].astype(np.int32)}), 400, "float32"),
        "state wider": (packb({**req, "state": np.zeros(emb.state_dim + 1, np.float32)}), 400, "'state' must be ["),
        "state narrower": (packb({**req, "state": np.zeros(emb.state_dim - 1, np.float32)}), 400, "'state' must be"),
        "state NaN": (packb({**req, "state": np.full(emb.state_dim, np.nan, np.float32)}), 400, "NaN"),
        "embodiment": (packb({**req, "embodiment": "mars_rover"}), 400, "unknown embodiment"),
        "no instruction": (packb({k: v for k, v in req.items() if k != "instruction"}), 400, "instruction"),
        "corrupt array": (packb({**req, "image": array}), 400, "does not match"),
        "batch": (packb({**req, "image": np.zeros((200_000, 1, 1, 3), np.uint8)}), 413, "exceeds --max_batch=4"),
        "elements": (packb({**req, "image": np.zeros((600, 600, 3), np.uint8)}), 413, "array elements"),
        "bytes": (b"\x00" * (LIMITS.max_bytes + 1), 413, "exceeds --max_bytes"),
    }
    for body, status, fragment in cases.values():
        _expect(client, body, status, fragment)
    assert f"must be [{emb.state_dim}]" in _message(client, cases["state wider"][0])  # the check and message agree
    for method, body in (("GET", None), ("POST", packb(req))):
        with pytest.raises(PolicyServerError) as err:
            client._request(method, "/nope", body)
        assert err.value.status == 404
    assert client.infer(req, seed=1)["actions"].shape[-1] == emb.action_dim  # still serving


def _message(client, body: bytes) -> str:
    try:
        client.infer_raw(body)
    except PolicyServerError as err:
        return str(err)
    raise AssertionError("accepted")


def test_non_finite_actions_are_server_errors(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    req, _, emb = example(policy)
    nan_weights = copy.copy(policy)  # shares the compiled sampler
    nan = lambda x: jax.device_put(np.full(x.shape, np.nan, x.dtype), x.sharding)  # noqa: E731 -- no compile
    nan_weights.params = jax.tree.map(nan, policy.params)
    inf_scale = copy.copy(policy)
    inf = lambda e: dataclasses.replace(e, action_scale=np.full_like(e.action_scale, np.inf))  # noqa: E731
    inf_scale.embodiments = {i: inf(e) for i, e in policy.embodiments.items()}
    for bad, fragment in ((nan_weights, "non-finite normalised action values"), (inf_scale, "un-normalising")):
        with running(ServedPolicy(bad, LIMITS)) as server:
            client = PolicyClient("127.0.0.1", server.port, timeout=120)
            _expect(client, packb(req), 500, fragment)
            assert emb.name in _message(client, packb(req))


def test_api_key(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    req, _, _ = example(policy)
    with running(served_policy(demo_checkpoint), api_key="s3cret") as server:
        assert PolicyClient("127.0.0.1", server.port).health() == {"ok": True}  # health needs no key
        for key in (None, "wrong"):
            with pytest.raises(PolicyServerError, match="Api-Key") as err:
                PolicyClient("127.0.0.1", server.port, api_key=key).infer(req)
            assert err.value.status == 401
        assert PolicyClient("127.0.0.1", server.port, api_key="s3cret").infer(req)["actions"].ndim == 2


def _read_all(sock: socket.socket) -> bytes:
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
    return data


def test_connection_pool_and_read_timeouts(demo_checkpoint):
    with running(served_policy(demo_checkpoint, workers=1, max_connections=1, read_timeout=1.0)) as server:
        client = PolicyClient("127.0.0.1", server.port, timeout=30)
        idle = socket.create_connection(("127.0.0.1", server.port), timeout=30)
        time.sleep(0.3)  # accepted: it holds the only connection slot
        with pytest.raises(PolicyServerError, match="server busy") as err:
            client.health()
        assert err.value.status == 503
        t0 = time.monotonic()
        assert _read_all(idle) == b"" and time.monotonic() - t0 < 5  # closed after read_timeout of silence
        idle.close()
        for _ in range(40):  # one connection per request, reconnecting at once: never refused by its own last one
            assert client.health() == {"ok": True}
        with socket.create_connection(("127.0.0.1", server.port), timeout=30) as slow:  # a body that stalls
            slow.sendall(b"POST /infer HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n" + b"\x80" * 10)
            reply = _read_all(slow)
        assert reply.startswith(b"HTTP/1.1 408") and b"--read_timeout=1 s" in reply
        assert client.health() == {"ok": True}


def test_bounded_serve(demo_checkpoint):
    server = make_server(served_policy(demo_checkpoint), "http", "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve, kwargs={"max_requests": 2}, daemon=True)
    thread.start()
    client = PolicyClient("127.0.0.1", server.port, timeout=30)
    assert client.health()["ok"] and client.metadata()["state_dim"] > 0
    thread.join(timeout=10)
    assert not thread.is_alive() and server.requests == 2
    server.server_close()


def test_embodiment_ids_are_unique_across_sources():
    src = lambda name, **kw: {"name": name, "format": "lerobot", "path": f"/data/{name}", **kw}  # noqa: E731
    DataConfig.from_any({"sources": [src("a"), src("b")]})  # positions 0 and 1
    for sources in ([src("a"), src("b", embodiment_id=0)], [src("a", embodiment_id=3), src("b", embodiment_id=3)]):
        with pytest.raises(ConfigError, match=r"sources\[1\]\.embodiment_id: sources 'a' and 'b' share"):
            DataConfig.from_any({"sources": sources})
