"""``--protocol=openpi`` driven by the released openpi-client (0.1.2; .ci/run installs it with --no-deps):
``WebsocketClientPolicy`` metadata and ``infer``, ``ActionChunkBroker`` stepping through a chunk inside the
``runtime`` loop, the LIBERO and ALOHA layouts, malformed observations answered with an error frame on a
connection that stays usable, oversized frames, the API key, the connection cap and the idle timeout; the
actions equal to an in-process ``load_policy`` call with the same seed."""

import socket
import threading
import time
import urllib.request

import numpy as np
import pytest

from tests.helpers import demo_policy
from tests.serving.shared import example, in_process, running, served_policy

pytest.importorskip("openpi_client", reason="openpi-client not installed (.ci/run installs it with --no-deps)")
from openpi_client import action_chunk_broker, websocket_client_policy  # noqa: E402
from openpi_client.runtime import environment, runtime  # noqa: E402
from openpi_client.runtime.agents import policy_agent  # noqa: E402
from websockets.exceptions import ConnectionClosed, InvalidStatus  # noqa: E402

from agra_jax.serve import main as serve_main  # noqa: E402
from agra_jax.serve import make_server  # noqa: E402
from agra_jax.serving.keymap import ObsMap  # noqa: E402

# openpi-client 0.1.2 calls websockets' connect() outside a context manager (deprecated in websockets 14+)
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


def _client(server, **kw):
    return websocket_client_policy.WebsocketClientPolicy("127.0.0.1", server.port, **kw)


def _libero(req: dict) -> dict:
    """The dict openpi's LIBERO runner sends (float64 state, a wrist camera the policy does not use)."""
    return {
        "observation/image": req["image"],
        "observation/wrist_image": req["image"][::-1],
        "observation/state": req["state"].astype(np.float64),
        "prompt": req["instruction"],
    }


def _stream(policy, batch: dict, seed: int, n: int) -> list[np.ndarray]:
    """The first ``n`` chunks of a server started with ``--seed=seed`` (one noise stream, batch 1)."""
    rng, out = np.random.default_rng(seed), []
    for _ in range(n):
        a = rng.standard_normal(policy.action_noise_shape(1)).astype(np.float32)
        v = rng.standard_normal(policy.video_noise_shape(1)).astype(np.float32)
        out.append(policy.sample_actions(batch, action_noise=a, video_noise=v)[0])
    return out


def test_metadata_and_infer_equal_in_process(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    obs = policy.example_observation(1, seed=2)  # the policy's own keys, unbatched
    obs = {"image": obs["image"][0], "state": obs["state"][0], "instruction": obs["instruction"][0],
           "embodiment_id": obs["embodiment_id"][0]}  # fmt: skip
    emb = policy.embodiments[int(obs["embodiment_id"])]
    with running(served_policy(demo_checkpoint), "openpi", obs_map=ObsMap()) as server:
        client = _client(server)
        meta = client.get_server_metadata()
        assert meta["protocol"] == "openpi" and meta["action_horizon"] == policy.cfg.action.action_horizon
        assert meta["embodiments"][emb.name]["action_dim"] == emb.action_dim
        assert meta["observation_map"]["name"] == "policy keys" and meta["observation_map"]["keys"] is None
        out = client.infer({**obs, "seed": np.int64(7)})
        assert set(out) == {"actions", "server_timing"} and out["server_timing"]["infer_ms"] > 0
        assert out["actions"].dtype == np.float32
        batch = {k: (np.asarray(v)[None] if k != "instruction" else [v]) for k, v in obs.items()}
        want = in_process(policy, batch, 7)[0, :, : emb.action_dim]
        np.testing.assert_allclose(out["actions"], want, rtol=1e-5, atol=1e-6)
        assert "prev_total_ms" in client.infer({**obs, "seed": 7})["server_timing"]


class _Env(environment.Environment):
    """Episodes of ``steps`` steps that always show the same LIBERO observation; records the actions."""

    def __init__(self, obs: dict, steps: int):
        self.obs, self.steps, self.actions, self.start = obs, steps, [], 0

    def reset(self) -> None:
        self.start = len(self.actions)

    def is_episode_complete(self) -> bool:
        return len(self.actions) - self.start >= self.steps

    def get_observation(self) -> dict:
        return self.obs

    def apply_action(self, action: dict) -> None:
        self.actions.append(action["actions"])


def test_libero_layout_chunk_broker_and_runtime(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    req, batch, emb = example(policy, seed=3)
    big = np.kron(req["image"], np.ones((2, 2, 1), np.uint8))  # another resolution: resized by the policy
    req, batch = {**req, "image": big}, {**batch, "image": big[None]}
    k = policy.cfg.action.action_horizon
    chunks = [c[:, : emb.action_dim] for c in _stream(policy, batch, seed=3, n=2)]
    with running(served_policy(demo_checkpoint, seed=3), "openpi", obs_map=ObsMap.load("libero")) as server:
        broker = action_chunk_broker.ActionChunkBroker(_client(server), action_horizon=k)
        steps = [broker.infer(_libero(req))["actions"] for _ in range(k + 1)]  # the (k+1)-th starts chunk 2
        np.testing.assert_allclose(np.stack(steps[:k]), chunks[0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(steps[k], chunks[1][0], rtol=1e-5, atol=1e-6)
        env = _Env(_libero(req), steps=k + 3)
        agent = policy_agent.PolicyAgent(action_chunk_broker.ActionChunkBroker(_client(server), action_horizon=k))
        runtime.Runtime(env, agent, subscribers=[], num_episodes=2).run()
        assert len(env.actions) == 2 * (k + 3) and all(a.shape == (emb.action_dim,) for a in env.actions)


def test_aloha_layout_chw_and_default_instruction(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    req, batch, emb = example(policy, seed=4)
    obs_map = ObsMap.load("aloha", default_instruction=req["instruction"])
    aloha = {"state": req["state"], "images": {"cam_high": np.moveaxis(req["image"], -1, 0)}}  # CHW, no prompt
    with running(served_policy(demo_checkpoint, seed=4), "openpi", obs_map=obs_map) as server:
        out = _client(server).infer(aloha)["actions"]
    np.testing.assert_allclose(out, _stream(policy, batch, 4, 1)[0][:, : emb.action_dim], rtol=1e-5, atol=1e-6)


def test_malformed_observations_answered_with_error_frames(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    req, _, emb = example(policy)
    good = _libero(req)
    width = f"(400): 'state' must be [{emb.state_dim}]"
    cases = {
        "state width": ({**good, "observation/state": np.zeros(emb.state_dim + 2)}, width),
        "unknown key": ({**good, "observation/depth": np.zeros(3)}, "unknown observation keys ['observation/depth']"),
        "image dtype": ({**good, "observation/image": req["image"].astype(np.float32)}, "must be uint8"),
        "batch cap": ({**good, "observation/image": np.zeros((200_000, 1, 1, 3), np.uint8)}, "TooLarge (413)"),
        "no prompt": ({k: v for k, v in good.items() if k != "prompt"}, "--default_instruction"),
    }  # fmt: skip
    with running(served_policy(demo_checkpoint), "openpi", obs_map=ObsMap.load("libero")) as server:
        client = _client(server)
        for obs, fragment in cases.values():
            with pytest.raises(RuntimeError, match="Error in inference server") as err:
                client.infer(obs)
            assert fragment in str(err.value), (fragment, str(err.value))
            assert client.infer(good)["actions"].shape[-1] == emb.action_dim  # the same connection still works
        client._ws.send("not a binary frame")
        assert "expected a binary msgpack frame" in client._ws.recv()
        with pytest.raises(ConnectionClosed, match="1009"):  # over --max_bytes: closed with the reason
            client.infer({**good, "observation/image": np.zeros((1024, 1024, 3), np.uint8)})
        assert _client(server).infer(good)["actions"].shape[-1] == emb.action_dim  # a new connection works


def test_api_key_health_connection_cap_and_idle_timeout(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    req, _, _ = example(policy)
    served = served_policy(demo_checkpoint, max_connections=1, idle_timeout=1.0)
    with running(served, "openpi", obs_map=ObsMap.load("libero"), api_key="s3cret") as server:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=30) as resp:
            assert resp.read() == b"OK\n"
        for key in (None, "wrong"):
            with pytest.raises(InvalidStatus, match="401"):
                _client(server, api_key=key)
        client = _client(server, api_key="s3cret")
        assert client.infer(_libero(req))["actions"].ndim == 2
        with pytest.raises(ConnectionClosed, match="1013.*server busy"):  # --max_connections=1
            _client(server, api_key="s3cret")
        with pytest.raises(ConnectionClosed):  # the server closes it after 1 s of silence
            client._ws.recv(timeout=10)
        assert client._ws.close_code == 1000 and "idle_timeout" in client._ws.close_reason
        assert _client(server, api_key="s3cret").infer(_libero(req))["actions"].ndim == 2


def test_cli_serves_a_libero_client(demo_checkpoint):
    with socket.socket() as s:  # a free port for the CLI
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = [f"--checkpoint={demo_checkpoint}", "--protocol=openpi", "--obs_map=libero", f"--port={port}"]
    thread = threading.Thread(target=serve_main, args=([*argv, "--max_batch=1", "--max_requests=1"],), daemon=True)
    thread.start()
    policy = demo_policy(demo_checkpoint)
    req, _, emb = example(policy)
    deadline = time.monotonic() + 120
    while True:  # the CLI loads and compiles before it listens
        try:
            client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
            break
        except OSError:
            assert time.monotonic() < deadline and thread.is_alive(), "the CLI did not start listening"
            time.sleep(0.5)
    assert client.get_server_metadata()["batch_sizes"] == [1]
    assert client.infer(_libero(req))["actions"].shape == (policy.cfg.action.action_horizon, emb.action_dim)
    thread.join(timeout=30)
    assert not thread.is_alive(), "--max_requests=1 did not stop the CLI"
    for bad in (["--obs_map=libero"], ["--protocol=openpi", "--obs_map=nope"], ["--max_batch=0"]):
        with pytest.raises(SystemExit):  # an openpi flag with http, an unknown map, a bad limit: usage errors
            serve_main([f"--checkpoint={demo_checkpoint}", *bad])
    with pytest.raises(ValueError, match="--embodiment 'mars_rover' is not the policy's"):
        make_server(served_policy(demo_checkpoint), "openpi", "127.0.0.1", 0, obs_map=ObsMap(embodiment="mars_rover"))
