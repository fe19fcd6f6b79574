"""Whole-policy export: the toy-world checkpoint (trained on 8 sharded devices) -> ``DIR/{video_dit,vae,policy}``
-> ``agra_jax.torch_ref.load_policy``. Proves action parity with the JAX policy on the same observation and
noise, video DiT and VAE parity, strict ``from_pretrained`` loads, bit-identical weights back to JAX, bf16 +
NVIDIA-format exports, and clear errors for broken export directories."""

from __future__ import annotations

import json
import os
import shutil

import jax
import numpy as np
import pytest

from tests.helpers import rel_err

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")


FP32 = dict(param_dtype="float32", dtype="float32")


@pytest.fixture(scope="module")
def exported(demo_checkpoint, tmp_path_factory):
    """One restore (one random-VAE init) shared by the JAX policy and both exports."""
    from agra_jax.policy import Policy
    from agra_jax.policy_export import load_checkpoint, write_policy
    from agra_jax.torch_ref.policy import load_policy

    ck = load_checkpoint(demo_checkpoint)
    out = tmp_path_factory.mktemp("policy_export")
    write_policy(ck, str(out / "fp32"))
    write_policy(ck, str(out / "bf16"), dtype="bfloat16", video_format="nvidia")
    # the JAX policy exactly as agra_jax.policy.load_policy assembles it, from the same restored pieces
    jax_policy = Policy(
        ck["cfg"], ck["params"], ck["vae_cfg"], ck["vae_params"], ck["text_table"], ck["assets"], ck["config"]
    )
    return ck, str(out), jax_policy, load_policy(str(out / "fp32"))


def _noise(policy, batch: int, seed: int = 0):
    g = np.random.default_rng(seed)
    return (
        g.standard_normal(policy.action_noise_shape(batch)).astype(np.float32),
        g.standard_normal(policy.video_noise_shape(batch)).astype(np.float32),
    )


def test_checkpoint_was_sharded_and_restores_on_one_device(demo_checkpoint):
    from agra_jax.policy import resolve_checkpoint
    from agra_jax.training.checkpoints import restore_params

    step = resolve_checkpoint(demo_checkpoint)
    with open(os.path.join(step, "params", "_sharding")) as fh:
        shardings = [json.loads(v) for v in json.load(fh).values()]
    devices = {d["id"] for s in shardings for d in np.asarray(s["device_mesh"]["mesh"]).ravel()}
    assert len(devices) == 2  # saved from the fixture's 2-device mesh (of 8 fake devices)
    params, _, _ = restore_params(step)
    assert {len(x.sharding.device_set) for x in jax.tree_util.tree_leaves(params)} == {1}


def test_whole_policy_parity(exported):
    ck, _, jax_policy, torch_policy = exported
    b = 3
    obs = jax_policy.example_observation(b, seed=1)
    assert set(obs["embodiment_id"].tolist()) == set(jax_policy.embodiments)  # every embodiment's statistics
    obs["image"] = np.random.default_rng(2).integers(0, 256, (b, 50, 70, 3), dtype=np.uint8)  # both resize
    action_noise, video_noise = _noise(jax_policy, b)
    ours = torch_policy.sample_actions(obs, action_noise=action_noise, video_noise=video_noise)
    ref = jax_policy.sample_actions(obs, action_noise=action_noise, video_noise=video_noise)
    err = rel_err(ours, ref)
    print(f"\naction rel err (fp32, B={b}): {err:.2e}")
    assert ours.shape == ref.shape == (b, ck["cfg"].action.action_horizon, jax_policy.action_dim)
    assert err <= 1e-4
    assert np.abs(ref).max() > 0.1  # not a trivially small output

    # instruction ids and an unseen instruction (hashed text kind) take the same rows on both sides
    by_id = dict(obs, instruction_id=[jax_policy.instructions.index(s) for s in obs["instruction"]])
    del by_id["instruction"]
    np.testing.assert_array_equal(
        torch_policy.sample_actions(by_id, action_noise=action_noise, video_noise=video_noise), ours
    )
    unseen = dict(obs, instruction=["put the zebra into the teapot"] * b)
    assert unseen["instruction"][0] not in jax_policy.instructions
    err_unseen = rel_err(
        torch_policy.sample_actions(unseen, action_noise=action_noise, video_noise=video_noise),
        jax_policy.sample_actions(unseen, action_noise=action_noise, video_noise=video_noise),
    )
    assert err_unseen <= 1e-4, err_unseen


def test_video_dit_parity(exported):
    """The exported diffusers Cosmos (inside the PyTorch policy) vs the JAX video DiT on the policy's input."""
    from agra_jax.models.video_dit import VideoDiT
    from agra_jax.models.wam import condition_mask, frame_sigma

    ck, _, jax_policy, torch_policy = exported
    cfg, b = ck["cfg"], 2
    obs = jax_policy.example_observation(b, seed=4)
    _, video_noise = _noise(jax_policy, b, seed=5)
    latents = np.concatenate([torch_policy.encode(obs["image"]).numpy(), video_noise], axis=1)
    text = torch_policy.text_rows(obs)
    cond = np.asarray(condition_mask(cfg, b, latents.shape[1]))
    sigma = np.asarray(frame_sigma(cfg, np.ones((b,), np.float32), cond))
    ref = VideoDiT(cfg.video).apply({"params": ck["params"]["video_dit"]}, latents, sigma, text, condition_mask=cond)
    with torch.no_grad():
        args = (torch.from_numpy(np.array(x, np.float32)) for x in (latents, sigma, text, cond))
        ours, _ = torch_policy.model.video_forward(*args)
    err = rel_err(ours.numpy(), ref)
    print(f"\nvideo DiT output rel err: {err:.2e}")
    assert err <= 1e-5


def test_strict_from_pretrained_and_bit_identical_weights(exported):
    from agra_jax.convert import load_torch
    from agra_jax.convert.io import read_state_dict
    from agra_jax.convert.policy_keymap import torch_to_params

    ck, out, _, _ = exported
    fp32 = os.path.join(out, "fp32")
    for cls, sub in ((diffusers.CosmosTransformer3DModel, "video_dit"), (diffusers.AutoencoderKLWan, "vae")):
        _, info = cls.from_pretrained(os.path.join(fp32, sub), output_loading_info=True)
        assert not any(info[k] for k in ("missing_keys", "unexpected_keys", "mismatched_keys")), (sub, info)

    head = read_state_dict(os.path.join(fp32, "policy", "model.safetensors"))
    video = read_state_dict(os.path.join(fp32, "video_dit"))
    state = head | {f"video_dit.{k}": v for k, v in video.items()}
    back = {
        "params": torch_to_params(state, ck["cfg"]),
        "vae": load_torch("wan_vae", os.path.join(fp32, "vae"), **FP32)[1],
    }
    back["vae"] = back["vae"]["params"]
    for name, a, b in (("params", back["params"], ck["params"]), ("vae", back["vae"], ck["vae_params"])):
        la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
        assert [p for p, _ in la] == [p for p, _ in lb], name
        for (path, x), (_, y) in zip(la, lb, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f"{name}{path}")
    table = read_state_dict(os.path.join(fp32, "policy", "text_table.safetensors"))["text_table"]
    np.testing.assert_array_equal(table, ck["text_table"])
    with open(os.path.join(fp32, "policy", "training_config.json")) as fh:
        assert json.load(fh) == ck["config_json"]


def test_bf16_nvidia_export_loads(exported):
    from agra_jax.convert.io import read_state_dict
    from agra_jax.torch_ref.policy import load_policy

    _, out, jax_policy, torch_policy = exported
    bf16 = os.path.join(out, "bf16")
    video = read_state_dict(os.path.join(bf16, "video_dit"))
    assert all(k.startswith("net.") for k in video) and {v.dtype.name for v in video.values()} == {"bfloat16"}
    vae = diffusers.AutoencoderKLWan.from_pretrained(os.path.join(bf16, "vae"), torch_dtype=torch.bfloat16)
    assert next(vae.parameters()).dtype == torch.bfloat16
    policy = load_policy(bf16)
    obs = jax_policy.example_observation(2, seed=6)
    action_noise, video_noise = _noise(jax_policy, 2, seed=6)
    low = policy.sample_actions(obs, action_noise=action_noise, video_noise=video_noise)
    full = torch_policy.sample_actions(obs, action_noise=action_noise, video_noise=video_noise)
    err = rel_err(low, full)
    print(f"\nbf16-weights vs fp32 policy action rel err: {err:.2e}")
    assert 0 < err < 5e-2


def test_broken_export_directories_fail_clearly(exported, tmp_path):
    from agra_jax.torch_ref.policy import load_policy

    _, out, _, _ = exported
    with pytest.raises(FileNotFoundError, match="policy"):
        load_policy(str(tmp_path))
    bad = tmp_path / "bad"
    shutil.copytree(os.path.join(out, "fp32"), bad)
    os.remove(bad / "vae" / "diffusion_pytorch_model.safetensors")
    with pytest.raises(FileNotFoundError, match="diffusion_pytorch_model"):
        load_policy(str(bad))
    shutil.rmtree(bad)
    shutil.copytree(os.path.join(out, "fp32"), bad)
    meta = json.loads((bad / "policy" / "config.json").read_text())
    meta["wam_config"]["action"]["ff_mult"] = 2
    (bad / "policy" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="do not match policy/config.json"):
        load_policy(str(bad))
    meta["format"] = "something/else"
    (bad / "policy" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format"):
        load_policy(str(bad))
