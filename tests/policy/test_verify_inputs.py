"""A deployed policy is the trained one (issue 24, item 6): load_policy, eval, serve and the export verify the
VAE and text-cache files a checkpoint recorded, and fail naming the file that changed."""

from __future__ import annotations

import json
import logging
import os
import shutil

import numpy as np
import pytest

from agra_jax.config.errors import InputChangedError
from agra_jax.config.saved import saved_config
from agra_jax.data.hashed_text import hashed_text_table
from agra_jax.data.text import save_text_cache
from agra_jax.demo import MICRO_VAE
from agra_jax.policy import load_policy
from agra_jax.training.fingerprints import run_fingerprints


def _metadata(step: str, item: str) -> str:
    return os.path.join(step, item, "metadata")


@pytest.fixture
def trained(demo_checkpoint, tmp_path):
    """The demo checkpoint, as if trained with a VAE copy and a text cache under ``tmp_path`` (both fingerprinted)."""
    step = str(tmp_path / "ckpt" / "4")
    shutil.copytree(os.path.join(demo_checkpoint, "checkpoints", "4"), step, ignore=shutil.ignore_patterns("state"))
    vae = str(tmp_path / "vae")
    shutil.copytree(MICRO_VAE, vae)
    config = json.load(open(_metadata(step, "config")))
    assets = json.load(open(_metadata(step, "stats")))
    text = config["text"]
    rows = hashed_text_table(assets["instructions"], text["max_tokens"], text["dim"])[::-1].copy()  # not "hashed"
    save_text_cache(str(tmp_path / "text"), assets["instructions"], rows, dtype="float32")
    config["init"]["vae"], text["kind"], text["path"] = vae, "cache", str(tmp_path / "text")
    assets["fingerprints"] = run_fingerprints(saved_config(config), demo_checkpoint, target=False)
    json.dump(config, open(_metadata(step, "config"), "w"))
    json.dump(assets, open(_metadata(step, "stats"), "w"))
    return step, vae, str(tmp_path / "text"), rows


def _perturb_safetensors(path: str) -> None:
    from safetensors.numpy import load_file, save_file

    tensors = load_file(path)
    name = sorted(tensors)[0]
    tensors[name] = tensors[name] + 1e-3
    save_file(tensors, path)


def test_unchanged_inputs_load_and_the_cache_is_used(trained):
    step, _, _, rows = trained
    policy = load_policy(step)
    np.testing.assert_array_equal(np.asarray(policy.text_table), rows)


def test_changed_vae_fails_in_policy_eval_serve_and_export(trained, tmp_path):
    from agra_jax import eval as eval_cli
    from agra_jax import serve
    from agra_jax.convert.__main__ import main as convert

    step, vae, _, _ = trained
    _perturb_safetensors(os.path.join(vae, "diffusion_pytorch_model.safetensors"))
    changed = rf"init.vae: {vae}/diffusion_pytorch_model.safetensors changed"
    with pytest.raises(InputChangedError, match=changed):
        load_policy(step)
    with pytest.raises(InputChangedError, match=changed):
        eval_cli.main([f"--checkpoint={step}", f"--out={tmp_path / 'eval'}"])
    with pytest.raises(InputChangedError, match=changed):
        serve.main([f"--checkpoint={step}", "--port=0", "--max_batch=1"])
    with pytest.raises(InputChangedError, match=changed):
        convert(["to-torch", f"--checkpoint={step}", f"--out={tmp_path / 'out'}"])
    assert not os.path.exists(tmp_path / "out")


def test_changed_or_missing_text_cache_fails(trained):
    step, _, text, rows = trained
    save_text_cache(text, json.load(open(os.path.join(text, "instructions.json"))), rows + 1.0, dtype="float32")
    with pytest.raises(InputChangedError, match=rf"text.path: {text}/embeddings.npy changed"):
        load_policy(step)
    shutil.rmtree(text)
    with pytest.raises(InputChangedError, match=rf"text.path: {text} not found"):
        load_policy(step)


def test_checkpoint_without_fingerprints_loads_with_a_warning(trained, caplog):
    step = trained[0]
    assets = json.load(open(_metadata(step, "stats")))
    del assets["fingerprints"]
    json.dump(assets, open(_metadata(step, "stats"), "w"))
    with caplog.at_level(logging.WARNING, logger="agra_jax.train"):
        load_policy(step)
    assert "records no input fingerprints" in caplog.text
