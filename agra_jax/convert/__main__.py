"""Weight conversion CLI.

    python -m agra_jax.convert to-torch --checkpoint=WORKDIR/checkpoints/STEP --out=DIR \\
        [--dtype=float32|bfloat16] [--video-format=diffusers|nvidia]
        -> DIR/video_dit/, DIR/vae/, DIR/policy/ (``agra_jax.torch_ref.policy.load_policy(DIR)``)
    python -m agra_jax.convert to-torch --src=CONVERTED_DIR --out=DIR [--dtype=...]
        -> a ``to-jax`` directory back to its public PyTorch layout (diffusers / transformers)
    python -m agra_jax.convert to-jax --kind=cosmos|dinov2|siglip|wan_vae --src=PATH --out=DIR \\
        [--set FIELD=VALUE ...]
        -> DIR/meta.json + DIR/params/ (orbax), accepted by the training config's ``init.*`` fields

``--set`` overrides a config field of the imported module (VALUE parsed as JSON when it parses, e.g.
``--set image_size=[224,224] --set pos_resize=antialias``).
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence

from agra_jax import cli
from agra_jax.config.errors import ConfigError
from agra_jax.convert import load_torch
from agra_jax.convert.export import export_weights
from agra_jax.convert.jax_params import load_converted, save_converted
from agra_jax.policy_export import export_policy

KINDS = ("cosmos", "dinov2", "siglip", "wan_vae")


def _overrides(pairs: Sequence[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {pair!r}: expected FIELD=VALUE, e.g. --set image_size=[224,224]")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out[key] = tuple(parsed) if isinstance(parsed, list) else parsed
    return out


def to_jax(kind: str, src: str, out: str, overrides: dict | None = None) -> str:
    """Convert PyTorch weights at ``src`` (strict) and save them with ``jax_params.save_converted``."""
    if kind not in KINDS:
        raise ValueError(f"--kind={kind!r} unknown; choose one of {list(KINDS)}")
    # stored losslessly in fp32; training casts to vae.dtype / target.dtype when it loads them
    defaults = {} if kind == "cosmos" else {"param_dtype": "float32"}
    module, variables = load_torch(kind, src, **(defaults | dict(overrides or {})))
    save_converted(out, kind, module.cfg, variables["params"])
    return out


def converted_to_torch(src: str, out: str, dtype: str = "float32") -> str:
    kind, cfg, params = load_converted(src)
    return export_weights(kind, params, cfg, out, dtype=dtype)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agra_jax.convert", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("to-torch", help="checkpoint (or to-jax directory) -> PyTorch files")
    source = t.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="a training checkpoint step dir (or a workdir: latest step)")
    source.add_argument("--src", help="a `to-jax` converted-weights directory")
    t.add_argument("--out", required=True)
    t.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    t.add_argument("--video-format", default="diffusers", choices=("diffusers", "nvidia"))
    j = sub.add_parser("to-jax", help="public PyTorch weights -> a JAX converted-weights directory")
    j.add_argument("--kind", required=True, help=f"one of {', '.join(KINDS)}")
    j.add_argument("--src", required=True, help="safetensors file / directory / torch .pt/.pth")
    j.add_argument("--out", required=True)
    j.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override")
    args = parser.parse_args(argv)
    if args.src is not None and not os.path.exists(args.src):
        parser.error(f"--src={args.src}: no such file or directory")

    if args.command == "to-jax":
        if args.kind not in KINDS:
            parser.error(f"--kind={args.kind!r} unknown; choose one of {list(KINDS)}")
        print(to_jax(args.kind, args.src, args.out, _overrides(args.set)))
    elif args.checkpoint:
        dirs = export_policy(args.checkpoint, args.out, dtype=args.dtype, video_format=args.video_format)
        print(json.dumps(dirs, indent=2))
    else:
        print(converted_to_torch(args.src, args.out, args.dtype))
    return 0


if __name__ == "__main__":
    cli.main(main)
