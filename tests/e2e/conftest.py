"""Session fixtures of the end-to-end tests: the miniature public layouts (``tests.e2e.layouts``), written once
per test run and shared by the xdist workers (a file lock; the first worker writes them)."""

from __future__ import annotations

import fcntl
import json
import os

import pytest

from tests.e2e.layouts import write_all


@pytest.fixture(scope="session")
def miniature(tmp_path_factory) -> dict[str, str]:
    """``{cosmos, wan_vae, dinov2, qwen, robot, rlds: path}`` -- weights and datasets as a user has them."""
    pytest.importorskip("tensorflow_datasets")  # the RLDS dataset is a tfds builder's output
    root = tmp_path_factory.getbasetemp()
    root = root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root
    out = root / "miniature"
    with open(root / "miniature.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "layouts.json").exists():
            out.mkdir(exist_ok=True)
            write_all(str(out))
    with open(out / "layouts.json") as fh:
        return json.load(fh)
