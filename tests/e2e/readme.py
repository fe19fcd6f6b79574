"""The README's shell commands as the e2e tests read them: bash blocks per section, continuations joined,
placeholders substituted, and the laptop real path (:data:`TINY`) run as written. The manual (:func:`manual`) is
the README plus the sections of docs/ moved out of it (a heading with :data:`MOVED`), whose commands are tested
as the README's."""

from __future__ import annotations

import os
import re
import site
import socket
import subprocess

from tests.e2e import cli
from tests.helpers import REPO

TINY = "### Try the real path on your laptop"  # the section whose block runs verbatim, in order
MOVED = "(moved from the README"  # in the heading of a docs/ section holding what the README held before
PORT = "8000"  # the README's port; a run swaps in a free one (CI runs tests side by side)
# before the README's lines: each traced command with its start time; a server left by a failure stopped
PRELUDE = "PS4='+ [$(date +%T)] '\ntrap 'rc=$?; kill $(jobs -p) 2>/dev/null || true; exit $rc' EXIT\n"


def text() -> str:
    return (REPO / "README.md").read_text()


def manual() -> str:
    """The README, then each docs/*.md section moved from it (by file name; its heading holds :data:`MOVED`)."""
    parts = [text()]
    for doc in sorted((REPO / "docs").glob("*.md")):
        body = doc.read_text()
        parts += [section(body, m[0]) for m in re.finditer(rf"^#+ .*{re.escape(MOVED)}.*$", body, re.M)]
    return "\n".join(parts)


def section(readme: str, heading: str) -> str:
    """The text under ``heading`` up to the next heading of the same or a higher level."""
    start = readme.index(heading)
    level = heading.split()[0]
    nxt = re.compile(rf"^#{{1,{len(level)}}} ", re.M).search(readme, start + len(heading))
    return readme[start : nxt.start() if nxt else len(readme)]


def without_section(readme: str, heading: str) -> str:
    return readme.replace(section(readme, heading), "")


def commands(readme: str) -> list[str]:
    """Each command line of the ``bash`` blocks: continuations joined, comments after two spaces cut."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", readme, re.S):
        out += [line.split("  #")[0].strip() for line in re.sub(r"\\\n\s*", " ", block).splitlines() if line.strip()]
    return out


def substitute(text: str, subs: dict[str, str]) -> str:
    """Replace each placeholder where it stands alone (``DIR`` is not the tail of ``WORKDIR``)."""
    for placeholder, value in subs.items():
        text = re.sub(rf"(?<![A-Za-z_.-]){re.escape(placeholder)}(?![A-Za-z_.-])", value, text)
    return text


def free_port() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def tiny_commands() -> list[str]:
    """The laptop real path's commands, in the README's order."""
    return commands(section(text(), TINY))


def user_env(home: str) -> dict[str, str]:
    """:func:`cli.env` with ``HOME`` in the test run's tree, whose ``~/.cache/agra_jax/xla`` (the recipes' XLA
    cache) is the session's cache; user site-packages stay importable."""
    env = cli.env()
    cache = os.path.join(home, ".cache", "agra_jax", "xla")
    if not os.path.lexists(cache):
        os.makedirs(os.path.dirname(cache), exist_ok=True)
        os.symlink(cli.xla_cache(), cache)
    if os.path.isdir(site.getusersitepackages()):
        env["PYTHONPATH"] = os.pathsep.join([env["PYTHONPATH"], site.getusersitepackages()])
    env["HOME"] = home
    return env


def run_tiny(lines: list[str], inputs: str, workdir: str, log: str, timeout: float = 1800) -> str:
    """Run README command ``lines`` in one ``bash -e`` from a directory outside the checkout (``DIR`` ->
    ``inputs``, ``WORKDIR`` -> ``workdir``, the port -> a free one; a server left running is stopped at the
    end); the log's text."""
    script = substitute("\n".join(lines), {"WORKDIR": workdir, "DIR": inputs, PORT: free_port()})
    root = os.path.dirname(log)
    cwd = os.path.join(root, "cwd")
    os.makedirs(cwd, exist_ok=True)
    env = user_env(os.path.join(root, "home"))
    with open(log, "w") as fh:
        proc = subprocess.Popen(
            ["bash", "-euxo", "pipefail", "-c", PRELUDE + script],
            cwd=cwd,
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
        proc.log = log
        return cli.wait(proc, timeout)
