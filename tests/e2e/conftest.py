"""Session fixtures of the end-to-end tests: the miniature public layouts (``agra_jax.layouts``), written once
per test run and shared by the xdist workers (``tests.helpers.once_per_run``)."""

from __future__ import annotations

import json
import os

import pytest

from agra_jax.layouts import write_all
from tests.helpers import once_per_run


@pytest.fixture(scope="session")
def miniature(tmp_path_factory) -> dict[str, str]:
    """``{cosmos, wan_vae, dinov2, qwen, robot, rlds: path}`` -- weights and datasets as a user has them."""
    pytest.importorskip("tensorflow_datasets")  # the RLDS dataset is a tfds builder's output

    def write(out: str) -> dict[str, str]:
        write_all(out)
        with open(os.path.join(out, "layouts.json")) as fh:
            return json.load(fh)

    return once_per_run(tmp_path_factory, "miniature", write)
