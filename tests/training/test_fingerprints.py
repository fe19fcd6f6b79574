"""Content fingerprints (issue 24, item 6): whole-file sha256 up to 2 MiB, size + safetensors header + first and
last MiB above it (cheap on a 2B-parameter file; an edit confined to the middle of a large file goes unseen)."""

from __future__ import annotations

import os

import numpy as np

from agra_jax.training.fingerprints import CHUNK, changes, file_fingerprint, path_fingerprint


def _write(path, data: bytes) -> str:
    with open(path, "wb") as fh:
        fh.write(data)
    return str(path)


def test_small_files_are_hashed_whole(tmp_path):
    a = file_fingerprint(_write(tmp_path / "a", b"x" * 1000))
    assert a["size"] == 1000
    assert file_fingerprint(_write(tmp_path / "a", b"x" * 499 + b"y" + b"x" * 500)) != a


def test_large_files_hash_ends_and_size(tmp_path):
    data = np.random.default_rng(0).integers(0, 256, 3 * CHUNK + 17, dtype=np.uint8).tobytes()
    path = _write(tmp_path / "big.bin", data)
    base = file_fingerprint(path)
    for at in (10, len(data) - 10):  # first and last MiB
        edited = bytearray(data)
        edited[at] ^= 1
        assert file_fingerprint(_write(path, bytes(edited))) != base, at
    assert file_fingerprint(_write(path, data + b"\0")) != base  # size
    middle = bytearray(data)
    middle[len(data) // 2] ^= 1
    assert file_fingerprint(_write(path, bytes(middle))) == base  # the documented blind spot


def test_safetensors_header_is_hashed(tmp_path):
    from safetensors.numpy import save_file

    big = np.zeros((3 * CHUNK // 4,), np.float32)  # 3 MiB of data after the header
    save_file({"a": big, "b": np.zeros(4, np.float32)}, str(tmp_path / "m.safetensors"))
    base = file_fingerprint(str(tmp_path / "m.safetensors"))
    save_file({"a": big, "c": np.zeros(4, np.float32)}, str(tmp_path / "m.safetensors"))  # a renamed tensor
    assert file_fingerprint(str(tmp_path / "m.safetensors")) != base


def test_directories_and_changes(tmp_path):
    d = tmp_path / "vae"
    d.mkdir()
    _write(d / "config.json", b"{}")
    _write(d / "w.safetensors", b"w" * 64)
    _write(d / ".gitattributes", b"x")  # hidden: not part of the weights
    old = path_fingerprint(str(d))
    assert sorted(old["files"]) == ["config.json", "w.safetensors"] and old["path"] == str(d)
    assert changes({"init.vae": old}, {"init.vae": path_fingerprint(str(d))}) == []
    _write(d / "w.safetensors", b"v" * 64)
    (line,) = changes({"init.vae": old}, {"init.vae": path_fingerprint(str(d))})
    assert line.startswith(f"init.vae: {os.path.join(d, 'w.safetensors')} changed (size 64 -> 64, sha256 ")
    assert path_fingerprint(str(d), ("config.json",))["files"].keys() == {"config.json"}
