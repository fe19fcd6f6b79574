"""Every ``python -m agra_jax...`` command line of the README's bash blocks, run (issue 24 item 7).

Placeholders become the miniature fixtures (``WORKDIR``: the toy-world demo run for the toy-world tools, the
``configs/real.py:scale=tiny`` run for the real path; ``DIR``: a fresh directory; ``/weights/...`` and
``/data/...``: :mod:`tests.e2e.layouts`'s directories); ``configs/real.py`` / ``sim.py`` get ``scale=tiny``; the
extra arguments of :data:`BOUNDED` shrink steps and episodes (a later flag wins). ``serve`` is started, asked
once and stopped. A README command the table does not know, or a table entry the README lost, fails the test.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
import shlex
import socket

import numpy as np
import pytest

from agra_jax.data.synthetic import TASKS
from tests.e2e import cli
from tests.helpers import REPO, once_per_run, rel_err


def readme_commands(text: str) -> list[list[str]]:
    """The ``python -m agra_jax...`` (and ``tests.e2e.layouts``) lines of the ``bash`` blocks, continuations joined,
    comments cut, as argv."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in re.sub(r"\\\n\s*", " ", block).splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith(("python -m agra_jax", "python -m tests.e2e")):
                out.append(shlex.split(line)[1:])
    return out


def command_key(argv: list[str]) -> str:
    """``agra_jax.analyze pca``, ``agra_jax.train real.py``, ``agra_jax.eval --data``: what names a command."""
    sub = argv[2] if len(argv) > 2 and not argv[2].startswith("-") else ""
    config = next((a.split("=", 1)[1].split(":")[0] for a in argv if a.startswith("--config=")), "")
    data = "--data" if any(a.startswith("--data=") for a in argv) else ""
    return " ".join(p for p in (argv[1], sub, os.path.basename(config), data) if p)


@dataclasses.dataclass(frozen=True)
class Bounded:
    context: str  # "toy": WORKDIR is the demo run; "real": the scale=tiny real run; "": no WORKDIR
    extra: tuple[str, ...] = ()  # appended; {robot}, {stats}, {cache} are filled in
    expect: tuple[str, ...] = ()  # files the command writes (placeholders allowed)
    timeout: float = 600


TOY_TRAIN = (
    "--config.toyworld.episodes=4",
    "--config.toyworld.eval_episodes=1",
    '--config.toyworld.eval_splits=("id",)',
    "--config.train.num_steps=2",
    "--config.train.checkpoint_every=2",
    "--config.train.batch_size=2",
    "--config.train.fast_compile=True",
    "--config.train.compilation_cache={cache}",
)
ROBOT_SOURCES = '--config.data.sources=[{{"name": "robot", "format": "lerobot", "path": "{robot}"}}]'
# Producers first (their WORKDIR feeds the rest), in this order.
TOY_PRODUCER, REAL_PRODUCERS = "agra_jax.train demo.py", ("agra_jax.data.stats", "agra_jax.data.embed_text",
                                                         "agra_jax.train real.py")  # fmt: skip
BOUNDED: dict[str, Bounded] = {
    "agra_jax.train demo.py": Bounded("toy", TOY_TRAIN, ("WORKDIR/checkpoints/2/params", "WORKDIR/eval")),
    "agra_jax.data.stats": Bounded("real", (), ("WORKDIR/stats.json",)),
    "agra_jax.data.embed_text": Bounded("real", ("--max_length=64",), ("WORKDIR/text/embeddings.npy",)),
    "agra_jax.train real.py": Bounded(
        "real",
        ("--config.train.num_steps=2", "--config.train.checkpoint_every=2", "--config.train.compilation_cache={cache}"),
        ("WORKDIR/checkpoints/2/params", "WORKDIR/config.json"),
    ),  # fmt: skip
    "tests.e2e.layouts": Bounded("", (), ("DIR/layouts.json", "DIR/cosmos/config.json", "DIR/qwen/tokenizer.json")),
    "agra_jax.toyworld": Bounded("", ("--episodes=2",), ("DIR/meta/info.json",)),
    "agra_jax.demo.fit_vae": Bounded("", ("--steps=2", "--episodes=2", "--batch=2"), ("DIR/config.json",)),
    "agra_jax.demo.pretrain_video": Bounded(
        "",
        (
            "--steps=2",
            "--episodes=2",
            "--set=--config.train.fast_compile=True",
            "--set=--config.train.batch_size=2",
            "--set=--config.train.compilation_cache={cache}",
        ),
        ("DIR/config.json",),
    ),  # fmt: skip
    "agra_jax.demo.grounding": Bounded("toy", ("--train_scenes=8", "--test_scenes=4")),
    "agra_jax.demo.goal_oracle": Bounded("", ("--episodes=4", "--steps=2", "--eval_episodes=1")),
    "agra_jax.convert to-torch": Bounded(
        "real", (), ("DIR/video_dit/config.json", "DIR/vae/config.json", "DIR/policy")
    ),
    "agra_jax.convert to-jax": Bounded("", (), ("DIR/meta.json",)),
    "agra_jax.eval": Bounded("toy", ("--episodes=1", "--closed_loop_episodes=1"), ("WORKDIR/eval/eval_offline.json",)),
    "agra_jax.eval --data": Bounded("real", ("--episodes=2",), ("WORKDIR/eval/eval_offline.json",)),
    "agra_jax.analyze attention": Bounded("toy", ("--samples=1",), ("DIR/attention.json",)),
    "agra_jax.analyze intervene": Bounded("toy", ("--samples=2", "--chunk=8"), ("DIR/intervene.json",)),
    "agra_jax.analyze pca": Bounded("toy", ("--samples=1",), ("DIR/pca.json",)),
    "agra_jax.analyze future": Bounded("toy", ("--samples=1", "--steps=1"), ("DIR/future.json",)),
    "agra_jax.analyze text-attention": Bounded("toy", ("--samples=1",), ("DIR/text-attention.json",)),
    "agra_jax.serve": Bounded("real"),  # started, asked for actions, stopped (test_serve_command)
    "agra_jax.bench train": Bounded("", ("--warmup=1", "--iters=1", "--batch-size=2"), timeout=1200),
    "agra_jax.bench memory real.py": Bounded("", ()),
    "agra_jax.bench infer": Bounded("", ("--batch-sizes=1", "--warmup=1", "--iters=1")),
    "agra_jax.bench data real.py": Bounded("real", (ROBOT_SOURCES, "--config.data.stats_path={stats}", "--iters=2")),
    "agra_jax.bench vae demo.py": Bounded("", ("--iters=1",)),
}
COMMANDS = {command_key(argv): argv for argv in readme_commands((REPO / "README.md").read_text())}
WEIGHTS = {  # README placeholder -> tests.e2e.layouts key
    "/weights/Cosmos-Predict2.5-2B/transformer": "cosmos",
    "/weights/Wan2.1-T2V-1.3B-Diffusers/vae": "wan_vae",
    "/weights/dinov2-large": "dinov2",
    "/weights/Cosmos-Reason1-7B": "qwen",
    "/weights/Qwen2.5-VL-7B-Instruct": "qwen",
    "/data/robot": "robot",
}


def test_readme_and_table_list_the_same_commands():
    """A README command needs a bounded form here; an entry here needs its README command."""
    assert COMMANDS, "no `python -m agra_jax` command found in the README's bash blocks"
    assert len(COMMANDS) == len(readme_commands((REPO / "README.md").read_text())), "two README commands share a key"
    assert sorted(set(COMMANDS) - set(BOUNDED)) == [], "README commands without a bounded form in BOUNDED"
    assert sorted(set(BOUNDED) - set(COMMANDS)) == [], "BOUNDED entries whose command left the README"


def substitute(text: str, subs: dict[str, str]) -> str:
    """Replace each placeholder where it stands alone (``DIR`` is not the tail of ``WORKDIR``)."""
    for placeholder, value in subs.items():
        text = re.sub(rf"(?<![A-Za-z_.-]){re.escape(placeholder)}(?![A-Za-z_.-])", value, text)
    return text


def bounded_argv(key: str, subs: dict[str, str], fill: dict[str, str]) -> list[str]:
    """The README's argv for ``key`` with placeholders replaced, configs shrunk, the extra arguments appended."""
    out = [re.sub(r"^(--config=configs/(?:real|sim)\.py)(:?)(.*)$", _tiny, substitute(a, subs)) for a in COMMANDS[key]]
    left = [a for a in out if re.search(r"WORKDIR|(?<![A-Za-z])DIR(?![A-Za-z])|/weights/|/data/", a)]
    assert not left, f"README command {key!r}: placeholders the test does not know: {left}"
    return [*out, *(e.format(**fill) for e in BOUNDED[key].extra)]


def _tiny(match: re.Match) -> str:
    base, _, arg = match.groups()
    return f"{base}:{arg},scale=tiny" if arg else f"{base}:scale=tiny"


@pytest.fixture(scope="session")
def places(miniature, tmp_path_factory) -> dict:
    """Placeholder -> path for every context, plus the values the extra arguments use (once per test run)."""
    return once_per_run(tmp_path_factory, "readme", lambda root: _places(miniature, pathlib.Path(root)))


def _places(miniature: dict[str, str], root: pathlib.Path) -> dict:
    instructions = root / "instructions.json"  # a user's list of the data's instructions
    instructions.write_text(json.dumps(TASKS))
    common = {p: miniature[k] for p, k in WEIGHTS.items()} | {"/data/instructions.json": str(instructions)}
    toy, real = str(root / "toy"), str(root / "real")
    fill = {"cache": cli.xla_cache(), "robot": miniature["robot"], "stats": f"{real}/stats.json"}
    return {"root": str(root), "common": common, "toy": toy, "real": real, "fill": fill}


def run_key(key: str, places: dict, out_dir: str) -> str:
    spec = BOUNDED[key]
    workdir = places[spec.context] if spec.context else ""
    subs = dict(places["common"], **{"/tmp/agra_demo": places["toy"], "DIR": out_dir})
    if workdir:
        subs = {"WORKDIR": workdir, **subs}
    argv = bounded_argv(key, subs, places["fill"])
    log = os.path.join(places["root"], "logs", key.replace(" ", "_") + ".log")
    output = cli.run(argv, log, timeout=spec.timeout)
    for path in (substitute(p, {"WORKDIR": workdir, "DIR": out_dir}) for p in spec.expect):
        assert os.path.exists(path), f"{key}: {path} not written\n{cli.tail(log)}"
    return output


@pytest.fixture(scope="session")
def toy_workdir(places, tmp_path_factory):
    """The README's demo command, bounded: the toy-world WORKDIR of the demo tools (once per test run)."""

    def produce(unused: str) -> str:
        run_key(TOY_PRODUCER, places, unused)
        return places["toy"]

    return once_per_run(tmp_path_factory, "readme_toy", produce)


@pytest.fixture(scope="session")
def real_workdir(places, tmp_path_factory):
    """The README's stats, embed_text and real training commands, in that order: the real path's WORKDIR (once
    per test run)."""

    def produce(unused: str) -> str:
        for key in REAL_PRODUCERS:
            run_key(key, places, unused)
        return places["real"]

    return once_per_run(tmp_path_factory, "readme_real", produce)


@pytest.mark.parametrize("key", [TOY_PRODUCER, *REAL_PRODUCERS])
def test_producers(key, request):
    """The commands that make a WORKDIR ran (their fixture) and wrote what the README says."""
    request.getfixturevalue("toy_workdir" if key == TOY_PRODUCER else "real_workdir")


CONSUMERS = sorted(k for k in BOUNDED if k not in (TOY_PRODUCER, *REAL_PRODUCERS, "agra_jax.serve"))


@pytest.mark.parametrize("key", CONSUMERS)
def test_readme_command_runs(key, places, request, tmp_path):
    context = BOUNDED[key].context
    if context:
        request.getfixturevalue(f"{context}_workdir")
    run_key(key, places, str(tmp_path / "out"))


def test_serve_command(places, real_workdir):
    """The README's serve line on the real-path WORKDIR: it answers ``/infer`` for an instruction of the data."""
    from agra_jax.serving.client import PolicyClient

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    subs = {"WORKDIR": real_workdir, **places["common"]}
    argv = [a if a != "8000" else str(port) for a in bounded_argv("agra_jax.serve", subs, places["fill"])]
    assert str(port) in argv, "the README's serve line no longer has `--port 8000`"
    proc = cli.start(argv, os.path.join(places["root"], "logs", "serve.log"))
    try:
        cli.wait_for_http(f"http://127.0.0.1:{port}/healthz", proc)
        client = PolicyClient(port=port)
        meta = client.metadata()
        request = {
            "image": np.zeros((*meta["image_size"], 3), np.uint8),
            "state": np.zeros(meta["embodiments"]["robot"]["state_dim"], np.float32),
            "instruction": meta["instructions"][0],
            "embodiment": "robot",
        }
        actions = client.infer(request, seed=0)["actions"]
        assert actions.shape == (meta["action_horizon"], meta["embodiments"]["robot"]["action_dim"])
        assert np.isfinite(actions).all()
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def test_readme_policy_parity_block(real_workdir, places, tmp_path):
    """The README's Python block comparing the JAX and the exported PyTorch policy runs as written (WORKDIR: the
    real-path run; DIR: its fp32 ``to-torch`` export) and the two agree as it says."""
    blocks = re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.S)
    block = next((b for b in blocks if "load_torch_policy" in b), None)
    assert block, "the README lost its JAX-vs-PyTorch policy block"
    export = str(tmp_path / "export")
    cli.run(["-m", "agra_jax.convert", "to-torch", f"--checkpoint={real_workdir}", f"--out={export}"], f"{export}.log")
    *body, last = substitute(block, {"WORKDIR": real_workdir, "DIR": export}).strip().splitlines()
    namespace: dict = {}
    exec("\n".join(body), namespace)  # noqa: S102 -- the README's own code
    jax_actions, torch_actions = eval(last.split("  #")[0], namespace)  # noqa: S307
    err = rel_err(torch_actions, jax_actions)
    print(f"\nREADME block, PyTorch vs JAX policy (scale=tiny real run): action rel err {err:.2e}")
    assert np.isfinite(jax_actions).all() and err < 1e-5
