"""Accelerator topologies compiled for from this host: libtpu's ahead-of-time TPU compiler, no TPU needed.

``topology_devices("v5p:2x4x4")`` -> the topology's devices (one per chip; the shape counts chips), through
``jax.experimental.topologies.get_topology_desc``, as MaxText's ``train_compile.py`` checks a pod-scale job
before it runs. A mesh of them compiles (``jit(...).lower(...).compile()``) with the TPU compiler but executes
nothing: any eager operation under such a mesh fails, so every input and key on this path is abstract.
``hbm_gb(name)``: the HBM of one chip of that generation (Google's published figures, GB = 1e9 bytes). Slice
names count TensorCores on v5p and v4 (two per chip), chips on v6e: v5p-8 = ``v5p:2x2x1`` (4 chips), v5p-64 =
``v5p:2x4x4`` (32), v5p-128 = ``v5p:4x4x4`` (64), v6e-64 = ``v6e:8x8``, v4-64 = ``v4:2x4x4``.
"""

from __future__ import annotations

import glob
import importlib.util
import os
import re

import numpy as np

from agra_jax.config.errors import ConfigError

# HBM per chip, GB (cloud.google.com/tpu/docs: v4 32 GiB, v5e 16 GiB, v5p 95 GiB, v6e 32 GiB).
HBM_GB = {"v4": 34.4, "v5e": 17.2, "v5litepod": 17.2, "v5p": 95.0, "v6e": 34.4}
# bf16 dense peak per chip, TFLOP/s (the same pages).
PEAK_TFLOPS = {"v4": 275.0, "v5e": 197.0, "v5litepod": 197.0, "v5p": 459.0, "v6e": 918.0}
# Inter-chip interconnect bandwidth per chip, GB/s, all links together (the same pages: 2,400 / 1,600 / 4,800 /
# 3,584 Gbps).
ICI_GB_S = {"v4": 300.0, "v5e": 200.0, "v5litepod": 200.0, "v5p": 600.0, "v6e": 448.0}
INSTALL_HINT = 'the TPU compiler (libtpu) is not installed: pip install -e ".[tpu-aot]" (jax[tpu] of your jax version)'


def generation(name: str) -> str:
    """``"v5p:2x4x4"`` -> ``"v5p"``; refused (naming ``--topology``) if the generation is unknown."""
    gen = name.split(":", 1)[0].lower()
    if ":" not in name or gen not in HBM_GB:
        raise ConfigError(f"--topology={name!r}: give GENERATION:SHAPE with a generation of {sorted(HBM_GB)}")
    return gen


def hbm_gb(name: str) -> float:
    return HBM_GB[generation(name)]


def peak_tflops(name: str) -> float:
    return PEAK_TFLOPS[generation(name)]


def slice_name(name: str) -> str:
    """``"v5p:2x4x4"`` -> ``"v5p-64"`` (Google's slice name: TensorCores on v5p / v4, chips otherwise)."""
    gen, shape = generation(name), name.split(":", 1)[1]
    chips = int(np.prod([int(x) for x in shape.split("x")]))
    return f"{gen}-{chips * (2 if gen in ('v4', 'v5p') else 1)}"


def ici_gb_s(name: str) -> float:
    return ICI_GB_S[generation(name)]


def have_libtpu() -> bool:
    return importlib.util.find_spec("libtpu") is not None


def topology_devices(name: str) -> list:
    """The devices of TPU topology ``name`` (compile-only). Raises :class:`ConfigError` with the install hint
    when libtpu is missing, and naming ``--topology`` when libtpu does not know the topology."""
    generation(name)
    if not have_libtpu():
        raise ConfigError(INSTALL_HINT)
    # libtpu looks for the TPU VM's metadata at start (none on this host: it prints a page of errors unless told
    # the slice and the worker), and takes a lock that a second compile-only process (a parallel test worker,
    # two benchmarks) would otherwise fail on. Set only while libtpu starts: TPU_WORKER_HOSTNAMES left in the
    # environment would make this process's children (a training run) think they are on a TPU pod.
    quiet = {
        "TPU_SKIP_MDS_QUERY": "1",
        "TPU_ACCELERATOR_TYPE": slice_name(name),
        "TPU_WORKER_HOSTNAMES": "localhost",
        "ALLOW_MULTIPLE_LIBTPU_LOAD": "1",
    }
    saved = {key: os.environ.get(key) for key in quiet}
    os.environ.update({key: value for key, value in quiet.items() if saved[key] is None})
    try:
        return _devices(name)
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)


def _devices(name: str) -> list:
    from jax.experimental import topologies  # imports libtpu: only on this path

    try:
        return list(topologies.get_topology_desc(platform="tpu", topology_name=name).devices)
    except Exception as err:  # libtpu's own error for an unknown shape (a RuntimeError / XlaRuntimeError)
        raise ConfigError(f"--topology={name!r}: libtpu does not know this topology ({err})") from err


_DURATION = re.compile(r"(\w+) stage duration: ((?:\d+h)?(?:\d+m)?[\d.]+s)")
_HBM_TOTAL = re.compile(r"Total hbm usage >= ([\d.]+)([KMGT])")
_UNITS = {"K": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}


def _seconds(text: str) -> float:
    total = 0.0
    for value, unit in re.findall(r"([\d.]+)([hms])", text):
        total += float(value) * {"h": 3600.0, "m": 60.0, "s": 1.0}[unit]
    return total


def libtpu_compile_report(log_dir: str | None = None, pid: int | None = None, since: float = 0.0) -> dict:
    """What libtpu's own log says of this process's last compile: ``{"stages_s": {"HLO_PASSES": s,
    "BACKEND_PASSES": s, "CODE_GENERATION": s, "END_TO_END": s}, "hbm_total_gb": GB}`` (``Total hbm usage >=``:
    program + arguments + reserved, its lower bound on a chip's HBM), ``{}`` without a log. libtpu buffers its
    INFO log, so the last lines (``END_TO_END`` first) may not be written yet when the compile returns. It writes
    ``tpu_driver.*.log.INFO.*.<pid>`` under ``--log_dir`` (``/tmp/tpu_logs`` by default); a log last written
    before ``since`` (a Unix time: the compile was served from the persistent cache) gives ``{}``."""
    log_dir = log_dir or os.environ.get("TPU_LOG_DIR", "/tmp/tpu_logs")
    logs = sorted(glob.glob(os.path.join(log_dir, f"*.log.INFO.*.{pid or os.getpid()}")), key=os.path.getmtime)
    if not logs or os.path.getmtime(logs[-1]) < since:
        return {}
    with open(logs[-1], errors="replace") as fh:
        text = fh.read()
    start = text.rfind("running hlo passes for")  # the last compile's lines only
    text = text[start:] if start >= 0 else text
    report: dict = {"stages_s": {stage: _seconds(value) for stage, value in _DURATION.findall(text)}}
    hbm = _HBM_TOTAL.findall(text)
    if hbm:
        value, unit = hbm[-1]
        report["hbm_total_gb"] = float(value) * _UNITS[unit] / 1e9
    return report
