"""The uninterrupted reference run every fault test compares with (trained once per test run)."""

import os

import jax
import pytest

from agra_jax.training import mesh as mesh_lib
from agra_jax.training.checkpoints import Checkpointer
from agra_jax.training.loop import build_state_fns
from tests.faults.common import fault_config, run
from tests.helpers import build_demo_task, once_per_run


@pytest.fixture(scope="session")
def reference(tmp_path_factory) -> str:
    def build(workdir: str) -> str:
        run(workdir)
        return workdir

    return once_per_run(tmp_path_factory, "fault_reference", build)


def restore(workdir: str, **kw):
    """``Checkpointer.restore_intact`` on ``workdir``, as the loop calls it: ``(state, step)``."""
    cfg = fault_config()
    task = build_demo_task(cfg, workdir)
    mesh = mesh_lib.make_mesh((1, 1, 1, 1))
    with jax.set_mesh(mesh):
        abstract_state, *_ = build_state_fns(task, cfg, mesh)
        ck = Checkpointer(os.path.join(workdir, "checkpoints"))
        try:
            return ck.restore_intact(abstract_state, data_iterator=task.data_iterator(2, 0, 1), **kw)
        finally:
            ck.close()


@pytest.fixture
def restorer():
    return restore
