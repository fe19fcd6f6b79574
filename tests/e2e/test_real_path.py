"""The real path as a user walks it, each step through the public command line (issue 24 items 1-3, 6, 7):
published weight layouts written by diffusers / transformers, a LeRobot v2.1 + GR00T modality.json dataset
(video at 96x128, model 64x112) mixed with an RLDS one, ``configs/sim.py:scale=tiny``:

``data.stats`` -> ``data.embed_text`` (tiny Qwen2.5-VL + chat-template tokenizer) -> ``convert to-jax`` for each
weight kind -> ``train`` ``video_only`` -> ``joint`` (``init.checkpoint``) -> ``head_finetune``, once from the
PyTorch directories and once from the ``to-jax`` outputs (run side by side) -> ``convert to-torch`` -> the
PyTorch policy against the JAX one on the same observation and noise -> ``serve`` asked for actions.
"""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np
import pytest

from agra_jax.layouts import LEROBOT_VIDEO
from tests.e2e import cli
from tests.helpers import once_per_run, rel_err

CONFIG = "configs/sim.py:scale=tiny"
STEPS = 3  # per stage (the config's own tiny count is 4; one fewer keeps the test inside its budget)
STAGES = ("video_only", "joint", "head_finetune")
KNOWN = "pick the red cube"  # an instruction of the LeRobot dataset (agra_jax.data.synthetic.TASKS)


def sources_json(m: dict[str, str]) -> str:
    """The user's mixture as the ``--config.data.sources`` JSON: GR00T modality keys for the LeRobot set."""
    return json.dumps(
        [
            {
                "name": "robot",
                "format": "lerobot",
                "path": m["robot"],
                "video_key": "video.front",
                "state_keys": ["arm", "hand"],
                "action_keys": ["arm", "hand"],
                "language_key": "annotation.human.task_description",
            },
            {"name": "rlds_robot", "format": "rlds", "path": m["rlds"], "weight": 0.5},
        ]
    )


@pytest.fixture(scope="session")
def prepared(miniature, tmp_path_factory):
    """stats, text cache and the three ``to-jax`` directories, each by its command line (once per test run)."""
    return once_per_run(tmp_path_factory, "real_path", lambda work: _prepare(miniature, pathlib.Path(work)))


def _prepare(miniature: dict[str, str], work: pathlib.Path) -> dict[str, str]:
    data = f"--config.data.sources={sources_json(miniature)}"
    out = {"work": str(work), "stats": str(work / "stats.json"), "text": str(work / "text"), "data": data}
    stats = cli.start(
        ["-m", "agra_jax.data.stats", f"--config={CONFIG}", data, f"--out={out['stats']}"], f"{work}/stats.log"
    )
    embed = cli.start(
        [
            "-m",
            "agra_jax.data.embed_text",
            f"--config={CONFIG}",
            data,
            f"--model={miniature['qwen']}",
            f"--out={out['text']}",
        ],
        f"{work}/embed_text.log",
    )
    cli.wait(stats)
    cli.wait(embed)
    convert = {}
    for kind in ("cosmos", "wan_vae", "dinov2"):
        out[f"jax_{kind}"] = str(work / "jax" / kind)
        args = [
            "-m",
            "agra_jax.convert",
            "to-jax",
            f"--kind={kind}",
            f"--src={miniature[kind]}",
            f"--out={out[f'jax_{kind}']}",
        ]
        convert[kind] = cli.start(args, f"{work}/to_jax_{kind}.log")
    for proc in convert.values():
        cli.wait(proc)
    return out


def _stage_args(prepared, weights: dict[str, str], workdir: str, stage: str, previous: str) -> list[str]:
    args = [
        "-m",
        "agra_jax.train",
        f"--config={CONFIG},stage={stage}",
        f"--workdir={workdir}",
        prepared["data"],
        f"--config.data.stats_path={prepared['stats']}",
        f"--config.text.path={prepared['text']}",
        f"--config.init.video_dit={weights['cosmos']}",
        f"--config.init.vae={weights['wan_vae']}",
        f"--config.init.target={weights['dinov2']}",
        f"--config.train.num_steps={STEPS}",
        f"--config.train.checkpoint_every={STEPS}",
        f"--config.train.compilation_cache={cli.xla_cache()}",
    ]
    return args + ([f"--config.init.checkpoint={previous}/checkpoints/{STEPS}"] if previous else [])


@pytest.fixture(scope="session")
def trained(miniature, prepared, tmp_path_factory):
    """Both chains of three stages: ``{source: {stage: workdir}}`` (once per test run). Staggered by one stage on
    the two cores, so the ``to-jax`` chain's stage compiles nothing new (the persistent cache holds what the other
    chain compiled)."""
    return once_per_run(tmp_path_factory, "real_path_trained", lambda _: _train_chains(miniature, prepared))


def _train_chains(miniature: dict[str, str], prepared: dict[str, str]) -> dict[str, dict[str, str]]:
    weights = {
        "torch": {k: miniature[k] for k in ("cosmos", "wan_vae", "dinov2")},
        "jax": {k: prepared[f"jax_{k}"] for k in ("cosmos", "wan_vae", "dinov2")},
    }
    runs = {src: {s: os.path.join(prepared["work"], src, s) for s in STAGES} for src in weights}

    def start(src: str, i: int):
        previous = runs[src][STAGES[i - 1]] if i else ""
        workdir = runs[src][STAGES[i]]
        return cli.start(_stage_args(prepared, weights[src], workdir, STAGES[i], previous), f"{workdir}.log")

    for i in range(len(STAGES) + 1):
        procs = ([start("torch", i)] if i < len(STAGES) else []) + ([start("jax", i - 1)] if i else [])
        for proc in procs:
            cli.wait(proc)
    return runs


def _metrics(workdir: str) -> list[dict]:
    with open(os.path.join(workdir, "metrics.jsonl")) as fh:
        return [json.loads(line) for line in fh]


def test_stats_and_text_cache_by_their_command_lines(prepared):
    """The stats file holds both sources; the text cache holds the mixture's instructions at the config's [L, D]."""
    from agra_jax.config.loader import load_config

    text = load_config(CONFIG).text
    with open(prepared["stats"]) as fh:
        stats = json.load(fh)["sources"]
    assert set(stats) == {"robot", "rlds_robot"}
    assert len(stats["robot"]["state"]["mean"]) == 5 and len(stats["rlds_robot"]["action"]["mean"]) == 2
    with open(os.path.join(prepared["text"], "instructions.json")) as fh:
        instructions = json.load(fh)
    assert KNOWN in instructions and "push the button" in instructions
    table = np.load(os.path.join(prepared["text"], "embeddings.npy"), mmap_mode="r")
    assert table.shape == (len(instructions), text.max_tokens, text.dim)
    assert np.isfinite(table).all() and np.abs(table).max() > 0


def test_three_stages_from_torch_and_from_to_jax_dirs_agree(trained):
    """Every stage runs from the PyTorch directories and from their ``to-jax`` outputs with the same losses
    (the same weights reach the model); each stage trains what it should."""
    for stage in STAGES:
        torch_run, jax_run = _metrics(trained["torch"][stage]), _metrics(trained["jax"][stage])
        assert [m["step"] for m in torch_run] == list(range(1, STEPS + 1)), stage
        for a, b in zip(torch_run, jax_run, strict=True):
            assert np.isfinite(a["loss"]), (stage, a)
            np.testing.assert_allclose(a["loss"], b["loss"], rtol=1e-6, err_msg=stage)
    first = {stage: _metrics(trained["torch"][stage])[0] for stage in STAGES}
    assert first["video_only"].get("loss_action") is None and first["video_only"].get("loss_agra") is None  # L_vid
    assert all(first["joint"][k] > 0 for k in ("loss_video", "loss_action", "loss_agra"))
    assert first["head_finetune"].get("loss_video") is None and first["head_finetune"]["loss_action"] > 0


def test_stages_continue_from_init_checkpoint(trained):
    """``joint`` starts from ``video_only``'s video DiT, ``head_finetune`` from ``joint``'s whole model and keeps
    its video DiT frozen (bit-identical)."""
    from agra_jax.training.checkpoints import restore_params

    run = trained["torch"]
    with open(f"{run['joint']}.log") as fh:
        assert f"initialised video_dit from {run['video_only']}/checkpoints/{STEPS}" in fh.read()
    params = {s: restore_params(f"{run[s]}/checkpoints/{STEPS}")[0] for s in STAGES}
    leaves = {s: np.concatenate([np.ravel(x) for x in _leaves(params[s]["video_dit"])]) for s in STAGES}
    assert not np.array_equal(leaves["video_only"], leaves["joint"])  # joint trained the video DiT further
    np.testing.assert_array_equal(leaves["joint"], leaves["head_finetune"])  # head_finetune froze it
    head = {
        s: np.concatenate([np.ravel(x) for x in _leaves(params[s]["action_dit"])]) for s in ("joint", "head_finetune")
    }
    assert not np.array_equal(head["joint"], head["head_finetune"])


def _leaves(tree) -> list:
    import jax

    return jax.tree_util.tree_leaves(tree)


@pytest.fixture(scope="session")
def exported(trained, tmp_path_factory):
    def export(root: str) -> str:
        checkpoint, out = trained["torch"]["head_finetune"], os.path.join(root, "policy")
        cli.run(["-m", "agra_jax.convert", "to-torch", f"--checkpoint={checkpoint}", f"--out={out}"], f"{out}.log")
        return out

    return once_per_run(tmp_path_factory, "real_path_export", export)


def _observation(policy) -> dict:
    """Frames at the camera's size (the policy resizes them), raw states, an instruction of each dataset."""
    g = np.random.default_rng(11)
    ids = {e.name: e.embodiment_id for e in policy.embodiments.values()}
    return {
        "image": g.integers(0, 256, (2, *LEROBOT_VIDEO, 3), dtype=np.uint8),
        "state": g.standard_normal((2, policy.state_dim)).astype(np.float32),
        "instruction": [KNOWN, "push the button"],
        "embodiment_id": np.array([ids["robot"], ids["rlds_robot"]], np.int32),
    }


def test_exported_torch_policy_matches_jax(trained, exported):
    """``convert to-torch`` output, loaded by ``agra_jax.torch_ref.policy.load_policy``, gives the JAX policy's
    actions on the same observation and noise (fp32)."""
    import agra_jax
    from agra_jax.torch_ref.policy import load_policy

    jp, tp = agra_jax.load_policy(trained["torch"]["head_finetune"]), load_policy(exported)
    obs = _observation(jp)
    g = np.random.default_rng(0)
    noise = dict(
        action_noise=g.standard_normal(jp.action_noise_shape(2)).astype(np.float32),
        video_noise=g.standard_normal(jp.video_noise_shape(2)).astype(np.float32),
    )
    ours, ref = tp.sample_actions(obs, **noise), jp.sample_actions(obs, **noise)
    err = rel_err(ours, ref)
    print(f"\nPyTorch vs JAX policy, miniature real path: action rel err {err:.2e}")
    assert np.isfinite(ref).all() and np.abs(ref).max() > 0
    assert err < 1e-5


def test_serve_answers_a_known_instruction(trained):
    """``python -m agra_jax.serve`` on the trained workdir answers ``/infer`` for a known instruction with the
    JAX policy's actions for the request's seed, and refuses an instruction missing from the text cache."""
    import socket

    import agra_jax
    from agra_jax.serving.client import PolicyClient, PolicyServerError

    workdir = trained["torch"]["head_finetune"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = cli.start(["-m", "agra_jax.serve", f"--checkpoint={workdir}", f"--port={port}"], f"{workdir}_serve.log")
    try:
        cli.wait_for_http(f"http://127.0.0.1:{port}/healthz", proc)
        client = PolicyClient(port=port)
        meta = client.metadata()
        assert KNOWN in meta["instructions"] and meta["embodiments"]["robot"]["action_dim"] == 4
        g = np.random.default_rng(5)
        image = g.integers(0, 256, (*LEROBOT_VIDEO, 3), dtype=np.uint8)
        state = g.standard_normal(5).astype(np.float32)
        request = {"image": image, "state": state, "instruction": KNOWN, "embodiment": "robot"}
        served = client.infer(request, seed=3)["actions"]
        with pytest.raises(PolicyServerError, match="not in the policy's text cache"):
            client.infer(dict(request, instruction="fold the towel"), seed=3)
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    jp = agra_jax.load_policy(workdir)
    rng = np.random.default_rng(3)  # the server's noise for seed=3: action noise first, then video noise
    a_noise = rng.standard_normal(jp.action_noise_shape(1)).astype(np.float32)
    v_noise = rng.standard_normal(jp.video_noise_shape(1)).astype(np.float32)
    obs = {"image": image[None], "state": state[None], "instruction": [KNOWN], "embodiment_id": np.array([0])}
    expected = jp.sample_actions(obs, action_noise=a_noise, video_noise=v_noise)[0, :, :4]
    assert served.shape == expected.shape == (4, 4)
    np.testing.assert_allclose(served, expected, rtol=1e-5, atol=1e-6)


def test_forgotten_inputs_refuse_to_start(prepared, tmp_path):
    """A training command without ``init.*`` and ``text.path`` stops before building anything, naming each
    missing field (issue 24 item 4)."""
    weights = {"cosmos": "", "wan_vae": "", "dinov2": ""}
    args = _stage_args(prepared, weights, str(tmp_path / "w"), "joint", "")
    args = [a for a in args if not a.startswith(("--config.init.", "--config.text.path"))]
    proc = cli.start(args, str(tmp_path / "refused.log"))
    assert proc.wait(timeout=300) != 0
    text = cli.tail(proc.log, 200)
    for field in ("init.video_dit", "init.vae", "init.target", "text.path"):
        assert field in text, (field, text[-2000:])
    assert not os.path.exists(tmp_path / "w" / "checkpoints")


def test_rerun_with_another_config_fails_before_a_step(trained, prepared, miniature):
    """Rerunning the ``joint`` stage on its workdir with another loss weight fails listing the change and leaves
    the run as it was (issue 24 item 5)."""
    workdir = trained["torch"]["joint"]
    before = _metrics(workdir)
    weights = {k: miniature[k] for k in ("cosmos", "wan_vae", "dinov2")}
    args = _stage_args(prepared, weights, workdir, "joint", trained["torch"]["video_only"])
    proc = cli.start([*args, "--config.model.lambda_agra=0.5"], f"{workdir}_rerun.log")
    assert proc.wait(timeout=300) != 0
    assert "model.lambda_agra: 0.01 -> 0.5" in cli.tail(proc.log, 200)
    assert _metrics(workdir) == before
