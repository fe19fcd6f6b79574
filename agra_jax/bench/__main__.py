"""Benchmarks: ``python -m agra_jax.bench <what> [options] [--config.a.b=value ...]``.

    train    [--config=configs/demo.py] [--compare-torch]   step time, samples/s, TFLOP/step, MFU;
             --compare-torch: the same step in the PyTorch reference, last line ``speedup_vs_torch: X.XX``
    memory   [--config=configs/real.py] [--devices=8,32] [--remat=none,save_attn,...] [--no-compile]
             AOT per-device memory of the train step on a mocked topology (fake CPU devices);
             --topology=v5p:2x4x4: compiled by libtpu for that TPU slice from this host (pip install ".[tpu-aot]");
             --real-devices: compile for the visible accelerators instead (on a GPU host)
             beside the analytic budget term by term and the compiled step's largest buffers (--buffers=N);
             global batch: the config's train.batch_size, or --per-device-batch x the mesh's batch shards
    infer    [--config=...] [--batch-sizes=1,8]   latency of sample_actions (1 video pass + 4 action steps);
             --topology=NAME: compile it for that TPU slice (memory and compile time, nothing timed)
    data     [--config=...] [--num-workers=N] [--consume=SAMPLES_PER_S]   loader rate vs step consumption
    vae      [--config=...]                        VAE encode clips/s
    check    --out=DIR [--smoke] [--deadline-s=S]  every GPU figure in one process (launch/gpu_check.sh)

train, memory and infer run on synthetic inputs of the config's shapes (``agra_jax.bench.synthetic``): they
need no dataset and none of grain, tensorflow, PyAV, tensorboardX or torch (``--compare-torch`` needs torch).

Config overrides use the training syntax (``--config.train.batch_size=4``). The persistent
compilation cache is on (``agra_jax.compile_cache``; ``AGRA_JAX_CACHE_DIR=off`` disables it).
``--json=PATH`` also writes the raw result. jax is imported only after the arguments are parsed,
so ``memory`` can set ``XLA_FLAGS`` for its fake devices.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys

from agra_jax import cli
from agra_jax.bench.check import run_check
from agra_jax.bench.compare_torch import compare_torch, format_compare
from agra_jax.bench.infer import bench_infer, format_infer
from agra_jax.bench.memory import bench_memory, format_memory
from agra_jax.bench.topology import INSTALL_HINT, have_libtpu
from agra_jax.bench.train import bench_train, format_train
from agra_jax.bench.vae import bench_vae, format_vae
from agra_jax.compile_cache import enable_compilation_cache
from agra_jax.config.loader import load_config

DEFAULT_CONFIG = {"train": "configs/demo.py", "memory": "configs/real.py", "infer": "configs/demo.py"}
COMMANDS = ("train", "memory", "infer", "data", "vae", "check")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m agra_jax.bench", description=__doc__.split("\n")[0])
    p.add_argument("what", choices=COMMANDS)
    p.add_argument("--config", default=None, help="config file[:arg] (default depends on <what>)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--json", default=None, help="also write the raw result here")
    p.add_argument("--compare-torch", action="store_true", help="train: also time the PyTorch reference")
    p.add_argument("--batch-size", type=int, default=None, help="train --compare-torch: batch (default: config's)")
    p.add_argument("--torch-threads", type=int, default=None, help="train --compare-torch: torch.set_num_threads")
    p.add_argument("--devices", default="8,32", help="memory: device counts to mock, comma-separated")
    p.add_argument("--remat", default=None, help="memory: video remat policies, comma-separated (default: config's)")
    p.add_argument("--head-remat", default=None, help="memory: the head's remat policy (default: the config's)")
    p.add_argument("--buffers", type=int, default=8, help="memory: list this many largest buffers (0: none)")
    p.add_argument("--per-device-batch", type=int, default=None, help="memory: batch per device (default: config's)")
    p.add_argument("--topology", default=None, help="memory, infer: compile for this TPU topology (libtpu AOT)")
    p.add_argument("--collectives", action="store_true", help="memory --topology: list the step's collectives")
    p.add_argument("--no-compile", action="store_true", help="memory: lower only")
    p.add_argument("--real-devices", action="store_true", help="memory: use the visible accelerators, no mock")
    p.add_argument("--batch-sizes", default="1,8", help="infer: batch sizes")
    p.add_argument("--num-workers", type=int, default=0, help="data: loader workers")
    p.add_argument("--consume", type=float, default=None, help="data: step consumption in samples/s")
    p.add_argument("--out", default=None, help="check: directory for gpu_check.json / gpu_check.md")
    p.add_argument("--smoke", action="store_true", help="check: the tiny CPU form (CI)")
    p.add_argument("--deadline-s", type=float, default=450.0, help="check: overall deadline in seconds from now")
    p.add_argument("--deadline-at", type=float, default=None, help="check: deadline as a Unix time (wins)")
    p.add_argument("--min-batch", type=int, default=None, help="check: smallest per-device batch worth a policy")
    p.add_argument("--max-batch", type=int, default=None, help="check: largest per-device batch tried")
    return p


def _split(argv: list[str]) -> tuple[list[str], list[str]]:
    overrides = [a for a in argv if a.startswith("--config.")]
    return [a for a in argv if not a.startswith("--config.")], overrides


def _memory_subprocesses(argv: list[str], counts: list[int]) -> int:
    """One process per mocked device count (the count is fixed when jax starts)."""
    rc = 0
    for n in counts:
        args = [a for a in argv if not a.startswith("--devices")] + [f"--devices={n}"]
        print(f"# {n} devices", flush=True)
        rc |= subprocess.call([sys.executable, "-m", "agra_jax.bench", *args])
    return rc


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    plain, overrides = _split(argv)
    args = _parser().parse_args(plain)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(name)s: %(message)s")
    if args.what == "check":
        if not args.out:
            _parser().error("check needs --out=DIR")
        if args.smoke:  # the CPU form: one host device, whatever accelerators or fake devices are configured
            os.environ["JAX_PLATFORMS"] = "cpu"
            flags = os.environ.get("XLA_FLAGS", "").split()
            os.environ["XLA_FLAGS"] = " ".join(f for f in flags if "force_host_platform_device_count" not in f)

        enable_compilation_cache()

        return run_check(
            args.out,
            smoke=args.smoke,
            deadline_s=args.deadline_s,
            deadline_at=args.deadline_at,
            config=args.config or "configs/real.py",
            min_batch=args.min_batch,
            max_batch=args.max_batch,
        )
    if args.topology and args.what not in ("memory", "infer"):
        _parser().error("--topology applies to memory and infer")
    if args.topology:  # the host runs on its CPU; libtpu only compiles (agra_jax.bench.topology)
        os.environ["JAX_PLATFORMS"] = "cpu"
        if not have_libtpu():
            print(f"bench {args.what} --topology={args.topology}: {INSTALL_HINT}", file=sys.stderr)
            return 2
    elif args.what == "memory":
        counts = [int(x) for x in args.devices.split(",") if x]
        if args.real_devices:
            counts = counts[:0]
        elif len(counts) > 1:
            return _memory_subprocesses(argv, counts)
        if counts:  # mock the topology with fake CPU devices
            os.environ["JAX_PLATFORMS"] = "cpu"
            flags = os.environ.get("XLA_FLAGS", "")
            os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={counts[0]}".strip()

    enable_compilation_cache()

    spec = args.config or DEFAULT_CONFIG.get(args.what)
    config = load_config(spec, overrides) if spec else None
    if args.what == "train" and args.compare_torch:
        result = compare_torch(
            config,
            batch_size=args.batch_size,
            warmup=args.warmup,
            iters=args.iters,
            torch_threads=args.torch_threads,
        )
        text = format_compare(result)
    elif args.what == "train":
        result = bench_train(config, warmup=args.warmup, iters=args.iters)
        text = format_train(result)
    elif args.what == "memory":
        if args.head_remat:
            with config.unlocked():
                config.model.head_remat = args.head_remat
        result = bench_memory(
            config,
            remat=tuple(args.remat.split(",")) if args.remat else None,
            per_device_batch=args.per_device_batch,
            compile=not args.no_compile,
            buffers=args.buffers,
            topology=args.topology,
            collectives=args.collectives,
        )
        text = format_memory(result)
        result = {"rows": result}
    elif args.what == "infer":
        sizes = tuple(int(x) for x in args.batch_sizes.split(","))
        result = bench_infer(config, batch_sizes=sizes, warmup=args.warmup, iters=args.iters, topology=args.topology)
        text = format_infer(result, config)
    elif args.what == "data":
        from agra_jax.bench.data import bench_loader, format_loader  # the loader: grain, PyAV (not on the GPU image)

        result = bench_loader(config, consume=args.consume, num_workers=args.num_workers, num_batches=args.iters)
        text = format_loader(result)
    else:
        result = bench_vae(config, iters=args.iters)
        text = format_vae(result)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2, default=str)
    print(text)
    return 0


if __name__ == "__main__":
    cli.main(main)
