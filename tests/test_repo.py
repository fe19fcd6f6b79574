"""The README's two commands and CI agree: CI runs exactly the README's test command in its lane, fails on
pytest's exit code 5, and the README's demo command names a config that exists; the README stays a manual
(within 15 KB)."""

from __future__ import annotations

import os
import re

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _read(*parts: str) -> str:
    with open(os.path.join(REPO, *parts)) as fh:
        return fh.read()


def _readme_block_after(heading_text: str) -> str:
    readme = _read("README.md")
    start = readme.index(heading_text)
    return re.search(r"```bash\n(.*?)```", readme[start:], re.S).group(1)


def test_ci_runs_the_readme_test_command():
    test_cmd = _readme_block_after("Test command").strip()
    assert test_cmd.startswith("python -m pytest"), test_cmd
    ci = _read(".ci", "run")
    assert re.search(rf"^\s*{re.escape(test_cmd)}$", ci, re.M), f".ci/run does not run {test_cmd!r}"
    assert re.search(r'"\$status" -eq 5', ci) and "exit 1" in ci, ".ci/run must fail on pytest exit code 5"
    # both lanes run; the Python 3.11 lane installs libtpu, the 3.12 (newest) lerobot, and runs the whole suite
    assert 'lane py311 "$PYTHON311" -- -e ".[test,tpu-aot]"' in ci
    assert 'lane py312 "$PYTHON312" -- -e ".[test]" "${LEROBOT[@]}"' in ci
    assert "for name in py311 py312; do" in ci


def test_readme_starts_with_install_and_demo():
    setup = _readme_block_after("Set up")
    lines = [line.split("#")[0].strip() for line in setup.strip().splitlines()]
    assert lines[0] == 'pip install -e ".[test]"'
    demo = re.match(r"python -m agra_jax\.train --config=(\S+) --workdir=\S+$", lines[1])
    assert demo, lines[1]
    assert os.path.isfile(os.path.join(REPO, demo.group(1)))


README_LIMIT = 15 * 1024  # bytes: the README is the manual; results, benchmarks and records go to docs/


def test_readme_is_a_manual_within_15_kb():
    size = os.path.getsize(os.path.join(REPO, "README.md"))
    assert size <= README_LIMIT, f"README.md is {size} bytes, over {README_LIMIT}: move details and results to docs/"
