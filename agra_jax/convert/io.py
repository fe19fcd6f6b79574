"""Reading PyTorch state dicts safely: safetensors (file, directory, sharded index) or
``torch.load(weights_only=True)`` with exactly :data:`SAFE_GLOBALS` allowed. Values come back as numpy arrays
(bf16 stays bf16 via ml_dtypes)."""

from __future__ import annotations

import io
import json
import os
import pickle
from collections.abc import Mapping

import ml_dtypes
import numpy as np
from safetensors.flax import load_file as load_flax
from safetensors.numpy import load_file

StateDict = dict[str, np.ndarray]

_TORCH_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt")
# The only non-tensor type torch.load may build from a weights file: NVIDIA's released Cosmos .pt files hold
# Transformer-Engine ``_extra_state`` blobs as io.BytesIO (their loaders use weights_only=False for it).
SAFE_GLOBALS = (io.BytesIO,)


def _torch_to_numpy(tensor) -> np.ndarray:
    import torch  # optional: only needed for .pt files

    tensor = tensor.detach().cpu()
    if tensor.dtype == torch.bfloat16:
        return tensor.view(torch.int16).numpy().view(ml_dtypes.bfloat16)
    return tensor.numpy()


def _read_safetensors(path: str) -> StateDict:
    try:
        return dict(load_file(path))
    except Exception as err:  # bf16 files: numpy backend cannot always decode, fall back to flax
        try:
            return {k: np.asarray(v) for k, v in load_flax(path).items()}
        except Exception:
            raise ValueError(f"could not read safetensors file {path}: {err}") from err


def _read_torch(path: str) -> StateDict:
    """A torch file's tensors, loaded with ``weights_only=True`` and exactly :data:`SAFE_GLOBALS` allowed.

    Transformer-Engine ``*._extra_state`` entries (FP8 metadata, not parameters) are dropped; any other
    non-tensor entry is an error naming it. Prefixes (``net.``) and buffers are the key maps' business."""
    try:
        import torch  # optional: only needed for .pt files
    except ImportError as err:
        raise ImportError(f"reading {path} needs torch; convert it to safetensors or install torch") from err
    try:
        with torch.serialization.safe_globals(list(SAFE_GLOBALS)):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise ValueError(
            f"{path}: torch.load(weights_only=True) refused it (only tensors, containers and "
            f"{[g.__name__ for g in SAFE_GLOBALS]} are allowed; never weights_only=False): {str(err)[-400:]}"
        ) from err
    for key in ("state_dict", "model", "module", "ema"):
        if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
            break
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path}: expected a state dict (mapping of name -> tensor), got {type(obj).__name__}")
    out: StateDict = {}
    for name, value in obj.items():
        if isinstance(value, torch.Tensor):
            out[name] = _torch_to_numpy(value)
        elif not name.endswith("_extra_state"):
            raise ValueError(f"{path}: entry {name!r} is a {type(value).__name__}, not a tensor")
    return out


def read_state_dict(path: str, weights_name: str | None = None) -> StateDict:
    """Read every tensor under ``path``.

    ``path`` may be a ``.safetensors`` file, a torch file (``.pt/.pth/.bin``, loaded with
    ``weights_only=True``), or a directory holding safetensors shards (with or without a
    ``*.safetensors.index.json``). ``weights_name`` restricts a directory to the files of one stem when it has any.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"weights not found: {path}")
    if os.path.isdir(path):
        files = sorted(f for f in os.listdir(path) if f.endswith(".safetensors"))
        if weights_name is not None and any(f.startswith(weights_name) for f in files):
            files = [f for f in files if f.startswith(weights_name)]
        index = [f for f in os.listdir(path) if f.endswith(".safetensors.index.json")]
        if index:
            with open(os.path.join(path, index[0])) as fh:
                files = sorted(set(json.load(fh)["weight_map"].values()))
        if not files:
            torch_files = sorted(f for f in os.listdir(path) if f.endswith(_TORCH_SUFFIXES))
            if len(torch_files) == 1:
                return _read_torch(os.path.join(path, torch_files[0]))
            raise FileNotFoundError(f"no safetensors weights in directory {path}")
        out: StateDict = {}
        for name in files:
            shard = _read_safetensors(os.path.join(path, name))
            clash = set(shard) & set(out)
            if clash:
                raise ValueError(f"{path}: key {sorted(clash)[0]!r} appears in more than one shard")
            out.update(shard)
        return out
    if path.endswith(".safetensors"):
        return _read_safetensors(path)
    if path.endswith(_TORCH_SUFFIXES):
        return _read_torch(path)
    raise ValueError(f"{path}: unknown weights format (expected .safetensors, .pt/.pth/.bin or a directory)")


def read_config(path: str) -> dict:
    """``config.json`` beside or inside ``path`` ({} when absent)."""
    directory = path if os.path.isdir(path) else os.path.dirname(path)
    candidate = os.path.join(directory, "config.json")
    if os.path.exists(candidate):
        with open(candidate) as fh:
            return json.load(fh)
    return {}
