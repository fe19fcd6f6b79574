"""``python -m agra_jax.bench check --out DIR [--smoke] [--deadline-s S]``: every GPU figure in one process.

Run by ``launch/gpu_check.sh``. Sections, most valuable first, each skipped when the time left is below
its estimate, each written to ``DIR/gpu_check.json`` and ``DIR/gpu_check.md`` as soon as it ends:

1. ``env``: devices, memory limit, package versions.
2. ``attention``: cuDNN flash attention against the XLA path on the train step's shapes (agreement, speed);
   a cuDNN failure is recorded and the train step then runs with ``model.attention_impl=xla``.
3. ``train``: ``configs/real.py`` on a mesh over the local devices (FSDP), at the largest per-device batch
   whose analytic budget (:mod:`agra_jax.bench.budget`) fits the device memory with the fastest remat policy
   pair that still allows ``--min-batch`` (:func:`plan_train`); the compiled step's memory is checked before
   anything is allocated, a step that does not fit is re-planned from the compiler's figure. Step time,
   TFLOP/s, MFU, compile time, compiled and device peak memory, the budget beside the compiler's figure and
   the largest buffers of the compiled step.
4. ``infer_b1``, ``infer_b8``: ``sample_actions`` (one sigma = 1 video pass, 4 Euler action steps) from
   latents, median and p90 per chunk, compile time apart; ``infer_vae_b1``: the same with the VAE encode.
5. ``train_alt`` (not with ``--smoke``): the plan's best candidate with another remat policy, for the choice of
   the real run's policy, if the time left allows it.

``--smoke`` runs the same code on ``configs/real.py`` shrunk to CPU size (:data:`SMOKE_OVERRIDES`), fast XLA
options, batch <= 2, a stand-in memory limit: the CI test that keeps this script working. The first section that
raises stops the run (exit 1) with its traceback in the JSON; a run that ends with skipped sections or a
recorded cuDNN error exits 2; everything measured so far is kept. A SIGALRM at the deadline interrupts the
section in progress as soon as XLA returns to Python (``launch/gpu_check.sh`` kills the process shortly after).
"""

from __future__ import annotations

import datetime as dt
import importlib.metadata
import json
import os
import platform
import signal
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from typing import Any

import jax

from agra_jax.bench.attention import bench_attention, format_attention
from agra_jax.bench.budget import memory_budget
from agra_jax.bench.hlo_buffers import short_op
from agra_jax.bench.infer import InferBench
from agra_jax.bench.memory import attention_kind
from agra_jax.bench.synthetic import SMOKE_OVERRIDES
from agra_jax.bench.train import DoesNotFit, StepSetup, bench_train
from agra_jax.config.loader import load_config

SCHEMA = "agra_jax.gpu_check/1"
SECTIONS = ("env", "attention", "train", "infer_b1", "infer_b8", "infer_vae_b1", "train_alt")
# Remat policy pairs (video DiT, head), fastest first: each recomputes more of the forward pass.
POLICIES = (("none", "none"), ("dots_no_batch", "dots_no_batch"), ("save_attn", "save_attn"), ("full", "full"))
PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "chex", "einops", "numpy", "ml-collections")
PACKAGES += ("absl-py", "safetensors")
# The step the planner evaluates budgets on (the state and frozen shapes do not depend on remat or batch).
PLAN_PROBE = {"video_remat": "full", "head_remat": "full", "per_device_batch": 1}
# Seconds a section needs at least (cold compiles on one H100; the smoke run divides by 4).
NEEDS_S = {
    "env": 5,
    "attention": 40,
    "train": 150,
    "infer_b1": 45,
    "infer_b8": 45,
    "infer_vae_b1": 45,
    "train_alt": 150,
}


class DeadlineExceeded(RuntimeError):
    """The overall deadline passed during a section."""


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


class Check:
    """Runs the sections, keeps the report and writes it after each one (see the module docstring)."""

    def __init__(self, out_dir: str, *, smoke: bool, deadline_at: float):
        self.out_dir, self.smoke = out_dir, smoke
        os.makedirs(out_dir, exist_ok=True)
        self.t0 = time.monotonic()
        self.deadline_at = deadline_at  # wall clock (time.time()), so the process start-up counts too
        self.report: dict[str, Any] = {
            "schema": SCHEMA,
            "mode": "smoke" if smoke else "full",
            "started": _now(),
            "finished": None,
            "deadline": dt.datetime.fromtimestamp(deadline_at, dt.UTC).isoformat(timespec="seconds"),
            "status": "running",
            "failure": None,
            "sections": {name: {"status": "pending"} for name in SECTIONS},
        }

    def left(self) -> float:
        return self.deadline_at - time.time()

    def log(self, message: str) -> None:
        stamp = dt.datetime.now().strftime("%H:%M:%S")
        print(f"[{stamp} +{time.monotonic() - self.t0:6.1f}s] {message}", flush=True)

    def run(self, name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any] | None:
        needs = NEEDS_S[name] / (4 if self.smoke else 1)
        entry = self.report["sections"][name]
        if self.left() < needs:
            entry.update(status="skipped", why=f"{self.left():.0f} s left before the deadline, needs ~{needs:.0f} s")
            self.log(f"{name}: skipped ({entry['why']})")
            self.write()
            return None
        self.log(f"{name}: start ({self.left():.0f} s left)")
        start = time.monotonic()
        try:
            result = fn()
        except DeadlineExceeded:
            entry.update(status="deadline", seconds=time.monotonic() - start)
            self.log(f"{name}: interrupted at the deadline")
            self.write()
            raise
        except Exception as e:
            entry.update(status="failed", seconds=time.monotonic() - start, error=f"{type(e).__name__}: {e}")
            entry["traceback"] = traceback.format_exc(limit=8)[-4000:]
            self.report["failure"] = {"section": name, "error": entry["error"]}
            self.log(f"{name}: FAILED: {entry['error']}")
            raise
        entry.update(status="ok", seconds=time.monotonic() - start, result=result)
        self.log(f"{name}: done in {entry['seconds']:.1f} s")
        self.write()
        return result

    def write(self) -> None:
        path = os.path.join(self.out_dir, "gpu_check.json")
        with open(path + ".tmp", "w") as fh:
            json.dump(self.report, fh, indent=2, default=_json_default)
        os.replace(path + ".tmp", path)
        with open(os.path.join(self.out_dir, "gpu_check.md"), "w") as fh:
            fh.write(format_report(self.report) + "\n")


def _json_default(x):
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, tuple | set):
        return list(x)
    return str(x)


# ------------------------------------------------------------------------------------------------ sections
def env_section(memory_limit_gb: float) -> dict[str, Any]:
    versions = {}
    for pkg in PACKAGES:
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = None
    devices = jax.local_devices()
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind,
        "n_devices": len(devices),
        "memory_limit_gb": memory_limit_gb,
        "versions": versions,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "mem_fraction": os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", ""),
    }


def device_memory_gb(fallback_gb: float) -> float:
    """Bytes the allocator may use on device 0 (``memory_stats()['bytes_limit']``); ``fallback_gb`` without it."""
    stats = jax.local_devices()[0].memory_stats() or {}
    return stats["bytes_limit"] / 1e9 if "bytes_limit" in stats else fallback_gb


def plan_train(
    setup: StepSetup,
    config,
    limit_gb: float,
    *,
    min_batch: int,
    max_batch: int,
    headroom: float = 0.85,
    attention: str = "cudnn",
) -> list[dict[str, Any]]:
    """Remat policy pairs (:data:`POLICIES`) with the largest per-device batch whose analytic budget is at most
    ``headroom * limit_gb``, the chosen one first: the fastest pair reaching ``min_batch``, else the pair with
    the largest batch. ``setup``: the step at any batch (the budget scales the activations itself)."""
    n_dev = int(setup.mesh.devices.size)
    rows = []
    for video, head in POLICIES:
        best, best_gb = 0, None
        for b in range(1, max_batch + 1):
            budget = memory_budget(
                setup.task,
                config,
                setup.abstract_state,
                setup.frozen,
                per_device_batch=b,
                n_devices=n_dev,
                attention=attention,
                video_remat=video,
                head_remat=head,
            )
            if budget["total_gb"] > headroom * limit_gb:
                break
            best, best_gb = b, budget["total_gb"]
        rows.append({"video_remat": video, "head_remat": head, "per_device_batch": best, "budget_gb": best_gb})
    usable = [r for r in rows if r["per_device_batch"] >= 1]
    if not usable:
        raise RuntimeError(f"no remat policy fits batch 1 in {headroom} x {limit_gb:.1f} GB by the analytic budget")
    chosen = next((r for r in usable if r["per_device_batch"] >= min_batch), None)
    chosen = chosen or max(usable, key=lambda r: r["per_device_batch"])
    return [chosen] + [r for r in usable if r is not chosen]


class TrainRuns:
    """The train sections' shared state: the planner's probe step (``configs/real.py`` at batch 1 on a mesh over
    the local devices), the plan (:func:`plan_train`) and what ran. :meth:`run` tries candidates in order until
    one compiles within the memory limit and runs (see the module docstring)."""

    def __init__(self, check: Check, spec, overrides, limit_gb, *, min_batch, max_batch, attention_impl, **timing):
        self.check, self.spec, self.overrides, self.limit_gb = check, spec, overrides, limit_gb
        self.attention_impl, self.timing = attention_impl, timing
        self.n_dev = jax.local_device_count()
        self._dir = tempfile.TemporaryDirectory()
        probe = self.config(PLAN_PROBE)
        self.setup = StepSetup(probe, self._dir.name, donate=jax.default_backend() != "cpu")
        self.attention = attention_kind(probe)
        self.plan = plan_train(
            self.setup, probe, limit_gb, min_batch=min_batch, max_batch=max_batch, attention=self.attention
        )
        self.ran: dict[str, Any] | None = None
        check.log(f"train: plan {self.plan[0]} (limit {limit_gb:.1f} GB, {self.attention} attention)")

    def config(self, cand: dict):
        extra = (
            "--config.mesh.data=1",
            f"--config.mesh.fsdp={self.n_dev}",
            f"--config.train.batch_size={cand['per_device_batch'] * self.n_dev}",
            f"--config.model.video_remat={cand['video_remat']}",
            f"--config.model.head_remat={cand['head_remat']}",
        )
        if self.attention_impl:
            extra += (f"--config.model.attention_impl={self.attention_impl}",)
        return load_config(self.spec, self.overrides + extra)

    def alternative(self) -> list[dict]:
        """For ``train_alt``: the plan's next policy that recomputes more (at its larger batch) than the one that
        ran, else any other policy of the plan."""
        if self.ran is None:
            raise RuntimeError("train_alt needs the train section's result")
        order = [video for video, _ in POLICIES]
        ran = order.index(self.ran["video_remat"])
        slower = [c for c in self.plan if order.index(c["video_remat"]) > ran]
        return (slower or [c for c in self.plan if c["video_remat"] != self.ran["video_remat"]])[:1]

    def run(self, queue: list[dict]) -> dict[str, Any]:
        check, limit_gb = self.check, self.limit_gb
        attempts: list[dict[str, Any]] = []
        queue = list(queue)
        while queue:
            cand = queue.pop(0)
            if check.left() < NEEDS_S["train"] / (4 if check.smoke else 2):
                break
            cfg = self.config(cand)
            try:
                result = bench_train(
                    cfg,
                    workdir=self._dir.name,
                    compile_options=None,
                    memory_limit_gb=limit_gb,
                    buffers=10,
                    like=self.setup,
                    **self.timing,
                )
            except DoesNotFit as e:
                attempts.append({**cand, "compiled_peak_gb": e.peak_gb, "outcome": "does not fit"})
                check.log(f"train: {cand} needs {e.peak_gb:.1f} GB > {limit_gb:.1f} GB")
                queue = _refit(cand, e.peak_gb, limit_gb, queue)
                continue
            except Exception as e:  # an out-of-memory at run time is a miss of the plan, not a crash
                if "RESOURCE_EXHAUSTED" not in str(e) and "Out of memory" not in str(e):
                    raise
                attempts.append({**cand, "outcome": f"out of memory at run time: {str(e).splitlines()[0][:200]}"})
                check.log(f"train: {cand} ran out of memory")
                queue = [dict(cand, per_device_batch=cand["per_device_batch"] // 2)] + queue
                queue = [q for q in queue if q["per_device_batch"] >= 1]
                continue
            budget = memory_budget(
                self.setup.task,
                cfg,
                self.setup.abstract_state,
                self.setup.frozen,
                per_device_batch=cand["per_device_batch"],
                n_devices=self.n_dev,
                attention=self.attention,
            )
            attempts.append({**cand, "compiled_peak_gb": result["compiled_memory"]["peak_gb"], "outcome": "ran"})
            self.ran = {
                **result,
                "plan": self.plan,
                "attempts": attempts,
                "memory_limit_gb": limit_gb,
                "attention_impl": cfg.model.attention_impl,
                "budget": budget,
            }
            return self.ran
        raise RuntimeError(f"no train-step candidate fitted {limit_gb:.1f} GB in time; attempts: {attempts}")

    def close(self) -> None:
        self._dir.cleanup()


def _refit(cand: dict, peak_gb: float, limit_gb: float, queue: list[dict]) -> list[dict]:
    """Scale the batch of ``cand`` by what the compiler said (memory ~ linear in the batch) and retry first."""
    b = cand["per_device_batch"]
    new_b = int(b * 0.9 * limit_gb / peak_gb)
    if 1 <= new_b < b:
        return [dict(cand, per_device_batch=new_b)] + queue
    return queue


def infer_section(bench: InferBench, batch: int, *, with_vae: bool, warmup: int, iters: int, compile_options):
    row = bench.row(batch, with_vae=with_vae, warmup=warmup, iters=iters, compile_options=compile_options)
    timing = row["with_vae" if with_vae else "model"]
    return {
        "batch_size": batch,
        "with_vae": with_vae,
        "latency_ms_median": timing["median_s"] * 1e3,
        "latency_ms_p90": timing["p90_s"] * 1e3,
        "compile_s": row["compile_s"]["with_vae" if with_vae else "model"],
        "chunks_per_s": row["chunks_per_s"],
        "timing": timing,
    }


# ------------------------------------------------------------------------------------------------ the run
def run_check(
    out_dir: str,
    *,
    smoke: bool = False,
    deadline_s: float = 450.0,
    deadline_at: float | None = None,
    config: str = "configs/real.py",
    min_batch: int | None = None,
    max_batch: int | None = None,
    smoke_memory_gb: float = 2.0,
    compare_plans: bool | None = None,
) -> int:
    """Run every section; returns the exit status (0 all measured, 1 a section failed, 2 skipped / errors).

    The deadline: ``deadline_at`` (``time.time()`` seconds, e.g. from the launching script) or ``deadline_s`` from now.
    """
    deadline_at = time.time() + deadline_s if deadline_at is None else deadline_at
    check = Check(out_dir, smoke=smoke, deadline_at=deadline_at)
    runs: list[TrainRuns] = []

    def on_alarm(signum, frame):
        raise DeadlineExceeded("the deadline was reached")

    signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(max(1, int(check.left())))
    overrides = SMOKE_OVERRIDES if smoke else ()
    options = None  # the training loop's: fast XLA options with train.fast_compile (set in SMOKE_OVERRIDES)
    warmup, iters = (1, 2) if smoke else (2, 5)
    # Per-device batch 2 already gives the video DiT's matmuls 2 x 2 passes x 1,260 = 5,040 rows: a policy that
    # recomputes less at batch 2-3 beats one that recomputes the dense layers at batch 8.
    min_batch = min_batch or (1 if smoke else 2)
    max_batch = max_batch or (2 if smoke else 64)
    compare_plans = not smoke if compare_plans is None else compare_plans
    try:
        limit_gb = device_memory_gb(smoke_memory_gb) if not smoke else smoke_memory_gb
        env = check.run("env", lambda: env_section(limit_gb))
        check.log(f"env: {env['n_devices']} x {env['device_kind']} ({env['backend']}), jax {env['versions']['jax']}")
        per_device = 2 if smoke else 8
        base = load_config(config, overrides)
        attn = check.run("attention", lambda: bench_attention(base, per_device, warmup=warmup, iters=iters * 2))
        if attn is not None:
            print(format_attention(attn), flush=True)
        cudnn_failed = attn is not None and any("error" in row["cudnn"] for row in attn.values())
        impl = "xla" if cudnn_failed else None

        def train():
            runs.append(
                TrainRuns(
                    check, config, overrides, limit_gb, min_batch=min_batch, max_batch=max_batch,
                    attention_impl=impl, warmup=warmup, iters=iters,
                )
            )  # fmt: skip
            return runs[0].run(runs[0].plan)

        train_result = check.run("train", train)
        if train_result is not None:
            check.log(
                f"train: {train_result['step']['median_s'] * 1e3:.1f} ms/step at {train_result['per_device_batch']} "
                f"per device, MFU {train_result['mfu']}, compile {train_result['compile_s']:.1f} s"
            )
        infer_cfg = load_config(config, overrides + ((f"--config.model.attention_impl={impl}",) if impl else ()))
        bench: list[InferBench] = []  # made by the first infer section that runs (zero weights of the model)
        for name, b, vae in (("infer_b1", 1, False), ("infer_b8", 2 if smoke else 8, False), ("infer_vae_b1", 1, True)):

            def infer(b=b, vae=vae):
                bench[:] = bench or [InferBench(infer_cfg)]
                return infer_section(bench[0], b, with_vae=vae, warmup=warmup, iters=iters * 2, compile_options=options)

            check.run(name, infer)
        bench.clear()  # the inference weights (10 GB for the real model) leave the device before train_alt
        if not compare_plans:
            check.report["sections"]["train_alt"].update(status="not_requested", why="--smoke")
        elif runs and runs[0].ran is not None and runs[0].alternative():
            check.run("train_alt", lambda: runs[0].run(runs[0].alternative()))
        else:
            why = "no train result, or no other remat policy fits batch 1"
            check.report["sections"]["train_alt"].update(status="not_applicable", why=why)
        sections = check.report["sections"].values()
        complete = all(s["status"] in ("ok", "not_requested", "not_applicable") for s in sections)
        complete = complete and not cudnn_failed
        check.report["status"] = "ok" if complete else "incomplete"
        status = 0 if complete else 2
    except DeadlineExceeded:
        check.report["status"] = "deadline"
        status = 2
    except Exception as e:
        check.report["status"] = "failed"
        if check.report["failure"] is None:  # outside a section (the config)
            check.report["failure"] = {"section": None, "error": f"{type(e).__name__}: {e}"}
            check.log(f"FAILED: {check.report['failure']['error']}")
        status = 1
    finally:
        signal.alarm(0)
        for r in runs:
            r.close()
        check.report["finished"] = _now()
        check.write()
    failure = check.report["failure"]
    message = f"gpu_check {check.report['status']}: {os.path.join(out_dir, 'gpu_check.json')}"
    if failure:
        message += f" (first failure in {failure['section']}: {failure['error']})"
    print(message, file=sys.stderr if status else sys.stdout, flush=True)
    return status


# ------------------------------------------------------------------------------------------------ the table
def _fmt(x, spec: str = ".1f", unit: str = "") -> str:
    return "-" if x is None else f"{x:{spec}}{unit}"


def format_report(report: dict[str, Any]) -> str:
    """One Markdown table of every figure in ``report`` (sections not run say why)."""
    lines = [
        f"# gpu_check ({report['mode']}), {report['started']}: {report['status']}",
        "",
        "| section | figure | value |",
        "|---|---|---|",
    ]
    for name, sec in report["sections"].items():
        if sec["status"] != "ok":
            why = sec.get("why") or sec.get("error") or ""
            lines.append(f"| {name} | status | {sec['status']} {why} |")
            continue
        r = sec["result"]
        for figure, value in _figures(name, r):
            lines.append(f"| {name} | {figure} | {value} |")
    return "\n".join(lines)


def _figures(name: str, r: dict[str, Any]):
    if name == "env":
        yield (
            "device",
            f"{r['n_devices']} x {r['device_kind']} ({r['backend']}), {_fmt(r['memory_limit_gb'])} GB usable",
        )
        yield "versions", ", ".join(f"{k} {v}" for k, v in r["versions"].items() if v)
        yield "python", r["python"]
    elif name == "attention":
        for shape, row in r.items():
            for impl in ("cudnn", "xla"):
                f = row[impl]
                if "fwd_ms" in f:
                    value = (
                        f"fwd {f['fwd_ms']:.3f} ms, fwd+bwd {f['fwd_bwd_ms']:.3f} ms, "
                        f"rel err out {f['out_rel_err']:.1e} grad {f['grad_rel_err']:.1e}"
                    )
                else:
                    value = f.get("error") or f.get("why")
                yield f"{shape} {row['q_shape']} {impl}", value
    elif name in ("train", "train_alt"):
        s = r["step"]
        yield (
            "plan",
            (
                f"video remat {r['video_remat']}, head remat {r['head_remat']}, {r['per_device_batch']} per device "
                f"x {r['n_devices']} ({r['attention_impl']} attention)"
            ),
        )
        yield "step time median / p90", f"{s['median_s'] * 1e3:.1f} / {s['p90_s'] * 1e3:.1f} ms"
        yield "samples/s", _fmt(r["samples_per_s"], ".2f")
        yield "TFLOP/s per device (analytic)", _fmt(r["tflops_per_device"], ".1f")
        yield "MFU", "-" if r["mfu"] is None else f"{100 * r['mfu']:.1f} % of {r['peak_tflops']} TFLOP/s"
        yield "compile / init", f"{r['compile_s']:.1f} s / {r['init_s']:.1f} s"
        m = r["compiled_memory"] or {}
        yield (
            "memory per device",
            (
                f"compiled peak {_fmt(m.get('peak_gb'), '.2f')} GB, device peak {_fmt(r['peak_memory_gb'], '.2f')} GB, "
                f"analytic {r['budget']['total_gb']:.2f} GB"
            ),
        )
        yield (
            "attempts",
            "; ".join(
                f"{a['video_remat']}/{a['head_remat']} b{a['per_device_batch']}: {a['outcome']}" for a in r["attempts"]
            ),
        )
        if "unavailable" in r["buffers"]:
            yield "largest buffers", r["buffers"]["unavailable"]
        for buf in r["buffers"].get("top", [])[:5]:
            yield "largest buffer", f"{buf['gb']:.2f} GB `{buf['shape']}` {short_op(buf['op_name'], 100)}"
    elif name.startswith("infer"):
        yield (
            f"latency per chunk, batch {r['batch_size']}" + (" (with VAE encode)" if r["with_vae"] else ""),
            (
                f"median {r['latency_ms_median']:.2f} ms, p90 {r['latency_ms_p90']:.2f} ms; "
                f"compile {r['compile_s']:.1f} s"
            ),
        )
