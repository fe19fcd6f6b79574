"""The policy server: a client round trip on 127.0.0.1 (free port) and malformed requests rejected
with clear errors while the server keeps serving."""

import threading

import numpy as np
import pytest

from agra_jax.serve import make_server
from agra_jax.serve_client import PolicyClient, PolicyServerError, packb, unpackb
from tests.helpers import demo_policy


@pytest.fixture(scope="module")
def served(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    server = make_server(policy, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield policy, server, PolicyClient("127.0.0.1", server.port, timeout=300)
    server.shutdown()
    server.server_close()
    thread.join(timeout=10)


def _request(policy, batch=None):
    obs = policy.example_observation(batch or 1, seed=1)
    emb = policy.embodiments[int(obs["embodiment_id"][0])]
    req = {"image": obs["image"], "state": obs["state"][:, : emb.state_dim], "embodiment": emb.name}
    req["instruction"] = obs["instruction"]
    if batch is None:
        req = {k: (v[0] if isinstance(v, np.ndarray | list) else v) for k, v in req.items()}
    return req, emb


def test_codec_round_trip():
    x = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(3), "c": ["x", 1]}
    y = unpackb(packb(x))
    np.testing.assert_array_equal(y["a"], x["a"])
    assert y["a"].dtype == np.float32 and y["b"] == 3 and y["c"] == ["x", 1]
    with pytest.raises(TypeError, match="dtype"):
        packb({"a": np.asarray(["s"], object)})


def test_round_trip_matches_policy(served):
    policy, server, client = served
    assert client.health() == {"ok": True}
    meta = client.metadata()
    assert meta["image_size"] == list(policy.image_size) and meta["action_horizon"] == policy.cfg.action.action_horizon
    req, emb = _request(policy)
    out = client.infer(req, seed=7)
    k = policy.cfg.action.action_horizon
    assert out["actions"].shape == (k, emb.action_dim) and out["actions"].dtype == np.float32
    assert out["embodiment"] == emb.name and out["server_latency_ms"] > 0
    rng = np.random.default_rng(7)  # the server's noise for seed 7: action noise, then video noise
    a_noise = rng.standard_normal(policy.action_noise_shape(1)).astype(np.float32)
    v_noise = rng.standard_normal(policy.video_noise_shape(1)).astype(np.float32)
    batch = {
        key: (np.asarray(v)[None] if key != "instruction" else [v]) for key, v in req.items() if key != "embodiment"
    }
    batch["embodiment_id"] = np.asarray([emb.embodiment_id])
    want = policy.sample_actions(batch, action_noise=a_noise, video_noise=v_noise)[0, :, : emb.action_dim]
    np.testing.assert_allclose(out["actions"], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(client.infer(req, seed=7)["actions"], out["actions"])  # reproducible


def test_malformed_requests_are_rejected_and_server_survives(served):
    policy, server, client = served
    req, emb = _request(policy)
    cases = {
        "not msgpack": (b"\xc1\xc1 garbage", "msgpack"),
        "not a map": (packb([1, 2, 3]), "map"),
        "unknown key": (packb({**req, "foo": 1}), "unknown request keys"),
        "float image": (packb({**req, "image": req["image"].astype(np.float32)}), "uint8"),
        "image shape": (packb({**req, "image": req["image"][..., :2]}), "[H, W, 3]"),
        "state dtype": (packb({**req, "state": req["state"].astype(np.int32)}), "float32"),
        "state shape": (packb({**req, "state": np.zeros((emb.state_dim + 9,), np.float32)}), "'state' must be"),
        "embodiment": (packb({**req, "embodiment": "mars_rover"}), "unknown embodiment"),
        "no instruction": (packb({k: v for k, v in req.items() if k != "instruction"}), "instruction"),
        "corrupt array": (
            packb({**req, "image": {"__ndarray__": True, "data": b"12", "dtype": "|u1", "shape": [9]}}),
            "does not match",
        ),
    }
    for name, (body, message) in cases.items():
        with pytest.raises(PolicyServerError, match=message.replace("[", r"\[").replace("]", r"\]")) as err:
            client.infer_raw(body)
        assert err.value.status == 400, name
    with pytest.raises(PolicyServerError) as err:
        client._request("GET", "/nope")
    assert err.value.status == 404
    assert client.infer(req, seed=1)["actions"].shape[-1] == emb.action_dim  # still serving


def test_bounded_serve(demo_checkpoint):
    server = make_server(demo_policy(demo_checkpoint), "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve, kwargs={"max_requests": 2}, daemon=True)
    thread.start()
    client = PolicyClient("127.0.0.1", server.port, timeout=30)
    assert client.health()["ok"] and client.metadata()["state_dim"] > 0
    thread.join(timeout=10)
    assert not thread.is_alive() and server.requests == 2
    server.server_close()
