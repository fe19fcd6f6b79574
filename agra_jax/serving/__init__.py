"""Serving a trained policy: request checks and sampling (``served_policy``), limits, the observation-key map,
the HTTP + msgpack and openpi websocket transports, the Python client and a soak driver. The command line is
``python -m agra_jax.serve``."""
