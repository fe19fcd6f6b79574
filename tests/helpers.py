"""Helpers the tests share (importable as ``tests.helpers``); fixtures live in ``tests/conftest.py``."""

import fcntl
import functools
import json
import os
import pathlib
import shutil
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.compile_cache import FAST_COMPILE
from agra_jax.config.loader import load_config
from agra_jax.policy import load_policy as _load_policy
from agra_jax.policy import resolve_checkpoint

REPO = pathlib.Path(__file__).resolve().parents[1]


def rel_err(ours, ref) -> float:
    """Relative Frobenius error ``||ours - ref|| / ||ref||`` in float64."""
    ours = np.asarray(ours, np.float64)
    ref = np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, f"shape {ours.shape} != reference {ref.shape}"
    return float(np.linalg.norm(ours - ref) / max(np.linalg.norm(ref), 1e-30))


def config_file(name: str, arg: str = "", *overrides: str):
    """``configs/<name>.py[:arg]`` with ``--config.a.b=value`` ``overrides``, loaded as the CLI's ``--config`` does."""
    path = REPO / "configs" / f"{name}.py"
    return load_config(f"{path}:{arg}" if arg else str(path), overrides)


def demo_token_grid() -> tuple[int, int]:
    """Video-token grid ``(rows, cols)`` of one ``configs/demo.py`` frame: image / VAE compression / patch."""
    from agra_jax.models.agra_targets import video_token_grid
    from agra_jax.models.vae import vae_config
    from agra_jax.models.wam_config import wam_config

    cfg = config_file("demo")
    _, ph, pw = wam_config(cfg.model.preset).video.patch_size
    assert ph == pw, "square patches"
    return video_token_grid(*cfg.data.image_size, vae_config(cfg.vae.preset).spatial_compression, ph)


def vae_init_config(vae_path: str):
    """The config fields ``training.frozen.vae_params`` reads: ``init.vae`` (``""``: random init), fp32."""
    import ml_collections

    config = ml_collections.ConfigDict({"init": {"vae": vae_path}, "vae": {"dtype": "float32"}})
    config.train = {"seed": 0}
    return config


def demo_config(**train):
    """The CPU demo config shrunk for tests (few episodes and steps)."""
    cfg = config_file("demo")
    cfg.toyworld.episodes = 6
    cfg.toyworld.eval_episodes = 1
    cfg.train.num_steps = 4
    cfg.train.batch_size = 8
    cfg.mesh.data = 2  # a sharded run on 2 of the 8 fake devices (8 simulated devices cost ~5x per step)
    cfg.train.log_every = 2
    cfg.train.checkpoint_every = 4
    cfg.train.async_checkpoint = False
    cfg.train.loggers = ""
    cfg.train.fast_compile = True
    cfg.train.compilation_cache = ""  # the test session configures its own cache
    cfg.vae.preset = "micro"
    for key, value in train.items():
        setattr(cfg.train, key, value)
    return cfg


def build_demo_task(cfg, workdir: str):
    """What ``python -m agra_jax.train`` does before training a toy-world config: the demo's data, then the task."""
    from agra_jax.demo.recipe import prepare_toyworld_data
    from agra_jax.training.task import build_task

    if "toyworld" in cfg and cfg.toyworld.enabled:
        prepare_toyworld_data(cfg, workdir)
    return build_task(cfg, workdir)


@functools.lru_cache(maxsize=2)
def _cached_policy(step_dir: str):
    return _load_policy(step_dir)


def demo_policy(checkpoint: str):
    """``load_policy`` with a per-session cache keyed by the resolved step directory (it compiles the VAE init)."""
    return _cached_policy(resolve_checkpoint(checkpoint))


def once_per_run(tmp_path_factory, name: str, build: Callable[[str], object]):
    """``build(directory)``'s JSON-able result, built once per test run into ``directory`` by whichever xdist worker
    asks first; the others wait for it (a file lock) and read the same result. A failed build leaves nothing: the
    next test to ask builds again (and fails the same way, in its own report)."""
    root = tmp_path_factory.getbasetemp()
    root = root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root
    out, result = root / name, root / f"{name}.json"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not result.exists():
            shutil.rmtree(out, ignore_errors=True)
            out.mkdir()
            try:
                value = build(str(out))
            except BaseException:
                shutil.rmtree(out, ignore_errors=True)
                raise
            result.write_text(json.dumps(value))
    return json.loads(result.read_text())


def random_params_like(abstract, seed: int = 0):
    """Random parameters in the tree of ``abstract`` (shapes and dtypes, e.g. ``jax.eval_shape`` of an init: nothing
    compiled): norm scales around 1, every other weight 0.05 N(0, 1), so every input reaches the output."""
    g = np.random.default_rng(seed)

    def fill(path, leaf):
        base = 1.0 if getattr(path[-1], "key", "") == "scale" else 0.0
        return jnp.asarray(base + 0.05 * g.standard_normal(leaf.shape), leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, abstract)


def xla_flags(devices: int, *extra: str) -> str:
    """``XLA_FLAGS`` for a subprocess: ``devices`` fake CPU devices, the suite's compile options
    (``tests/conftest.py``), and ``extra`` flags."""
    words = [f"--xla_force_host_platform_device_count={devices}", os.environ.get("AGRA_TEST_XLA_FLAGS", ""), *extra]
    return " ".join(filter(None, words))


def fast_jit(fn, *args, **jit_kwargs):
    """``fn`` compiled for ``args`` without LLVM optimisation (``FAST_COMPILE``: the same maths, a compile several
    times shorter)."""
    return jax.jit(fn, **jit_kwargs).lower(*args).compile(FAST_COMPILE)


def filled_like(abstract, value: float):
    """Device arrays of ``value`` in the shapes and dtypes of ``abstract`` (e.g. ``jax.eval_shape`` of an init)."""
    return jax.tree_util.tree_map(lambda x: jax.device_put(np.full(x.shape, value, x.dtype)), abstract)
