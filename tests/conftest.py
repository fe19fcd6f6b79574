"""Test setup: 8 fake CPU devices for sharding tests, fp32 matmuls, shared helpers."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tests.helpers import build_demo_task, demo_config  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
# One persistent XLA cache for the whole test session (and its subprocesses): identical programs
# (the same tiny training step in several tests) compile once.
# (an empty AGRA_TEST_XLA_CACHE counts as unset: abspath("") would put the cache files in the working directory)
if not os.environ.get("AGRA_TEST_XLA_CACHE"):
    os.environ["AGRA_TEST_XLA_CACHE"] = os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "xla")
_CACHE = os.environ["AGRA_TEST_XLA_CACHE"]
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def demo_checkpoint(tmp_path_factory):
    """A workdir with a tiny trained toy-world checkpoint (shared by export/diagnostics/serve tests)."""
    from agra_jax.training.loop import train

    workdir = str(tmp_path_factory.mktemp("demo_run"))
    cfg = demo_config()
    train(cfg, workdir, build_demo_task(cfg, workdir))
    return workdir
