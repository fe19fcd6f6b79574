"""The CPU toy-world demo (``configs/demo.py``): its recipe (data preparation, closed-loop evaluation), the
builders of its shipped assets (``fit_vae``, ``pretrain_video`` -> ``assets/``) and its research probes
(``goal_oracle``, ``grounding``, ``reliance``). The simulator itself is :mod:`agra_jax.toyworld`."""

import os

# The shipped assets (``assets/``): the micro VAE (``fit_vae``) and the toy-world video DiT (``pretrain_video``), as
# paths only, so the demo config names them without importing their builders (the lean benchmark imports).
MICRO_VAE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "micro_vae")
MICRO_COSMOS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "micro_cosmos")
