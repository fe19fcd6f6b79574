"""Normalisation: stats CLI (config file and explicit flags), per-key modes, inverse transform, JSON round trip."""

import json
import subprocess
import sys

import numpy as np
import pytest

from agra_jax.data.normalize import Normalizer, compute_stats, load_stats, save_stats
from agra_jax.data.synthetic import action_of, state_of, write_lerobot

LENGTHS = [6, 8]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_lerobot(str(tmp_path_factory.mktemp("norm") / "ds"), LENGTHS)


def test_compute_stats_values():
    x = np.random.default_rng(0).normal(size=(500, 3)) * [1, 2, 3] + [0, 5, -5]
    st = compute_stats(x)
    np.testing.assert_allclose(st["min"], x.min(0))
    np.testing.assert_allclose(st["q99"], np.quantile(x, 0.99, axis=0))
    np.testing.assert_allclose(st["std"], x.std(0))


def test_modes_and_inverse():
    rng = np.random.default_rng(1)
    x = rng.uniform(-3, 7, size=(200, 6))
    x[:, 5] = 2.0  # constant dim
    stats = {"action": compute_stats(x)}
    slices = {"action.a": (0, 2), "action.b": (2, 4), "action.c": (4, 6)}
    modes = {"action": "minmax", "action.b": "mean_std", "action.c": "identity"}
    norm = Normalizer(stats, modes, {"action": 6}, slices)
    y = norm.normalize("action", x)
    assert np.allclose(y[:, :2].min(0), -1) and np.allclose(y[:, :2].max(0), 1)
    np.testing.assert_allclose(y[:, 2:4].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(y[:, 2:4].std(0), 1, atol=1e-4)
    np.testing.assert_array_equal(y[:, 4:], x[:, 4:].astype(np.float32))
    np.testing.assert_allclose(norm.unnormalize("action", y), x, rtol=1e-5, atol=1e-5)
    q = Normalizer(stats, {"action": "q99"}, {"action": 6}, slices)
    yq = q.normalize("action", x)
    assert yq.min() >= -1 and yq.max() <= 1 and np.all(yq[:, 5] == 0)  # clipped; constant -> 0


def test_stats_cli_config_and_flags(root, tmp_path):
    cfg_file = tmp_path / "cfg.py"
    cfg_file.write_text(
        "import ml_collections\n"
        "def get_config():\n"
        "    c = ml_collections.ConfigDict()\n"
        f"    c.data = dict(sources=[dict(name='toy', format='lerobot', path={root!r})],\n"
        f"                  stats_path={str(tmp_path / 'a.json')!r})\n"
        "    return c\n"
    )
    env = {"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"}
    cmd = [sys.executable, "-m", "agra_jax.data.stats"]
    subprocess.run(cmd + [f"--config={cfg_file}"], check=True, capture_output=True, env=env)
    subprocess.run(
        cmd + ["--format=lerobot", f"--path={root}", "--name=toy", "--state_keys=hand", f"--out={tmp_path / 'b.json'}"],
        check=True,
        capture_output=True,
        env=env,
    )
    a, b = load_stats(str(tmp_path / "a.json")), load_stats(str(tmp_path / "b.json"))
    state = np.concatenate([state_of(e, n) for e, n in enumerate(LENGTHS)])
    action = np.concatenate([action_of(e, n) for e, n in enumerate(LENGTHS)])
    np.testing.assert_allclose(a["toy"]["state"]["max"], state.max(0))
    np.testing.assert_allclose(a["toy"]["action"]["mean"], action.astype(np.float64).mean(0))
    np.testing.assert_allclose(b["toy"]["state"]["min"], state[:, 3:5].min(0))
    assert a["toy"]["num_frames"] == sum(LENGTHS)


def test_save_load_round_trip(tmp_path):
    st = {"s": {"state": compute_stats(np.arange(12.0).reshape(4, 3)), "action": compute_stats(np.ones((2, 1)))}}
    save_stats(str(tmp_path / "x.json"), st)
    assert load_stats(str(tmp_path / "x.json")) == json.loads(json.dumps(st))
