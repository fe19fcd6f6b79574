"""The openpi protocol's observation-key map: an openpi client's observation dict -> a policy request.

``--obs_map`` is a preset name (``libero``, ``aloha``, ``droid``), a ``.json`` file or an inline JSON object
``{"keys": {"observation/image": "image", "observation/wrist_image": null, "observation/state": "state",
"prompt": "instruction"}, "image_layout": "hwc" | "chw", "embodiment": name | id, "default_instruction": str}``.
Nested dicts are flattened with ``/`` (``{"images": {"cam_high": ...}}`` -> ``images/cam_high``, openpi's
convention). A key mapped to ``null`` is accepted and dropped (a camera the policy does not use); several
keys mapped to ``state`` are concatenated in the map's order (DROID's joint + gripper positions); any other
key is refused. Targets: ``image``, ``state``, ``instruction``, ``instruction_id``, ``embodiment``,
``embodiment_id``, ``seed``. Without a map the policy's own keys are accepted as they are.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import numpy as np

from agra_jax.serving.limits import RequestError
from agra_jax.serving.served_policy import KEYS

_CAMERAS_ALOHA = ("cam_low", "cam_left_wrist", "cam_right_wrist")
PRESETS: dict[str, dict] = {
    # openpi examples/libero/main.py
    "libero": {
        "keys": {
            "observation/image": "image",
            "observation/wrist_image": None,
            "observation/state": "state",
            "prompt": "instruction",
        }
    },
    # openpi examples/aloha_sim and aloha_real: CHW uint8 cameras, the prompt is optional
    "aloha": {
        "keys": {
            "images/cam_high": "image",
            **{f"images/{c}": None for c in _CAMERAS_ALOHA},
            "state": "state",
            "prompt": "instruction",
        },
        "image_layout": "chw",
    },
    # openpi examples/droid/main.py
    "droid": {
        "keys": {
            "observation/exterior_image_1_left": "image",
            "observation/wrist_image_left": None,
            "observation/joint_position": "state",
            "observation/gripper_position": "state",
            "prompt": "instruction",
        }
    },
}
FIELDS = ("keys", "image_layout", "embodiment", "default_instruction")


def _flatten(obs: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in obs.items():
        if not isinstance(key, str):
            raise RequestError(f"observation keys must be strings, got {key!r}")
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}/"))
        else:
            out[prefix + key] = value
    return out


@dataclasses.dataclass(frozen=True)
class ObsMap:
    """``keys``: source key -> target (``None``: drop); ``keys=None``: the policy's own keys."""

    keys: dict[str, str | None] | None = None
    image_layout: str = "hwc"
    embodiment: str | int | None = None
    default_instruction: str | None = None
    name: str = "policy keys"

    def __post_init__(self):
        where = f"observation map {self.name!r}"
        if self.image_layout not in ("hwc", "chw"):
            raise ValueError(f"{where}: image_layout {self.image_layout!r} not in ('hwc', 'chw')")
        if self.keys is not None:
            bad = {k: v for k, v in self.keys.items() if v is not None and v not in KEYS}
            if bad:
                raise ValueError(f"{where}: targets {bad} not in {sorted(KEYS)} or null")
            for target in ("image", "instruction"):
                if list(self.keys.values()).count(target) > 1:
                    raise ValueError(f"{where}: more than one key maps to {target!r}")

    @staticmethod
    def load(spec: str | None, embodiment: str | int | None = None, default_instruction: str | None = None):
        """``spec``: None, a preset name, a JSON file or inline JSON; the flags override the map's fields."""
        if not spec:
            d, name = {}, "policy keys"
        elif spec in PRESETS:
            d, name = PRESETS[spec], spec
        elif spec.lstrip().startswith("{"):
            d, name = json.loads(spec), "inline JSON"
        elif os.path.isfile(spec):
            with open(spec) as fh:
                d, name = json.load(fh), spec
        else:
            raise ValueError(f"--obs_map {spec!r}: not a preset {sorted(PRESETS)}, a JSON file or a JSON object")
        unknown = sorted(set(d) - set(FIELDS))
        if unknown or (d and "keys" not in d) or not isinstance(d.get("keys", {}), dict):
            raise ValueError(f"observation map {name!r}: fields {FIELDS} with 'keys' an object; got {sorted(d)}")
        d = {**d, "name": name}
        if embodiment is not None:
            d["embodiment"] = embodiment
        if default_instruction is not None:
            d["default_instruction"] = default_instruction
        return ObsMap(**d)

    def describe(self) -> dict:
        return {f: getattr(self, f) for f in (*FIELDS, "name")}

    def apply(self, obs) -> dict:
        """An observation dict -> a request in the policy's keys (see the module docstring)."""
        if not isinstance(obs, dict):
            raise RequestError(f"observation must be a msgpack map, got {type(obs).__name__}")
        flat = _flatten(obs)
        if self.keys is None:
            request = dict(flat)
        else:
            unknown = sorted(set(flat) - set(self.keys))
            if unknown:
                raise RequestError(
                    f"unknown observation keys {unknown}; observation map {self.name!r} accepts {sorted(self.keys)}"
                )
            request, states = {}, []
            for key, target in self.keys.items():
                if key not in flat or target is None:
                    continue
                if target == "state":
                    states.append((key, flat[key]))
                else:
                    request[target] = flat[key]
            if states:
                request["state"] = self._state(states)
        if "image" in request and self.image_layout == "chw":
            request["image"] = self._hwc(request["image"])
        if "embodiment" not in request and "embodiment_id" not in request and self.embodiment is not None:
            request["embodiment"] = self.embodiment
        if "instruction" not in request and "instruction_id" not in request and self.default_instruction:
            request["instruction"] = self.default_instruction
        return request

    @staticmethod
    def _state(parts: list[tuple[str, Any]]):
        if len(parts) == 1:
            return parts[0][1]
        arrays = [np.asarray(v) if isinstance(v, np.ndarray | float | list) else v for _, v in parts]
        if not all(isinstance(a, np.ndarray) and a.dtype.kind == "f" and a.ndim in (1, 2) for a in arrays):
            raise RequestError(f"state keys {[k for k, _ in parts]} must all be float arrays [Ds] or [B, Ds]")
        if len({a.ndim for a in arrays}) != 1 or len({a.shape[:-1] for a in arrays}) != 1:
            shapes = {k: list(np.shape(a)) for (k, _), a in zip(parts, arrays, strict=True)}
            raise RequestError(f"state keys to concatenate have mismatched shapes {shapes}")
        return np.concatenate([a.astype(np.float64) for a in arrays], axis=-1)

    def _hwc(self, image):
        if not isinstance(image, np.ndarray) or image.ndim not in (3, 4) or image.shape[-3] != 3:
            shape = list(image.shape) if isinstance(image, np.ndarray) else type(image).__name__
            raise RequestError(f"observation map {self.name!r} expects a [3, H, W] (chw) image, got {shape}")
        return np.moveaxis(image, -3, -1)
