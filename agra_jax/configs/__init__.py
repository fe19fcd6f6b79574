"""The shipped recipes (``get_config(arg)`` files): ``demo`` (CPU toy world), ``real`` (the paper's real-robot
recipe), ``sim`` (RoboCasa GR1). ``--config=real``, ``--config=configs/real.py`` and
``--config=agra_jax/configs/real.py`` name the same file from any directory (``agra_jax.config.loader``)."""
