"""The one config loader of every command line (``train``, ``data.stats``, ``data.embed_text``, ``bench``) and
of the tests: ml_collections' ``config_flags``, with list fields overridable as JSON.

    --config=configs/real.py:variant=agra_l8 --config.train.batch_size=64 \
        --config.data.sources='[{"name": "robot", "format": "lerobot", "path": "/data/robot"}]'

``config_flags`` cannot override a list field (``data.sources``, ``mesh.rules``): this module registers a
parser that reads a JSON list for every list-typed field. Every other type keeps ml_collections' own parser
(``--config.data.image_size='(64, 96)'`` for a tuple, ``--config.train.allow_config_change=True`` for a bool).
A config file defines ``get_config(arg)``; ``arg`` is what follows ``:``. Configs come back locked, so a
misspelt field fails before anything is built. The shipped recipes (``agra_jax/configs/``) resolve from any
directory as ``real``, ``real.py``, ``configs/real.py`` or ``agra_jax/configs/real.py`` (:func:`resolve_config`).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from typing import Any

from absl import flags
from ml_collections import config_flags

from agra_jax.config.errors import ConfigError, MissingPathError

# The shipped recipes (package files, read by path: nothing here imports them).
RECIPES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
_RECIPE_DIRS = ("", "configs", os.path.join("agra_jax", "configs"))


def resolve_config(spec: str) -> str:
    """``PATH[:arg]`` with ``PATH`` an existing file as given, else a shipped recipe's file when ``PATH`` is
    ``NAME``, ``NAME.py``, ``configs/NAME.py`` or ``agra_jax/configs/NAME.py``; otherwise unchanged."""
    path, sep, arg = spec.partition(":")
    if os.path.isfile(path):
        return spec
    head, name = os.path.split(os.path.normpath(path))
    recipe = os.path.join(RECIPES, name if name.endswith(".py") else f"{name}.py")
    if head in _RECIPE_DIRS and os.path.isfile(recipe):
        return recipe + sep + arg
    return spec


class JsonListParser(flags.ArgumentParser):
    """``'[{"name": "robot", ...}, ...]'`` -> a list (JSON); a list (a config's own default) passes through."""

    def parse(self, argument: Any) -> list:
        if isinstance(argument, list | tuple):
            return list(argument)
        try:
            value = json.loads(argument)
        except json.JSONDecodeError as err:
            raise ValueError(
                f'expected a JSON list, e.g. \'[{{"name": "robot", "format": "lerobot", "path": "/data"}}]\''
                f" (double quotes, true/false): {err}"
            ) from None
        if not isinstance(value, list):
            raise ValueError(f"expected a JSON list, got {type(value).__name__}: {argument!r}")
        return value

    def flag_type(self) -> str:
        return "JSON list"


def _register() -> None:
    config_flags.register_flag_parser_for_type(list, JsonListParser())


def define_config(
    name: str = "config",
    default: str | None = None,
    help_string: str = "config file or recipe (demo | real | sim)[:args]; override fields with --config.a.b=value",
    *,
    flag_values: flags.FlagValues = flags.FLAGS,
    sys_argv: list[str] | None = None,
) -> flags.FlagHolder:
    """Define the ``--config`` flag of a command line (locked config, JSON list fields, overrides of fields the
    config lacks named before any is parsed)."""
    _register()
    holder = config_flags.DEFINE_config_file(
        name, default, help_string, flag_values=flag_values, lock_config=True, sys_argv=sys_argv
    )
    flag_values[name].parser = _CheckedFileParser(name, sys_argv)
    return holder


class _CheckedFileParser(config_flags.config_flags.ConfigFileFlagParser):
    """The config file parser, then a check that every ``--<name>.a.b`` on the command line names a field."""

    def __init__(self, name: str, sys_argv: list[str] | None):
        super().__init__(name=name, lock_config=True)
        self._argv = sys_argv

    def parse(self, path):
        spec = resolve_config(path)
        if not os.path.isfile(spec.partition(":")[0]):
            names = sorted(f[:-3] for f in os.listdir(RECIPES) if f.endswith(".py") and f != "__init__.py")
            raise MissingPathError(
                f"--{self.name}={path}: config file {spec.partition(':')[0]} not found (a file, or a shipped recipe: "
                f"{', '.join(names)})"
            )
        config = super().parse(spec)
        for arg in sys.argv if self._argv is None else self._argv:
            if arg.startswith(f"--{self.name}."):
                _check_field(config, arg[len(self.name) + 3 :].partition("=")[0])
        return config


def load_config(spec: str, overrides: Sequence[str] = ()):
    """``configs/demo.py[:arg]`` (or ``demo[:arg]``: :func:`resolve_config`) plus ``--config.a.b=value`` strings
    -> the locked config, parsed exactly as a command line parses them (tests and benchmarks load configs so)."""
    values = flags.FlagValues()
    argv = ["load_config", f"--config={spec}"]
    holder = define_config(flag_values=values, sys_argv=argv)
    _parse(values, argv)
    return apply_overrides(holder.value, overrides)


def apply_overrides(config, overrides: Sequence[str]):
    """Apply ``--config.a.b=value`` strings to an existing config (in place, with the command line's parsers)."""
    argv = ["apply_overrides", *(_flag(o) for o in overrides)]
    for item in argv[1:]:
        _check_field(config, item.removeprefix("--config.").partition("=")[0])
    values = flags.FlagValues()
    _register()
    config_flags.DEFINE_config_dict("config", config, flag_values=values, lock_config=False, sys_argv=argv)
    _parse(values, argv)
    return config


def _parse(values: flags.FlagValues, argv: list[str]) -> None:
    """Parse like a command line, but raise the config's own error (a ValueError naming the field or the file's
    failure) rather than absl's wrapper, for Python callers."""
    try:
        values(argv)
    except flags.IllegalFlagValueError as err:
        cause = err.__context__
        if isinstance(cause, ValueError):
            raise cause from err
        raise ConfigError(str(err)) from err


def _check_field(config, key: str) -> None:
    node = config
    for i, part in enumerate(key.split(".")):
        if not hasattr(node, "keys") or part not in node:
            known = sorted(node.keys()) if hasattr(node, "keys") else []
            where = ".".join(key.split(".")[:i]) or "the config"
            raise ConfigError(f"override --config.{key}: {where} has no field {part!r} (fields: {known})")
        node = node[part]


def _flag(item: str) -> str:
    """``a.b=v`` / ``config.a.b=v`` / ``--config.a.b=v`` -> ``--config.a.b=v``."""
    item = item.removeprefix("--").removeprefix("config.")
    if "=" not in item:
        raise ValueError(f"override {item!r}: expected --config.a.b=value")
    return f"--config.{item}"
