"""Shared by the serve tests (no tests here): the served demo policy (its batch sizes 1, 2, 4 compile once per
session: every ``ServedPolicy`` around the cached policy reuses its jitted sampler) and a running server."""

import contextlib
import dataclasses
import threading

import numpy as np

from agra_jax.serve import make_server
from agra_jax.serving.limits import Limits
from agra_jax.serving.served_policy import ServedPolicy
from tests.helpers import demo_policy

# small enough that the soak's oversized bodies stay cheap (the soak needs 600 KB < max_elements <= max_bytes)
LIMITS = Limits(max_batch=4, max_bytes=2 << 20, max_elements=1 << 20, max_connections=32, read_timeout=20)


def served_policy(checkpoint: str, seed: int = 0, **limits) -> ServedPolicy:
    return ServedPolicy(demo_policy(checkpoint), dataclasses.replace(LIMITS, **limits), seed)


@contextlib.contextmanager
def running(served: ServedPolicy, protocol: str = "http", **kwargs):
    """A server around ``served`` on a free loopback port, answering in a thread while the block runs."""
    server = make_server(served, protocol, "127.0.0.1", 0, **kwargs)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    if protocol == "openpi":
        server.wait_ready()
    try:
        yield server
    finally:
        server.shutdown()
        thread.join(timeout=30)
        server.server_close()
    assert not thread.is_alive(), "the server did not stop"


def in_process(policy, batch: dict, seed: int) -> np.ndarray:
    """``policy.sample_actions`` with the server's noise for ``seed``: action noise, then video noise."""
    b = len(batch["embodiment_id"])
    rng = np.random.default_rng(seed)
    a_noise = rng.standard_normal(policy.action_noise_shape(b)).astype(np.float32)
    v_noise = rng.standard_normal(policy.video_noise_shape(b)).astype(np.float32)
    return policy.sample_actions(batch, action_noise=a_noise, video_noise=v_noise)


def example(policy, batch: int | None = None, seed: int = 1) -> tuple[dict, dict, object]:
    """``(request in the policy's keys, the in-process batch, embodiment)``; ``batch=None``: unbatched."""
    obs = policy.example_observation(batch or 1, seed=seed)
    emb = policy.embodiments[int(obs["embodiment_id"][0])]
    obs["state"] = obs["state"][:, : emb.state_dim]
    req = {"image": obs["image"], "state": obs["state"], "instruction": obs["instruction"], "embodiment": emb.name}
    if batch is None:
        req = {k: (v[0] if isinstance(v, np.ndarray | list) else v) for k, v in req.items()}
    return req, obs, emb
