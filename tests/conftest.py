"""Test setup: 8 fake CPU devices for sharding tests, LLVM optimisation off, fp32 matmuls, shared helpers."""

import fcntl
import itertools
import os
import sys

import jaxlib

from agra_jax.compile_cache import FAST_COMPILE_FLAGS

# For every program the suite and its subprocesses compile (``tests.helpers.xla_flags``): LLVM optimisation off
# and XLA:CPU's older loop emitters instead of its MLIR fusion emitters. The same HLO, so the same maths, compiled
# 2-3x faster; these programs are small (docs/performance.md). ``AGRA_TEST_FULL_OPT=1``: XLA's defaults instead.
# The emitter flag is jaxlib 0.10's (measured there; XLA aborts on a flag it does not know), so only there, and not
# in ``FAST_COMPILE``, which GPU runs also use.
LOOP_EMITTERS = "--xla_cpu_use_fusion_emitters=false" if jaxlib.__version__.startswith("0.10.") else ""
SUITE_FLAGS = f"{FAST_COMPILE_FLAGS} {LOOP_EMITTERS}".strip()
FLAGS = "" if os.environ.get("AGRA_TEST_FULL_OPT") == "1" else SUITE_FLAGS
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count=8 {FLAGS}".strip())
os.environ.setdefault("AGRA_TEST_XLA_FLAGS", FLAGS)
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# The scripts and README blocks the tests run (`python ...`, launch/*.sh) take this interpreter's environment, as
# in an activated venv, when pytest is started as `VENV/bin/python -m pytest` (the other Python's stack otherwise).
os.environ["PATH"] = os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", "")])

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from agra_jax.training.loop import train  # noqa: E402
from tests.helpers import build_demo_task, demo_config, once_per_run  # noqa: E402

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
    """A workdir with a tiny trained toy-world checkpoint (shared by export/diagnostics/serve tests; trained once
    per test run, read-only to the tests)."""

    def build(workdir: str) -> str:
        cfg = demo_config()
        train(cfg, workdir, build_demo_task(cfg, workdir))
        return workdir

    return once_per_run(tmp_path_factory, "demo_run", build)


@pytest.fixture
def one_cli_test_at_a_time(tmp_path_factory):
    """The two heaviest CLI tests (several training processes each) never overlap, whichever xdist workers run
    them: CI once aborted the 2-process run while they shared 2 cores. ``pytest_collection_modifyitems`` puts them
    on one worker, so neither waits here. (``--dist loadgroup`` cannot do this: pytest-xdist 3.8 renames node ids
    through an attribute pytest 9.2 no longer reads.)"""
    root = tmp_path_factory.getbasetemp()
    root = root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root  # shared by the workers
    with open(root / "cli_training.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def pytest_collection_modifyitems(config, items):
    """The order for ``-n N``: xdist's load scheduling gives worker ``k`` the ``k``-th block of
    ``len(items) // N // 4`` tests, then the rest in order as workers ask for more. The ``slow`` tests head those
    first blocks, dealt in turn from worker 1, so every worker starts on them and none is left alone with one at
    the end; the ones holding ``one_cli_test_at_a_time`` all head worker 0's block, so neither waits for the other.
    One worker: the collection order."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    slow = [item for item in items if item.get_closest_marker("slow")]
    if workers < 2 or not slow:
        return
    exclusive = [item for item in slow if "one_cli_test_at_a_time" in item.fixturenames]
    heads: list[list] = [exclusive] + [[] for _ in range(workers - 1)]
    for i, item in enumerate(item for item in slow if item not in exclusive):
        heads[(i + 1) % workers].append(item)
    rest = iter([item for item in items if not item.get_closest_marker("slow")])
    block = max(len(items) // workers // 4, 2)
    order, overflow = [], []
    for head in heads:
        order += head[:block] + list(itertools.islice(rest, block - len(head[:block])))  # rest may run out
        overflow += head[block:]
    items[:] = order + overflow + list(rest)
