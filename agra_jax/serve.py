"""Policy server: ``python -m agra_jax.serve --checkpoint=WORKDIR [--protocol=http|openpi] [--port 8000]``.

* ``--protocol=http`` (default): HTTP + msgpack-numpy, ``POST /infer`` (:mod:`agra_jax.serving.http`; client:
  :class:`agra_jax.serving.client.PolicyClient`);
* ``--protocol=openpi``: openpi's websocket protocol, for openpi-client's ``WebsocketClientPolicy`` and the
  LIBERO / ALOHA / DROID runners built on it (:mod:`agra_jax.serving.openpi`), with ``--obs_map`` translating
  their observation keys (:mod:`agra_jax.serving.keymap`).

Requests are validated and sampled by :mod:`agra_jax.serving.served_policy` within :mod:`agra_jax.serving.limits`
(``--max_batch``, ``--max_bytes``, ``--max_elements``, ``--workers``, ``--max_connections``, timeouts); every
served batch size is compiled before the port opens. Binds to localhost by default; ``--api_key`` (or
``$AGRA_SERVE_API_KEY``) makes clients send ``Authorization: Api-Key <key>``.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import sys

from agra_jax import cli
from agra_jax.policy import load_policy
from agra_jax.serving.http import HTTPPolicyServer
from agra_jax.serving.keymap import PRESETS, ObsMap
from agra_jax.serving.limits import Limits
from agra_jax.serving.openpi import OpenpiPolicyServer
from agra_jax.serving.served_policy import ServedPolicy

log = logging.getLogger("agra_jax.serve")
PROTOCOLS = ("http", "openpi")


def make_server(
    served: ServedPolicy,
    protocol: str = "http",
    host: str = "127.0.0.1",
    port: int = 8000,
    api_key: str | None = None,
    obs_map: ObsMap | None = None,
):
    """Bind a transport around ``served`` (``port=0``: a free port, see ``.port``); call ``.serve()``."""
    if protocol == "http":
        if obs_map is not None:
            raise ValueError("--obs_map applies to --protocol=openpi only")
        return HTTPPolicyServer(served, host, port, api_key)
    if protocol == "openpi":
        return OpenpiPolicyServer(served, obs_map, host, port, api_key)
    raise ValueError(f"--protocol {protocol!r} not in {PROTOCOLS}")


def _embodiment(value: str | None) -> str | int | None:
    return int(value) if value is not None and value.isdigit() else value


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    p = argparse.ArgumentParser(prog="python -m agra_jax.serve", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--protocol", choices=PROTOCOLS, default="http")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--seed", type=int, default=0, help="seed of the noise stream (requests may send their own)")
    p.add_argument("--api_key", default=os.environ.get("AGRA_SERVE_API_KEY") or None)
    p.add_argument("--obs_map", default=None, help=f"openpi: {sorted(PRESETS)}, a JSON file or inline JSON")
    p.add_argument("--embodiment", default=None, help="openpi: embodiment (name or id) of observations naming none")
    p.add_argument("--default_instruction", default=None, help="openpi: instruction of observations without one")
    p.add_argument("--max_requests", "--max-requests", type=int, default=None)
    Limits.add_arguments(p)
    args = p.parse_args(argv)
    given = sorted(k for k in ("obs_map", "embodiment", "default_instruction") if getattr(args, k) is not None)
    if args.protocol != "openpi" and given:
        p.error(f"--{', --'.join(given)} apply to --protocol=openpi only")
    try:
        limits = Limits.from_args(args)
        obs_map = None
        if args.protocol == "openpi":
            obs_map = ObsMap.load(args.obs_map, _embodiment(args.embodiment), args.default_instruction)
    except (ValueError, OSError) as err:  # a bad limit, map file or map
        p.error(str(err))
    try:
        loopback = ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        loopback = args.host == "localhost"
    if not loopback and args.api_key is None:
        log.warning("binding %s without --api_key: expose the policy server only on trusted networks", args.host)
    print(f"loading {args.checkpoint}", flush=True)
    served = ServedPolicy(load_policy(args.checkpoint), limits, args.seed)
    server = make_server(served, args.protocol, args.host, args.port, args.api_key, obs_map)
    scheme = "ws" if args.protocol == "openpi" else "http"
    print(
        f"ready: {args.protocol} on {scheme}://{args.host}:{server.port} (serving {args.checkpoint}; batch sizes "
        f"{list(served.batch_sizes)} compiled in {served.compile_s:.1f} s)",
        flush=True,
    )
    try:
        server.serve(args.max_requests)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


if __name__ == "__main__":
    cli.main(main)
