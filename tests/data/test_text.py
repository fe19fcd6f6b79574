"""Cosmos-Reason1 text embeddings on a tiny random Qwen2.5-VL: equal to diffusers' Cosmos2.5 prompt encoder;
the embed_text command writes a cache that the one table loader (``load_text_table``: training, policy, eval,
export) reorders to the pipeline's instruction ids; bad caches and a tokenizer without a chat template fail
naming what is wrong (issue 24, item 1)."""

import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

import ml_collections  # noqa: E402

from agra_jax.config.errors import ConfigError, MissingInputError  # noqa: E402
from agra_jax.data.config import DataError  # noqa: E402
from agra_jax.data.embed_text import load_encoder  # noqa: E402
from agra_jax.data.pipeline import instruction_vocab, make_train_iterator  # noqa: E402
from agra_jax.data.synthetic import TASKS, write_lerobot  # noqa: E402
from agra_jax.data.text import encode, load_text_table, save_text_cache  # noqa: E402

# Qwen2-VL / Qwen2.5-VL chat template (text parts; vision placeholders as in the released tokenizer)
TEMPLATE = (
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}<|im_start|>system\n"
    "You are a helpful assistant.<|im_end|>\n{% endif %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n{% else %}"
    "{% for content in message['content'] %}{% if content['type'] == 'image' %}"
    "{% if add_vision_id %}Picture: {% endif %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endif %}{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)
WORDS = "you are a helpful assistant who will provide prompts to an image generator. pick the red cube open drawer"
TEXTS = ["pick the red cube", "open the drawer", "pick the drawer"]
MAX_LEN = 40


def text_cfg(path: str, max_tokens: int = MAX_LEN, dim: int = 72, kind: str = "cache"):
    """A run's ``config.text`` block."""
    return ml_collections.ConfigDict(dict(kind=kind, path=path, max_tokens=max_tokens, dim=dim))


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    d = tmp_path_factory.mktemp("qwen")
    specials = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "[UNK]"]
    vocab = {w: i for i, w in enumerate(specials + sorted(set(WORDS.replace(".", " . ").split())) + ["system", "user"])}
    tk = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tk.pre_tokenizer = pre_tokenizers.Whitespace()
    tok = PreTrainedTokenizerFast(tokenizer_object=tk, pad_token="<|endoftext|>", eos_token="<|im_end|>")
    tok.chat_template = TEMPLATE
    tok.save_pretrained(d)
    text = dict(vocab_size=48, hidden_size=24, intermediate_size=40, num_hidden_layers=3, num_attention_heads=4,
                num_key_value_heads=2, max_position_embeddings=128, bos_token_id=0, eos_token_id=2, pad_token_id=0,
                rope_scaling={"type": "mrope", "mrope_section": [1, 1, 1]})  # fmt: skip
    vision = dict(
        depth=1, hidden_size=16, intermediate_size=16, num_heads=2, out_hidden_size=24, fullatt_block_indexes=[0]
    )
    torch.manual_seed(0)
    cfg = Qwen2_5_VLConfig(text_config=text, vision_config=vision, bos_token_id=0, eos_token_id=2, pad_token_id=0)
    Qwen2_5_VLForConditionalGeneration(cfg).eval().save_pretrained(d)
    return str(d)


def test_equals_diffusers_cosmos25_prompt_encoder(encoder_dir):
    from diffusers.pipelines.cosmos.pipeline_cosmos2_5_predict import Cosmos2_5_PredictBasePipeline

    model, tok = load_encoder(encoder_dir, torch_dtype="float32")
    ours = encode(TEXTS, model, tok, max_length=MAX_LEN, batch_size=2)
    assert ours.shape == (3, MAX_LEN, 3 * 24)

    class Host:  # the attributes _get_prompt_embeds reads
        tokenizer, text_encoder, _execution_device = tok, model, torch.device("cpu")

    with torch.no_grad():
        ref = Cosmos2_5_PredictBasePipeline._get_prompt_embeds(Host(), TEXTS, max_sequence_length=MAX_LEN)
    np.testing.assert_allclose(ours, ref.numpy(), rtol=0, atol=1e-5)
    # each 24-wide layer block is normalised to zero mean, unit (unbiased) std
    block = ours[..., 24:48]
    np.testing.assert_allclose(block.mean(-1), 0, atol=1e-5)
    np.testing.assert_allclose(block.std(-1, ddof=1), 1, atol=1e-4)


def test_cli_cache_and_table(encoder_dir, tmp_path):
    (tmp_path / "list.json").write_text(json.dumps(TEXTS))
    out = tmp_path / "cache"
    subprocess.run(
        [sys.executable, "-m", "agra_jax.data.embed_text", f"--instructions={tmp_path / 'list.json'}",
         f"--model={encoder_dir}", f"--out={out}", f"--max_length={MAX_LEN}", "--torch_dtype=float32"],
        check=True, capture_output=True, env={"PATH": "/usr/bin:/bin", "HF_HUB_OFFLINE": "1"},
    )  # fmt: skip
    assert json.load(open(out / "instructions.json")) == sorted(TEXTS)
    table = load_text_table(text_cfg(str(out)), ["pick the red cube", "open the drawer"])
    model, tok = load_encoder(encoder_dir, torch_dtype="float32")
    ref = encode(["pick the red cube", "open the drawer"], model, tok, max_length=MAX_LEN)
    assert table.shape == (2, MAX_LEN, 72) and table.dtype == np.float16
    np.testing.assert_allclose(table.astype(np.float32), ref, atol=1e-2)
    with pytest.raises(DataError, match=r"lacks 1 instruction\(s\) of the data, e.g. \['close the box'\]"):
        load_text_table(text_cfg(str(out)), ["pick the red cube", "close the box"])
    # the pipeline's ids index the table: a LeRobot dataset whose tasks are TASKS
    root = write_lerobot(str(tmp_path / "ds"), [4, 3])
    cfg = {
        "sources": [{"name": "t", "format": "lerobot", "path": root}],
        "norm": {"state": "identity", "action": "identity"},
        "image_size": (32, 48),
        "num_frames": 2,
        "action_horizon": 2,
    }
    full = load_text_table(text_cfg(str(out)), instruction_vocab(cfg))
    b = next(make_train_iterator(cfg, batch_size_per_process=4, process_index=0, process_count=1, seed=0))
    for i in range(4):
        text = TASKS[int(b["episode_index"][i]) % 2]
        order = ["pick the red cube", "open the drawer"]  # the rows of `table` above
        np.testing.assert_array_equal(full[b["instruction_id"][i]], table[order.index(text)])


def test_cache_errors_name_the_problem(tmp_path):
    texts = ["open the drawer", "pick the red cube"]
    rows = np.random.default_rng(0).standard_normal((2, 6, 8)).astype(np.float32)
    save_text_cache(str(tmp_path / "c"), texts, rows)
    table = load_text_table(text_cfg(str(tmp_path / "c"), 6, 8), texts)
    assert isinstance(table, np.memmap) and table.shape == (2, 6, 8)  # the cache's own order: memory-mapped
    np.testing.assert_array_equal(load_text_table(text_cfg(str(tmp_path / "c"), 6, 8), texts[::-1]), table[::-1])
    with pytest.raises(ConfigError, match=r"\[L, D\] = \(6, 8\) rows but \(text.max_tokens, text.dim\) = \(6, 9\)"):
        load_text_table(text_cfg(str(tmp_path / "c"), 6, 9), texts)
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "instructions.json").write_text(json.dumps(texts))
    with pytest.raises(DataError, match=r"lacks \['embeddings.npy'\]: write it with `python -m agra_jax.data.embed"):
        load_text_table(text_cfg(str(tmp_path / "half"), 6, 8), texts)
    with pytest.raises(MissingInputError, match="text.path is empty"):
        load_text_table(text_cfg("", 6, 8), texts)
    hashed = load_text_table(text_cfg("", 6, 8), texts, allow_random=True)  # init.allow_random: hashed stand-in
    assert hashed.shape == (2, 6, 8) and np.abs(hashed).sum() > 0
    (tmp_path / "c" / "instructions.json").write_text(json.dumps(texts + ["a third"]))
    with pytest.raises(DataError, match=r"shape \(2, 6, 8\), expected \[3 \(instructions.json\), L, D\]"):
        load_text_table(text_cfg(str(tmp_path / "c"), 6, 8), texts)


def test_tokenizer_without_chat_template_fails_before_the_model_loads(encoder_dir, tmp_path):
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(encoder_dir)
    tok.chat_template = None
    tok.save_pretrained(tmp_path / "plain")
    (tmp_path / "plain" / "chat_template.jinja").unlink(missing_ok=True)
    with pytest.raises(ConfigError, match=rf"tokenizer {tmp_path / 'plain'} has no chat template"):
        load_encoder(str(tmp_path / "missing_model"), str(tmp_path / "plain"))
    with pytest.raises(ConfigError, match="no chat template"):
        encode(["open the drawer"], None, AutoTokenizer.from_pretrained(tmp_path / "plain"))
