"""The CPU toy-world demo (``configs/demo.py``): its recipe (data preparation, closed-loop evaluation), the
builders of its shipped assets (``fit_vae``, ``pretrain_video`` -> ``assets/``) and its research probes
(``goal_oracle``, ``grounding``, ``reliance``). The simulator itself is :mod:`agra_jax.toyworld`."""
