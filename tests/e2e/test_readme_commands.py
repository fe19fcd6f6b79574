"""Every ``python -m agra_jax...`` command line of the README's bash blocks, and of the docs/ sections moved from
it (``readme.manual``), run (issue 24 item 7; issue 33 items 1, 8).

The laptop real path (``readme.TINY``) runs as written, in order, from outside the checkout, ``DIR`` and
``WORKDIR`` substituted (and the port: a free one): :func:`test_tiny_real_path`. Every other command runs alone:
placeholders become the miniature fixtures (``WORKDIR``: the toy-world demo run for the toy-world tools, the
``configs/real.py:scale=tiny`` run for the real path; ``DIR``: a fresh directory; ``/weights/...`` and
``/data/...``: the layouts tool's directories); ``configs/real.py`` / ``sim.py`` get ``scale=tiny``; the extra
arguments of :data:`BOUNDED` shrink steps and episodes (a later flag wins). ``serve`` is started, asked once and
stopped. A manual command the table does not know, or a table entry the manual lost, fails the test.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
import shlex

import numpy as np
import pytest

from tests.e2e import cli, readme
from tests.e2e.readme import substitute
from tests.helpers import config_file, once_per_run, rel_err


def readme_commands(text: str) -> list[list[str]]:
    """The ``python -m agra_jax...`` lines of the ``bash`` blocks outside the laptop real path, as argv."""
    lines = readme.commands(readme.without_section(text, readme.TINY))
    return [shlex.split(line)[1:] for line in lines if line.startswith("python -m agra_jax")]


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
TOY_PRODUCER, REAL_PRODUCERS = "agra_jax.train demo.py", ("agra_jax.data.stats", "agra_jax.data.embed_text real.py",
                                                         "agra_jax.train real.py")  # fmt: skip
BOUNDED: dict[str, Bounded] = {
    "agra_jax.train demo.py": Bounded("toy", TOY_TRAIN, ("WORKDIR/checkpoints/2/params", "WORKDIR/eval")),
    "agra_jax.data.stats": Bounded("real", (), ("WORKDIR/stats.json",)),
    "agra_jax.data.embed_text real.py": Bounded("real", (), ("WORKDIR/text/embeddings.npy",)),
    "agra_jax.train real.py": Bounded(
        "real", ("--config.train.compilation_cache={cache}",), ("WORKDIR/checkpoints/4/params", "WORKDIR/config.json")
    ),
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
    # the tiny recipe on a 4-chip slice at batch 4 (1 per chip), asserted by test_fit_command
    "agra_jax.bench memory real.py": Bounded("", ("--topology=v5p:2x2x1", "--config.train.batch_size=4")),
    "agra_jax.bench infer": Bounded("", ("--batch-sizes=1", "--warmup=1", "--iters=1")),
    "agra_jax.bench data real.py": Bounded("real", (ROBOT_SOURCES, "--config.data.stats_path={stats}", "--iters=2")),
    "agra_jax.bench vae demo.py": Bounded("", ("--iters=1",)),
}
MANUAL = readme.manual()  # the README and the docs/ sections moved from it
COMMANDS = {command_key(argv): argv for argv in readme_commands(MANUAL)}
WEIGHTS = {  # README placeholder -> agra_jax.layouts key
    "/weights/Cosmos-Predict2.5-2B/transformer": "cosmos",
    "/weights/Wan2.1-T2V-1.3B-Diffusers/vae": "wan_vae",
    "/weights/dinov2-large": "dinov2",
    "/weights/Cosmos-Reason1-7B": "qwen",
    "/weights/Qwen2.5-VL-7B-Instruct": "qwen",
    "/data/robot": "robot",
}


def test_readme_and_table_list_the_same_commands():
    """A manual command needs a bounded form here; an entry here needs its command in the manual."""
    assert COMMANDS, "no `python -m agra_jax` command found in the README's bash blocks"
    assert len(COMMANDS) == len(readme_commands(MANUAL)), "two manual commands share a key"
    assert sorted(set(COMMANDS) - set(BOUNDED)) == [], "manual commands without a bounded form in BOUNDED"
    assert sorted(set(BOUNDED) - set(COMMANDS)) == [], "BOUNDED entries whose command left the README and docs/"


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
    common = {p: miniature[k] for p, k in WEIGHTS.items()}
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
def tiny_path(miniature, tmp_path_factory) -> dict[str, str]:
    """The laptop real path as written, in order, after its layouts line (the ``miniature`` fixture ran that one,
    ``DIR`` its output): ``{workdir, log}`` (once per test run)."""

    def produce(root: str) -> dict[str, str]:
        inputs = os.path.dirname(miniature["robot"])
        out = {"workdir": os.path.join(root, "work"), "log": os.path.join(root, "tiny_path.log")}
        readme.run_tiny(readme.tiny_commands()[1:], inputs, out["workdir"], out["log"])
        return out

    return once_per_run(tmp_path_factory, "readme_tiny", produce)


TINY_STEPS = {"video_only": 3, "joint": 4, "head_finetune": 2}  # configs/real.py TINY_STAGE_STEPS


def test_tiny_real_path(tiny_path):
    """Every stage checkpointed, eval's json, an action chunk from the served policy, the PyTorch export."""
    work = tiny_path["workdir"]
    for stage, step in TINY_STEPS.items():
        assert os.path.isdir(f"{work}/{stage}/checkpoints/{step}/params"), f"{stage}: no checkpoint at step {step}"
    with open(f"{work}/head_finetune/eval/eval_offline.json") as fh:
        assert np.isfinite(json.load(fh)["offline"]["normalized"]["mse"])
    for path in ("video_dit/config.json", "vae/config.json", "policy"):
        assert os.path.exists(f"{work}/torch/{path}"), f"to-torch wrote no {path}"
    with open(tiny_path["log"]) as fh:
        log = fh.read()
    client = re.search(r"^\+ (?:\[[\d:]+\] )?python -c .*?\n(\[\[.*?\]\])\n", log, re.S | re.M)
    assert client, f"the client printed no action chunk\n{cli.tail(tiny_path['log'])}"
    actions = np.array([[float(x) for x in row.split()] for row in re.findall(r"\[([^\[\]]+)\]", client[1])])
    horizon = config_file("real", "scale=tiny").data.action_horizon
    assert actions.shape == (horizon, 4) and np.isfinite(actions).all()  # K x the LeRobot set's 4 action dims


@pytest.fixture(scope="session")
def real_workdir(places, tiny_path, tmp_path_factory):
    """The README's stats, embed_text and real training commands, in that order: the real path's WORKDIR (once
    per test run; after the laptop path, whose compiled programs the persistent cache then holds)."""

    def produce(unused: str) -> str:
        for key in REAL_PRODUCERS:
            run_key(key, places, unused)
        return places["real"]

    return once_per_run(tmp_path_factory, "readme_real", produce)


@pytest.mark.parametrize("key", [TOY_PRODUCER, *REAL_PRODUCERS])
def test_producers(key, request):
    """The commands that make a WORKDIR ran (their fixture) and wrote what the README says."""
    request.getfixturevalue("toy_workdir" if key == TOY_PRODUCER else "real_workdir")


FIT = "agra_jax.bench memory real.py"
CONSUMERS = sorted(k for k in BOUNDED if k not in (TOY_PRODUCER, *REAL_PRODUCERS, "agra_jax.serve", FIT))


@pytest.mark.parametrize("key", CONSUMERS)
def test_readme_command_runs(key, places, request, tmp_path):
    context = BOUNDED[key].context
    if context:
        request.getfixturevalue(f"{context}_workdir")
    run_key(key, places, str(tmp_path / "out"))


FIT_ROW_KEYS = {
    "topology", "chips", "mesh", "remat", "head_remat", "attention", "per_device_batch", "argument_gb",
    "output_gb", "temp_gb", "peak_gb", "hbm_gb", "fits", "compile_s", "buffers",
}  # fmt: skip


@pytest.mark.slow  # the tiny real step through the TPU compiler (~2-4 min on 2 cores)
def test_fit_command(tmp_path):
    """The README's "does the run fit" line, on the tiny recipe for a 4-chip v5p slice: libtpu compiles the train
    step from this CPU host and the JSON rows say what it needs per chip (issue 32 items 1 and 6)."""
    from agra_jax.bench.topology import INSTALL_HINT, have_libtpu

    if not have_libtpu():
        if os.environ.get("AGRA_REQUIRE_LIBTPU") == "1":
            pytest.fail(f"AGRA_REQUIRE_LIBTPU=1 but {INSTALL_HINT}")
        pytest.skip(INSTALL_HINT)
    out = tmp_path / "rows.json"
    log = cli.run([*bounded_argv(FIT, {}, {}), f"--json={out}"], str(tmp_path / "fit.log"), timeout=1200)
    assert "Traceback" not in log and "libtpu_init_utils" not in log  # libtpu starts quietly
    (row,) = json.loads(out.read_text())["rows"]
    assert FIT_ROW_KEYS <= set(row), FIT_ROW_KEYS - set(row)
    assert row["topology"] == "v5p:2x2x1" and row["chips"] == 4 and row["hbm_gb"] == 95.0
    assert row["mesh"] == {"data": 1, "fsdp": 4, "tensor": 1, "context": 1}  # the tiny recipe's fsdp=-1
    assert row["per_device_batch"] == 1 and row["remat"] == "save_attn"  # the config's own batch and policy
    assert 0 < row["peak_gb"] <= row["hbm_gb"] and row["fits"] is True
    assert row["sum_gb"] == pytest.approx(row["argument_gb"] + row["output_gb"] - row["alias_gb"] + row["temp_gb"])
    assert row["peak_source"] == "compiler" and 0 < row["peak_gb"] <= row["sum_gb"]  # libtpu reports its peak
    assert row["buffers"]["top"] and "train_step" in row["buffers"]["top"][0]["op_name"]  # the TPU's assignment
    if not row["buffers"].get("cached"):  # a real compile: libtpu's log of it, as far as libtpu has flushed it
        stages = row["libtpu"].get("stages_s", {})
        assert set(stages) <= {"HLO_PASSES", "BACKEND_PASSES", "CODE_GENERATION", "END_TO_END"}
        assert all(0 < v <= row["compile_s"] for v in stages.values()), stages
    assert "v5p:2x2x1 (4 chips)" in log


def test_serve_command(places, real_workdir):
    """The README's serve line on the real-path WORKDIR: it answers ``/infer`` for an instruction of the data."""
    from agra_jax.serving.client import PolicyClient

    port = readme.free_port()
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


# The bounds the README's export section states (docs/performance.md: measured 1.2-3.5e-6 and 0.9-4.0e-3 over 3
# seeds, 2026-12-22).
PARITY = {"float32": 1e-5, "bfloat16": 1e-2}


def test_readme_policy_parity_block(tiny_path, tmp_path):
    """The README's Python block comparing the JAX and the exported PyTorch policy runs as written (WORKDIR: the
    laptop path's last stage; DIR: its ``to-torch`` export, fp32 as the README's line, and a bf16 one) and the
    two agree within what the README states for each dtype."""
    blocks = re.findall(r"```python\n(.*?)```", MANUAL, re.S)
    block = next((b for b in blocks if "load_torch_policy" in b), None)
    assert block, "the README lost its JAX-vs-PyTorch policy block"
    work = tiny_path["workdir"]
    checkpoint, bf16 = f"{work}/head_finetune", str(tmp_path / "bf16")
    cli.run(["-m", "agra_jax.convert", "to-torch", f"--checkpoint={checkpoint}", f"--out={bf16}", "--dtype=bfloat16"],
            f"{bf16}.log")  # fmt: skip
    for dtype, export in (("float32", f"{work}/torch"), ("bfloat16", bf16)):
        *body, last = substitute(block, {"WORKDIR": checkpoint, "DIR": export}).strip().splitlines()
        namespace: dict = {}
        exec("\n".join(body), namespace)  # noqa: S102 -- the README's own code
        jax_actions, torch_actions = eval(last.split("  #")[0], namespace)  # noqa: S307
        err = rel_err(torch_actions, jax_actions)
        print(f"\nREADME block, PyTorch ({dtype} export) vs JAX policy (laptop real path): action rel err {err:.2e}")
        assert np.isfinite(jax_actions).all() and err < PARITY[dtype], (dtype, err)
