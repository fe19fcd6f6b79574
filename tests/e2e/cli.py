"""Running ``python -m agra_jax...`` command lines as a user does: a subprocess in the repository, one CPU
device (a laptop; fake-device collectives stall now and then, docs/known_issues.md), cheap compiles, the test
session's persistent XLA cache, output to a log file whose tail a failure shows."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import urllib.request

from tests.helpers import REPO, xla_flags


def xla_cache() -> str:
    """The persistent XLA cache ``tests/conftest.py`` set up for this session."""
    return os.path.abspath(os.environ["AGRA_TEST_XLA_CACHE"])


def env() -> dict[str, str]:
    out = dict(os.environ)
    out["PYTHONPATH"] = os.pathsep.join(filter(None, (str(REPO), out.get("PYTHONPATH", ""))))
    # one device and the suite's compile options (LLVM optimisation off, also for the policy, eval, bench and demo
    # tools): these runs check that commands work, not how fast they run
    out["XLA_FLAGS"] = xla_flags(1)
    out["JAX_PLATFORMS"] = "cpu"
    out["JAX_COMPILATION_CACHE_DIR"] = out["AGRA_JAX_CACHE_DIR"] = xla_cache()  # serve/eval: jax's own; bench: ours
    out["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    out["HF_HUB_OFFLINE"] = out["TRANSFORMERS_OFFLINE"] = "1"
    return out


def tail(log: str, lines: int = 40) -> str:
    with open(log) as fh:
        text = [line for line in fh.read().splitlines() if line.strip()]
    return "\n".join(text[-lines:])


def start(args: list[str], log: str) -> subprocess.Popen:
    """Start ``python *args`` (``args[0]`` is ``-m``) with output to ``log``; ``.log`` holds the path."""
    os.makedirs(os.path.dirname(log), exist_ok=True)
    fh = open(log, "w")  # a file, not a pipe: an unread pipe fills up and blocks the child
    fh.write(" ".join(args) + "\n")
    fh.flush()
    proc = subprocess.Popen([sys.executable, *args], cwd=REPO, env=env(), stdout=fh, stderr=subprocess.STDOUT)
    proc.log = log
    fh.close()
    return proc


def wait(proc: subprocess.Popen, timeout: float = 600) -> str:
    """Wait for exit 0; the log's text. A non-zero exit or a timeout fails with the log's tail."""
    try:
        code = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"timed out after {timeout} s: {proc.args}\n{tail(proc.log)}") from None
    if code != 0:
        raise AssertionError(f"exit {code}: {' '.join(map(str, proc.args))}\n{tail(proc.log)}")
    with open(proc.log) as fh:
        return fh.read()


def run(args: list[str], log: str, timeout: float = 600) -> str:
    return wait(start(args, log), timeout)


def wait_for_http(url: str, proc: subprocess.Popen, timeout: float = 300) -> None:
    """Poll ``url`` until it answers 200 (the server compiled and bound), failing if ``proc`` exits."""
    t0 = time.time()
    while True:
        if proc.poll() is not None:
            raise AssertionError(f"server exited with {proc.returncode}\n{tail(proc.log)}")
        try:
            with urllib.request.urlopen(url, timeout=2) as reply:
                if reply.status == 200:
                    return
        except OSError:
            pass
        if time.time() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"{url} not up after {timeout} s\n{tail(proc.log)}")
        time.sleep(0.5)
