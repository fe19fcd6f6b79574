"""Metric writers (JSONL, TensorBoard, Weights & Biases, console) and MFU bookkeeping.

``WORKDIR/metrics.jsonl`` holds one JSON object per logged step with at least ``step``, ``loss``,
``loss_video`` (null with the video DiT frozen), ``loss_action``, ``loss_agra`` (null when AGRA is off or the
video DiT is frozen), ``lr``, ``step_time_s``. ``train.loggers`` adds TensorBoard (``WORKDIR/tensorboard/``)
and/or W&B (:mod:`agra_jax.training.wandb_run`), which get the same scalars; JSONL is always written.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Mapping

import jax
import numpy as np

from agra_jax.config.errors import ConfigError

# Dense bf16 peak TFLOP/s per device, by substring of ``device.device_kind`` (lower-case).
PEAK_TFLOPS = {
    "h200": 989.0,
    "h100": 989.0,
    "gh200": 989.0,
    "b200": 2250.0,
    "a100": 312.0,
    "l40s": 362.0,
    "tpu v6": 918.0,
    "tpu v5p": 459.0,
    "tpu v5 lite": 197.0,
    "tpu v5e": 197.0,
    "tpu v4": 275.0,
}


LOGGERS = ("tensorboard", "wandb")


def parse_loggers(value: str | tuple | list) -> tuple[str, ...]:
    """``train.loggers`` (comma-separated or a tuple of :data:`LOGGERS`; empty: none) -> names. Errors name the field
    and, for ``wandb`` without the package, how to install it."""
    names = tuple(n.strip() for n in value.split(",")) if isinstance(value, str) else tuple(value)
    names = tuple(n for n in names if n)
    unknown = [n for n in names if n not in LOGGERS]
    if unknown:
        raise ConfigError(f"train.loggers={value!r}: unknown {unknown}; a comma-separated subset of {LOGGERS}, or ''")
    if "wandb" in names:
        try:
            import wandb  # noqa: F401  (optional extra; imported where it logs)
        except ImportError as err:
            raise ConfigError(
                f"train.loggers={value!r} needs the wandb package: pip install 'agra_jax[wandb]' (or pip install "
                "wandb), or drop wandb from train.loggers"
            ) from err
    return names


def peak_tflops_per_device(override: float = 0.0) -> float | None:
    """Peak dense bf16 TFLOP/s of this device kind (``override`` > 0 wins); None when unknown (CPU)."""
    if override > 0:
        return override
    kind = jax.devices()[0].device_kind.lower()
    for key, value in PEAK_TFLOPS.items():
        if key in kind:
            return value
    return None


def peak_memory_gb() -> float | None:
    stats = jax.local_devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 1e9


class MetricWriter:
    """Writes logged steps to ``metrics.jsonl`` and the ``loggers`` (``train.loggers``), on process 0 only.
    ``config`` (the resolved run config) goes to W&B, whose run resumes across restarts of the workdir."""

    def __init__(
        self,
        workdir: str,
        *,
        loggers: str | tuple = "tensorboard",
        config: Mapping | None = None,
        enabled: bool | None = None,
    ):
        self.enabled = jax.process_index() == 0 if enabled is None else enabled
        self.path = os.path.join(workdir, "metrics.jsonl")
        names = parse_loggers(loggers)
        self._tb = self._wandb = None
        if self.enabled:
            os.makedirs(workdir, exist_ok=True)
            if "tensorboard" in names:
                from tensorboardX import SummaryWriter  # heavy: only when TensorBoard is on

                self._tb = SummaryWriter(os.path.join(workdir, "tensorboard"))
            if "wandb" in names:
                from agra_jax.training.wandb_run import open_run  # optional extra: only when W&B is on

                self._wandb = open_run(workdir, config)

    def truncate_after(self, step: int) -> None:
        """Drop records past ``step`` (written by a run that died before checkpointing them)."""
        if not self.enabled or not os.path.exists(self.path):
            return
        with open(self.path) as fh:
            keep = [line for line in fh if line.strip() and json.loads(line)["step"] <= step]
        with open(self.path, "w") as fh:
            fh.writelines(keep)

    def write(self, step: int, scalars: Mapping[str, float | None]) -> None:
        if not self.enabled:
            return
        record = {"step": int(step)}
        for key, value in scalars.items():
            record[key] = None if value is None else float(value)
        with open(self.path, "a") as fh:
            fh.write(json.dumps(record) + "\n")
        finite = {k: v for k, v in record.items() if k != "step" and v is not None and np.isfinite(v)}
        if self._tb is not None:
            for key, value in finite.items():
                self._tb.add_scalar(key, value, step)
            self._tb.flush()
        if self._wandb is not None:
            self._wandb.log(finite, step=int(step))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()


class Progress:
    """A one-line console progress bar: done/total ``unit``, the rate, ``text`` (e.g. the latest loss), time left."""

    def __init__(self, total: int, start: int = 0, enabled: bool | None = None, unit: str = "steps"):
        self.total, self.start, self.unit = total, start, unit
        self.enabled = jax.process_index() == 0 if enabled is None else enabled
        self.t0 = time.time()

    def update(self, step: int, text: str) -> None:
        if not self.enabled:
            return
        done = step - self.start
        frac = step / max(self.total, 1)
        rate = done / max(time.time() - self.t0, 1e-9)
        eta = (self.total - step) / max(rate, 1e-9)
        bar = "#" * int(30 * frac)
        sys.stdout.write(f"\r[{bar:<30}] {step}/{self.total} {self.unit} {rate:.2f}/s {text} eta {eta:6.0f}s")
        sys.stdout.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stdout.write("\n")
            sys.stdout.flush()


def throughput(
    step_time_s: float, global_batch: int, flops_per_step: float, n_devices: int, peak_tflops: float | None
) -> dict[str, float | None]:
    tflops_per_device = flops_per_step / max(step_time_s, 1e-12) / n_devices / 1e12
    return {
        "samples_per_s": global_batch / max(step_time_s, 1e-12),
        "tflop_per_step": flops_per_step / 1e12,
        "tflops_per_device": tflops_per_device,
        "mfu": None if not peak_tflops else tflops_per_device / peak_tflops,
    }
