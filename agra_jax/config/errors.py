"""The configuration errors of agra_jax: one :class:`ConfigError` (a ``ValueError``) and its kinds.

Every message names the field (``data.sources[0].format``, ``init.vae``) or the file it is about. This
module imports nothing, so every layer (models, data, convert, training, ...) can raise them.
"""


class ConfigError(ValueError):
    """A configuration field holds an impossible value; the message names the field."""


class MissingInputError(ConfigError):
    """A run would start a model part from random weights (or without its text cache) without being told to."""


class MissingPathError(ConfigError, FileNotFoundError):
    """A file or directory named by a flag or a field is not there (or is not what it must be); the message names
    the flag or field and the path."""


class ConfigChangedError(ConfigError):
    """A rerun on a workdir whose latest checkpoint was written with another config (the message lists the diff)."""


class InputChangedError(ConfigError):
    """A weights / cache / stats file differs from the one a checkpoint was trained with (the message names it)."""


class FaultError(RuntimeError):
    """A fault the user must act on, not a bad input: no intact checkpoint left, a full disk. Entry points
    end it in one paragraph with exit code 3 (bad input, a :class:`ConfigError`, exits 2)."""
