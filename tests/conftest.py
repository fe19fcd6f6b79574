"""Test setup: 8 fake CPU devices for sharding tests, fp32 matmuls, shared helpers."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
# One persistent XLA cache for the whole test session (and its subprocesses): identical programs
# (the same tiny training step in several tests) compile once.
# (an empty AGRA_TEST_XLA_CACHE counts as unset: abspath("") would put the cache files in the working directory)
if not os.environ.get("AGRA_TEST_XLA_CACHE"):
    os.environ["AGRA_TEST_XLA_CACHE"] = os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "xla")
_CACHE = os.environ["AGRA_TEST_XLA_CACHE"]
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def rel_err(ours, ref) -> float:
    """Relative Frobenius error ``||ours - ref|| / ||ref||`` in float64."""
    ours = np.asarray(ours, np.float64)
    ref = np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, f"shape {ours.shape} != reference {ref.shape}"
    return float(np.linalg.norm(ours - ref) / max(np.linalg.norm(ref), 1e-30))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def config_file(name: str, arg: str = ""):
    """``configs/<name>.py``'s ``get_config(arg)`` (the file the CLI's ``--config`` loads)."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "configs" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"cfg_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config(arg)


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
    cfg.train.tensorboard = False
    cfg.train.fast_compile = True
    cfg.train.compilation_cache = ""  # the test session configures its own cache
    cfg.vae.preset = "micro"
    for key, value in train.items():
        setattr(cfg.train, key, value)
    return cfg


@pytest.fixture(scope="session")
def demo_checkpoint(tmp_path_factory):
    """A workdir with a tiny trained toy-world checkpoint (shared by export/diagnostics/serve tests)."""
    from agra_jax.training.loop import train
    from agra_jax.training.task import build_task

    workdir = str(tmp_path_factory.mktemp("demo_run"))
    cfg = demo_config()
    train(cfg, workdir, build_task(cfg, workdir))
    return workdir
