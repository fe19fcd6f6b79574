"""The paper's diagnostics (§3.2, §4.2) on a trained checkpoint; the CLI is ``python -m agra_jax.analyze``.

``metrics`` (Attention-in-Mask, Centroid Error, Matched Sensitivity Ratio, PCA, CKA; pure numpy),
``data`` (samples and ground-truth masks), ``forward`` (the inference passes split into stages),
``attention``, ``intervene``, ``pca``, ``future`` (one command each), ``render`` (PNG/mp4 helpers).
"""
