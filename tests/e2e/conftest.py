"""Session fixtures of the end-to-end tests: the miniature public layouts, written once per test run by the
README's own layouts line (the laptop real path's first command, run as written) and shared by the xdist workers
(``tests.helpers.once_per_run``)."""

from __future__ import annotations

import json
import os

import pytest

from tests.e2e import readme
from tests.helpers import once_per_run


@pytest.fixture(scope="session")
def miniature(tmp_path_factory) -> dict[str, str]:
    """``{cosmos, wan_vae, dinov2, qwen, robot, rlds: path}`` -- weights and datasets as a user has them."""
    pytest.importorskip("tensorflow_datasets")  # the RLDS dataset is a tfds builder's output

    def write(out: str) -> dict[str, str]:
        first = readme.tiny_commands()[0]
        assert first.startswith("python -m agra_jax.layouts "), f"the laptop path no longer starts with it: {first}"
        readme.run_tiny([first], out, out, os.path.join(out, "logs", "layouts.log"))
        with open(os.path.join(out, "layouts.json")) as fh:
            return json.load(fh)

    return once_per_run(tmp_path_factory, "miniature", write)
