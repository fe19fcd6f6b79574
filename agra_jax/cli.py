"""The shell of every entry point (``python -m agra_jax.<name>``): how a command ends when it refuses its input.

* bad input (:class:`~agra_jax.config.errors.ConfigError`, a flag absl or argparse cannot parse, absl's
  ``UsageError``) ends in one paragraph on stderr -- what is wrong, the field or file, what fixes it -- and exit
  code :data:`EXIT_BAD_INPUT` (2), as argparse's own refusals do;
* a fault the user must act on (:class:`~agra_jax.config.errors.FaultError`) ends the same way with
  :data:`EXIT_FAULT` (3);
* ``--help`` prints the usage and the flags and exits 0 (absl's help flags exit 1);
* ``AGRA_DEBUG=1`` or ``--debug`` (anywhere on the command line) shows the traceback instead.

Any other exception is a bug and keeps its traceback.

    if __name__ == "__main__":
        cli.main(main)        # argparse entry points: main(argv=None)
        cli.absl_main(main)   # absl entry points: app.run(main) with the flags parsed as above
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any, NoReturn

from absl import app, flags

from agra_jax.config.errors import ConfigError, FaultError

EXIT_BAD_INPUT = 2
EXIT_FAULT = 3
_HELP = {"--help": True, "-h": True, "-?": True, "--helpshort": True, "--helpfull": False}


def debug() -> bool:
    """Whether ``AGRA_DEBUG=1`` or ``--debug`` asked for tracebacks (``--debug`` is taken off ``sys.argv``)."""
    if "--debug" in sys.argv:
        sys.argv = [a for a in sys.argv if a != "--debug"]
        os.environ["AGRA_DEBUG"] = "1"
    return os.environ.get("AGRA_DEBUG", "") not in ("", "0")


def refuse(message: str, code: int = EXIT_BAD_INPUT) -> NoReturn:
    """End the command with ``message`` as one paragraph on stderr and exit ``code``."""
    sys.stdout.flush()
    sys.stderr.write(f"{_program()}: error: {message.strip()}\n(AGRA_DEBUG=1 or --debug shows the traceback)\n")
    sys.stderr.flush()
    raise SystemExit(code)


def _program() -> str:
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return "agra_jax" if spec is None else f"python -m {spec.name.removesuffix('.__main__')}"


def guarded(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` with bad input and faults turned into :func:`refuse` (unless :func:`debug`)."""

    def run(*args, **kwargs):
        if debug():
            return fn(*args, **kwargs)
        try:
            return fn(*args, **kwargs)
        except FaultError as err:
            refuse(str(err), EXIT_FAULT)
        except (ConfigError, app.UsageError) as err:
            refuse(f"{err} (see --help)" if isinstance(err, app.UsageError) else str(err))

    return run


def main(fn: Callable[..., Any]) -> NoReturn:
    """Run an argparse entry point's ``fn()`` (it parses ``sys.argv``); exit with its return code when it returns
    an int (a report it returns, e.g. a dict, means success)."""
    debug()
    code = guarded(fn)()
    raise SystemExit(code if isinstance(code, int) else 0)


def absl_main(fn: Callable[[list[str]], Any]) -> NoReturn:
    """``app.run(fn)``, with ``--help`` exiting 0 and flag errors refused like bad input (exit 2)."""
    debug()
    app.run(guarded(fn), flags_parser=_parse_flags)
    raise SystemExit(0)


def _usage(short: bool) -> NoReturn:
    """The entry point's docstring and its flags (those of agra_jax's modules; ``--helpfull``: all), exit 0."""
    text = [sys.modules["__main__"].__doc__ or f"usage: {_program()} [flags]\n", "\nflags:\n"]
    if short:
        by_module = flags.FLAGS.flags_by_module_dict()
        ours = [m for m in by_module if m.startswith("agra_jax") or m in (sys.argv[0], "__main__")]
        text += [flags.FLAGS.module_help(m) + "\n" for m in ours]
        text.append("  --debug: show the traceback of a refusal (or AGRA_DEBUG=1); --helpfull: every library's flags\n")
    else:
        text.append(flags.FLAGS.get_help() + "\n")
    sys.stdout.write("".join(text))
    raise SystemExit(0)


def _parse_flags(argv: list[str]) -> list[str]:
    for arg in argv[1:]:
        if arg in _HELP:
            _usage(short=_HELP[arg])
    try:
        return flags.FLAGS(argv)
    except flags.Error as err:
        if debug():
            raise
        cause = err.__context__  # a config file's own refusal (a misspelt field, a bad value) reads best bare
        refuse(str(cause) if isinstance(cause, ConfigError) else str(err))
