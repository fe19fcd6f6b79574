"""Per-row embodiments (issue 33, item 6): the server takes the policy's own example observation (an integer
``embodiment_id`` per row) on both protocols, and one name or id for every row; rows of one action width come back
as one ``[B, K, Da]`` array, rows of different widths as one ``[K, Da_i]`` array per row -- as
``Policy.sample_actions`` gives them."""

import copy
import dataclasses

import numpy as np
import pytest
from websockets.sync.client import connect

from agra_jax.serving.client import PolicyClient, packb, unpackb
from agra_jax.serving.limits import RequestError
from agra_jax.serving.served_policy import ServedPolicy
from tests.helpers import demo_policy
from tests.serving.shared import LIMITS, in_process, running, served_policy


@pytest.fixture(scope="module")
def policy(demo_checkpoint):
    return demo_policy(demo_checkpoint)


@pytest.fixture(scope="module")
def two_widths(policy):
    """The demo policy with a second embodiment (id 1) of a narrower action (2 of 3 dims) and state (3 of 4)."""
    mixed = copy.copy(policy)  # shares the compiled sampler
    first = policy.embodiments[0]
    narrow = dataclasses.replace(
        first, name="narrow", embodiment_id=1, state_dim=3, action_dim=2,
        state_offset=first.state_offset[:3], state_scale=first.state_scale[:3], state_clip=first.state_clip[:3],
        action_offset=first.action_offset[:2] + 1.0, action_scale=first.action_scale[:2] * 2.0,
    )  # fmt: skip
    mixed.embodiments = {0: first, 1: narrow}
    return mixed


def test_the_policy_example_over_http_and_openpi(policy, demo_checkpoint):
    obs = policy.example_observation(2)
    assert obs["embodiment_id"].shape == (2,)  # one id per row
    emb = policy.embodiments[int(obs["embodiment_id"][0])]
    want = in_process(policy, obs, 3)[..., : emb.action_dim]
    served = served_policy(demo_checkpoint)
    with running(served) as server:
        out = PolicyClient("127.0.0.1", server.port, timeout=300).infer(obs, seed=3)
    assert out["actions"].shape == want.shape and out["embodiment"] == [emb.name, emb.name]
    np.testing.assert_allclose(out["actions"], want, rtol=1e-5, atol=1e-6)
    with running(served, "openpi") as server, connect(f"ws://127.0.0.1:{server.port}", max_size=None) as ws:
        unpackb(ws.recv())  # the metadata comes first
        ws.send(packb({**obs, "seed": 3}))
        reply = ws.recv()
    assert not isinstance(reply, str), reply
    np.testing.assert_allclose(unpackb(reply)["actions"], want, rtol=1e-5, atol=1e-6)


def test_one_id_for_all_rows_and_rows_of_two_widths(two_widths):
    served = ServedPolicy(two_widths, LIMITS)
    obs = two_widths.example_observation(2)  # embodiment ids [0, 1], state [2, 4]
    assert obs["embodiment_id"].tolist() == [0, 1]
    full = in_process(two_widths, obs, 5)
    out = served.infer({**obs, "seed": 5})
    assert isinstance(out["actions"], list) and out["embodiment"] == [two_widths.embodiments[0].name, "narrow"]
    assert [a.shape for a in out["actions"]] == [(full.shape[1], 3), (full.shape[1], 2)]
    for row, (actions, width) in enumerate(zip(out["actions"], (3, 2), strict=True)):
        np.testing.assert_allclose(actions, full[row, :, :width], rtol=1e-5, atol=1e-6)

    names = {k: v for k, v in obs.items() if k != "embodiment_id"} | {"embodiment": ["narrow", "narrow"], "seed": 5}
    names["state"] = obs["state"][:, :3]  # the rows' own width also reads
    out = served.infer(names)
    assert out["actions"].shape == (2, full.shape[1], 2) and out["embodiment"] == ["narrow", "narrow"]

    one = {**obs, "embodiment_id": 1, "seed": 5}  # a scalar: every row
    assert served.infer(one)["actions"].shape == (2, full.shape[1], 2) and served.infer(one)["embodiment"] == "narrow"
    with pytest.raises(RequestError, match="per row must hold 2"):
        served.infer({**obs, "embodiment_id": np.asarray([0, 1, 1], np.int32)})
    with pytest.raises(RequestError, match="unknown embodiment 7"):
        served.infer({**obs, "embodiment_id": np.asarray([0, 7], np.int32)})
