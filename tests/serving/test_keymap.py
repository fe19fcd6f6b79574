"""The openpi observation-key map: presets, JSON maps, flattening, dropped cameras, DROID's concatenated
state, ALOHA's CHW images, defaults, and clear errors for unknown keys and bad maps (no policy needed)."""

import json

import numpy as np
import pytest

from agra_jax.serving.keymap import PRESETS, ObsMap
from agra_jax.serving.limits import RequestError

IMAGE = np.zeros((8, 10, 3), np.uint8)


def test_presets_translate_the_openpi_example_clients():
    libero = ObsMap.load("libero").apply(
        {"observation/image": IMAGE, "observation/wrist_image": IMAGE, "observation/state": np.ones(8), "prompt": "go"}
    )
    assert sorted(libero) == ["image", "instruction", "state"] and libero["instruction"] == "go"
    droid = ObsMap.load("droid", embodiment="franka").apply(
        {
            "observation/exterior_image_1_left": IMAGE,
            "observation/wrist_image_left": IMAGE,
            "observation/joint_position": np.arange(7.0),
            "observation/gripper_position": np.asarray([9.0]),
            "prompt": "pick",
        }
    )
    np.testing.assert_array_equal(droid["state"], [0, 1, 2, 3, 4, 5, 6, 9])  # joints, then gripper
    assert droid["embodiment"] == "franka"
    chw = np.arange(3 * 8 * 10, dtype=np.uint8).reshape(3, 8, 10)
    aloha = ObsMap.load("aloha", default_instruction="transfer the cube").apply(
        {"state": np.zeros(14), "images": {"cam_high": chw, "cam_left_wrist": chw}}
    )
    np.testing.assert_array_equal(aloha["image"], np.moveaxis(chw, 0, -1))
    assert aloha["instruction"] == "transfer the cube" and sorted(aloha) == ["image", "instruction", "state"]
    assert ObsMap.load(None).apply({"image": IMAGE, "seed": 3}) == {"image": IMAGE, "seed": 3}


def test_unknown_keys_and_bad_values_are_refused():
    libero = ObsMap.load("libero")
    with pytest.raises(RequestError, match=r"unknown observation keys \['observation/depth'\].*'libero' accepts"):
        libero.apply({"observation/image": IMAGE, "observation/depth": IMAGE})
    with pytest.raises(RequestError, match=r"expects a \[3, H, W\] \(chw\) image, got \[8, 10, 3\]"):
        ObsMap.load("aloha").apply({"images": {"cam_high": IMAGE}})
    with pytest.raises(RequestError, match="must all be float arrays"):
        ObsMap.load("droid").apply({"observation/joint_position": np.zeros(7), "observation/gripper_position": "x"})
    with pytest.raises(RequestError, match="mismatched shapes"):
        ObsMap.load("droid").apply(
            {"observation/joint_position": np.zeros((2, 7)), "observation/gripper_position": np.zeros(1)}
        )
    with pytest.raises(RequestError, match="msgpack map"):
        libero.apply([1, 2])


def test_json_maps_and_their_errors(tmp_path):
    spec = {"keys": {"obs/rgb": "image", "obs/q": "state", "task": "instruction"}, "embodiment": 1}
    path = tmp_path / "map.json"
    path.write_text(json.dumps(spec))
    for m in (ObsMap.load(json.dumps(spec)), ObsMap.load(str(path))):
        assert m.apply({"obs": {"rgb": IMAGE, "q": np.zeros(2)}, "task": "t"})["embodiment"] == 1
    assert (
        ObsMap.load(str(path)).name == str(path)
        and ObsMap.load("libero").describe()["keys"] == PRESETS["libero"]["keys"]
    )
    bad = {
        "nope": "not a preset",
        '{"keys": {"a": "pixels"}}': "targets {'a': 'pixels'} not in",
        '{"keys": {"a": "image", "b": "image"}}': "more than one key maps to 'image'",
        '{"keys": {}, "layout": "chw"}': "fields",
        '{"image_layout": "chw"}': "fields",
        '{"keys": {}, "image_layout": "nchw"}': "image_layout 'nchw'",
    }
    for text, fragment in bad.items():
        with pytest.raises(ValueError, match=fragment.replace("{", r"\{").replace("}", r"\}")):
            ObsMap.load(text)
