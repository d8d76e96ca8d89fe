"""The umT5 text encoder: prompt cleaning, template, padding/masking, cache, precomputed files.

Every model here is built in the test: a WordLevel tokenizer made with the
``tokenizers`` library (``</s>`` appended by its post-processor, as umT5's does) and a
tiny random ``UMT5EncoderModel``, both saved with ``save_pretrained`` in the release's
folder layout and loaded back through the same code path as the real encoder.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from umt5_helpers import write_umt5_tree

from copper_probe.errors import UserInputError
from copper_probe.models.pretrained import find_text_encoder
from copper_probe.models.text_encoder import (
    EMBEDDINGS_METADATA_KEY,
    INSTRUCTION_TEMPLATE,
    PrecomputedTextEmbeddings,
    TextEmbeddingCache,
    TextEncoderConfig,
    UMT5TextEncoder,
    build_prompt,
    clean_prompt,
    count_safetensors_parameters,
    ftfy_available,
    save_text_embeddings,
)

WIDTH = 16
WORDS = [
    "a",
    "video",
    "recorded",
    "from",
    "robot's",
    "point",
    "of",
    "view",
    "executing",
    "the",
    "following",
    "instruction:",
    "pick",
    "up",
    "red",
    "block",
    "and",
    "put",
    "it",
    "in",
    "bowl",
    "open",
    "drawer",
    "place",
    "on",
    "plate",
    "stack",
    "blocks",
]


def _build_text_tree(root: Path) -> Path:
    """Release layout: text_encoder/wan22_ti2v_5b/{tokenizer,text_encoder}."""
    write_umt5_tree(root, WORDS, WIDTH, heads=4, d_ff=32, layers=2)
    return root


@pytest.fixture(scope="module")
def text_files(tmp_path_factory):
    root = _build_text_tree(tmp_path_factory.mktemp("pretrained_weights"))
    return find_text_encoder(root=root)


def _config(**changes) -> TextEncoderConfig:
    return TextEncoderConfig(**{"embed_dim": WIDTH, "dtype": "float32", **changes})


class _CountingModel(torch.nn.Module):
    """Wraps the encoder to count forward calls."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner = inner
        self.config = inner.config
        self.calls = 0

    def forward(self, **kwargs):
        self.calls += 1
        return self.inner(**kwargs)


def _counting(encoder: UMT5TextEncoder) -> _CountingModel:
    counter = _CountingModel(encoder.model)
    encoder.model = counter
    return counter


@pytest.fixture(scope="module")
def encoder_fp32(text_files):
    return UMT5TextEncoder.load(text_files, _config())


# ---------------------------------------------------------------- prompt


def test_clean_prompt_fallback_unescapes_twice_and_collapses_whitespace():
    assert clean_prompt("  pick &amp;amp; place\n\tthe   bowl  ") == "pick & place the bowl"
    assert clean_prompt("a&lt;b") == "a<b"
    assert clean_prompt("") == ""


def test_ftfy_is_reported():
    try:
        import ftfy  # noqa: F401
    except ImportError:
        assert ftfy_available() is False
    else:
        assert ftfy_available() is True


def test_template_is_applied_to_the_cleaned_task():
    assert build_prompt("  Pick up   the bowl ") == (
        "A video recorded from a robot's point of view executing the following instruction: Pick up the bowl"
    )
    assert build_prompt(" x ", "") == "x"
    assert build_prompt("x", "do: {task}") == "do: x"


def test_clean_prompt_rejects_non_text():
    with pytest.raises(UserInputError, match=r"instruction must be a str, got int"):
        clean_prompt(3)


# ---------------------------------------------------------------- padding and masking


def test_padding_mask_and_zeroing(encoder_fp32):
    out = encoder_fp32.encode(["pick up the red block"])
    n_real = len(INSTRUCTION_TEMPLATE.split()) - 1 + 5 + 1  # template words, task words, </s>
    assert out.embeddings.shape == (1, 64, WIDTH) and out.mask.shape == (1, 64)
    assert out.mask.dtype == torch.bool
    assert out.mask[0, :n_real].all() and not out.mask[0, n_real:].any()
    assert torch.equal(out.embeddings[0, n_real:], torch.zeros(64 - n_real, WIDTH))
    assert (out.embeddings[0, :n_real].abs().sum(dim=1) > 0).all()
    assert out.prompts == (build_prompt("pick up the red block"),)


def test_real_rows_equal_a_direct_encoder_call(encoder_fp32):
    prompt = build_prompt("open the drawer")
    batch = encoder_fp32.tokenizer([prompt], padding="max_length", max_length=64, return_tensors="pt")
    assert int(batch["input_ids"][0, batch["attention_mask"][0].sum() - 1]) == 1  # ends with </s>
    with torch.no_grad():
        direct = encoder_fp32.model(
            input_ids=batch["input_ids"], attention_mask=batch["attention_mask"].bool()
        ).last_hidden_state[0]
    out = encoder_fp32.encode(["open the drawer"])
    n = int(out.mask.sum())
    assert torch.equal(out.embeddings[0, :n], direct[:n])


def test_padding_length_does_not_change_real_tokens(text_files):
    short = UMT5TextEncoder.load(text_files, _config(max_length=24)).encode(["stack blocks"])
    long = UMT5TextEncoder.load(text_files, _config(max_length=64)).encode(["stack blocks"])
    n = int(short.mask.sum())
    assert n == int(long.mask.sum())
    assert torch.allclose(short.embeddings[0, :n], long.embeddings[0, :n], atol=1e-6, rtol=0)


def test_duplicates_are_encoded_once(encoder_fp32):
    counter = _counting(encoder_fp32)
    try:
        out = encoder_fp32.encode(["pick up the bowl", "open the drawer", "pick  up the bowl"])
    finally:
        encoder_fp32.model = counter.inner
    assert counter.calls == 2
    assert torch.equal(out.embeddings[0], out.embeddings[2])
    assert not torch.equal(out.embeddings[0], out.embeddings[1])


def test_libero_truncates(text_files):
    encoder = UMT5TextEncoder.load(text_files, _config(max_length=20, overflow="truncate"))
    out = encoder.encode(["pick up the red block and put it in the bowl " * 3])
    assert out.mask.all()
    ids = encoder.tokenizer([out.prompts[0]], padding="max_length", max_length=20, truncation=True)["input_ids"][0]
    assert ids[-1] == 1  # truncation keeps </s> last


def test_robotwin_refuses_overflow(text_files):
    encoder = UMT5TextEncoder.load(
        text_files, TextEncoderConfig.robotwin(embed_dim=WIDTH, dtype="float32", max_length=20)
    )
    # 13 template words + 3 x 11 task words + </s>.
    with pytest.raises(UserInputError, match=r"instruction has 47 tokens with special tokens, more than max_length=20"):
        encoder.encode(["pick up the red block and put it in the bowl " * 3])
    fits = encoder.encode(["stack blocks"])
    assert fits.mask.shape == (1, 20)


def test_presets():
    assert (TextEncoderConfig.libero().max_length, TextEncoderConfig.libero().overflow) == (64, "truncate")
    assert (TextEncoderConfig.robotwin().max_length, TextEncoderConfig.robotwin().overflow) == (128, "error")
    assert TextEncoderConfig().dtype == "bfloat16"


def test_bfloat16_is_the_default(text_files):
    encoder = UMT5TextEncoder.load(text_files, TextEncoderConfig(embed_dim=WIDTH))
    assert next(encoder.model.parameters()).dtype == torch.bfloat16
    out = encoder.encode(["stack blocks"])
    assert out.embeddings.dtype == torch.bfloat16
    assert torch.equal(out.embeddings[~out.mask], torch.zeros(int((~out.mask).sum()), WIDTH, dtype=torch.bfloat16))


def test_float32_is_refused_for_a_large_model(text_files):
    n = count_safetensors_parameters(text_files.weight_files())
    assert n == sum(p.numel() for p in UMT5TextEncoder.load(text_files, _config()).model.parameters())
    with pytest.raises(
        UserInputError,
        match=r"refusing float32 for a 0\.00 B-parameter text encoder .*max_fp32_parameters=10: use dtype='bfloat16'",
    ):
        UMT5TextEncoder.load(text_files, _config(max_fp32_parameters=10))


def test_width_must_match_the_config(text_files):
    with pytest.raises(UserInputError, match=r"text encoder width 16 differs from TextEncoderConfig\.embed_dim=4096"):
        UMT5TextEncoder.load(text_files, TextEncoderConfig(dtype="float32"))


def test_encode_needs_a_sequence(encoder_fp32):
    with pytest.raises(UserInputError, match=r"expected a non-empty sequence of task strings"):
        encoder_fp32.encode("pick up the bowl")
    with pytest.raises(UserInputError, match=r"expected a non-empty sequence"):
        encoder_fp32.encode([])


def test_tokenizer_without_pad_token_is_refused(encoder_fp32):
    class NoPad:
        pad_token_id = None

    with pytest.raises(UserInputError, match=r"tokenizer has no pad token"):
        UMT5TextEncoder(encoder_fp32.model, NoPad(), _config(), "id")


def test_broken_model_folder(tmp_path):
    root = _build_text_tree(tmp_path)
    files = find_text_encoder(root=root)
    (files.model_dir / "config.json").write_text("{not json")
    with pytest.raises(UserInputError, match=r"could not be loaded"):
        UMT5TextEncoder.load(files, _config())


@pytest.mark.parametrize(
    "kwargs,pattern",
    [
        ({"max_length": 1}, r"max_length must be an int >= 2, got 1"),
        ({"overflow": "drop"}, r"overflow must be one of \('truncate', 'error'\), got 'drop'"),
        ({"dtype": "float16"}, r"dtype must be one of \('bfloat16', 'float32'\), got 'float16'"),
        ({"template": "no placeholder"}, r"must contain '\{task\}' exactly once"),
        ({"template": "{task} and {other}"}, r"is not a format string with only \{task\}"),
        ({"embed_dim": 0}, r"embed_dim must be a positive int"),
        ({"max_fp32_parameters": -1}, r"max_fp32_parameters must be a non-negative int"),
    ],
)
def test_config_errors(kwargs, pattern):
    with pytest.raises(UserInputError, match=pattern):
        TextEncoderConfig(**kwargs)


# ---------------------------------------------------------------- cache


def test_cache_reuses_embeddings_without_running_the_encoder(text_files, tmp_path):
    cache = tmp_path / "cache"
    first = UMT5TextEncoder.load(text_files, _config(), cache_dir=cache)
    counter = _counting(first)
    a = first.encode(["pick up the bowl", "open the drawer", "pick up the bowl"])
    assert counter.calls == 2
    assert len(list(cache.glob("*.safetensors"))) == 2

    second = UMT5TextEncoder.load(text_files, _config(), cache_dir=cache)
    counter2 = _counting(second)
    b = second.encode(["open the drawer", "pick up the bowl"])
    assert counter2.calls == 0
    assert torch.equal(b.embeddings[0], a.embeddings[1]) and torch.equal(b.embeddings[1], a.embeddings[0])
    assert torch.equal(b.mask, a.mask[[1, 0]])

    # Another template or length is another key.
    third = UMT5TextEncoder.load(text_files, _config(template="do: {task}"), cache_dir=cache)
    counter3 = _counting(third)
    third.encode(["open the drawer"])
    assert counter3.calls == 1


def test_cache_key_covers_its_fields():
    base = TextEmbeddingCache.key("enc", "t {task}", 64, "open the drawer")
    assert base == TextEmbeddingCache.key("enc", "t {task}", 64, "  open   the drawer ")
    assert (
        len(
            {
                base,
                TextEmbeddingCache.key("enc2", "t {task}", 64, "open the drawer"),
                TextEmbeddingCache.key("enc", "u {task}", 64, "open the drawer"),
                TextEmbeddingCache.key("enc", "t {task}", 128, "open the drawer"),
                TextEmbeddingCache.key("enc", "t {task}", 64, "close the drawer"),
            }
        )
        == 5
    )


def test_identity_changes_with_the_weights(tmp_path):
    from copper_probe.models.text_encoder import encoder_identity

    files = find_text_encoder(root=_build_text_tree(tmp_path))
    before = encoder_identity(files, "bfloat16")
    assert before == encoder_identity(files, "bfloat16")
    assert before != encoder_identity(files, "float32")
    weights = files.weight_files()[0]
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF  # a fine-tuned copy of the same shape
    weights.write_bytes(bytes(data))
    assert encoder_identity(files, "bfloat16") != before


def test_overflow_error_is_checked_before_the_cache(text_files, tmp_path):
    cache = tmp_path / "cache"
    long_task = "pick up the red block and put it in the bowl " * 3
    UMT5TextEncoder.load(text_files, _config(max_length=20), cache_dir=cache).encode([long_task])
    strict = UMT5TextEncoder.load(text_files, _config(max_length=20, overflow="error"), cache_dir=cache)
    with pytest.raises(UserInputError, match=r"more than max_length=20"):
        strict.encode([long_task])


def test_damaged_cache_entry_is_an_error(text_files, tmp_path):
    cache = tmp_path / "cache"
    UMT5TextEncoder.load(text_files, _config(), cache_dir=cache).encode(["stack blocks"])
    (entry,) = cache.glob("*.safetensors")
    entry.write_bytes(entry.read_bytes()[:40])
    with pytest.raises(UserInputError, match=r"cache entry .* is damaged .*delete it to recompute"):
        UMT5TextEncoder.load(text_files, _config(), cache_dir=cache).encode(["stack blocks"])


def test_cache_entry_for_another_key_is_an_error(text_files, tmp_path):
    cache = tmp_path / "cache"
    encoder = UMT5TextEncoder.load(text_files, _config(), cache_dir=cache)
    encoder.encode(["stack blocks"])
    (entry,) = cache.glob("*.safetensors")
    wrong = TextEmbeddingCache.key(encoder.identity, encoder.config.template, 64, "open the drawer")
    entry.rename(cache / f"{wrong}.safetensors")
    with pytest.raises(UserInputError, match=r"does not match its key"):
        encoder.encode(["open the drawer"])


def test_cache_folder_must_be_a_folder(tmp_path):
    file = tmp_path / "file"
    file.write_text("x")
    with pytest.raises(UserInputError, match=r"is a file; give a folder"):
        TextEmbeddingCache(file)


# ---------------------------------------------------------------- precomputed file


def _pair(n: int = 2, length: int = 8, width: int = WIDTH) -> tuple[torch.Tensor, torch.Tensor]:
    lengths = torch.tensor([3, 5, 2, 7][:n])
    mask = torch.arange(length).unsqueeze(0) < lengths.unsqueeze(1)
    generator = torch.Generator().manual_seed(0)
    embeddings = torch.randn(n, length, width, generator=generator) * mask.unsqueeze(-1)
    return embeddings, mask


def test_precomputed_round_trip_is_exact_and_deterministic(tmp_path):
    embeddings, mask = _pair()
    texts = ["pick up the bowl", "open the drawer"]
    a = save_text_embeddings(tmp_path / "a.safetensors", texts, embeddings, mask, encoder="test")
    b = save_text_embeddings(tmp_path / "b.safetensors", texts, embeddings, mask, encoder="test")
    assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()
    loaded = PrecomputedTextEmbeddings(a, _config(max_length=8))
    out = loaded.encode(["open  the drawer", "pick up the bowl", "open the drawer"])
    assert torch.equal(out.embeddings, embeddings[[1, 0, 1]])
    assert torch.equal(out.mask, mask[[1, 0, 1]])
    assert loaded.texts == tuple(texts) and loaded.encoder == "test"
    assert out.prompts[1] == build_prompt("pick up the bowl")


def test_encoder_output_round_trips_through_the_file(encoder_fp32, tmp_path):
    tasks = ["pick up the bowl", "stack blocks"]
    out = encoder_fp32.encode(tasks)
    path = save_text_embeddings(
        tmp_path / "e.safetensors", tasks, out.embeddings, out.mask, encoder=encoder_fp32.identity
    )
    back = PrecomputedTextEmbeddings(path, _config()).encode(tasks)
    assert torch.equal(back.embeddings, out.embeddings) and torch.equal(back.mask, out.mask)


def test_hand_written_file_with_texts_metadata(tmp_path):
    embeddings, mask = _pair()
    path = tmp_path / "hand.safetensors"
    save_file({"embeddings": embeddings, "mask": mask}, str(path), metadata={"texts": json.dumps(["a", "b"])})
    assert torch.equal(PrecomputedTextEmbeddings(path, _config(max_length=8)).encode(["b"]).embeddings, embeddings[1:])


def test_missing_instruction_is_an_error(tmp_path):
    embeddings, mask = _pair()
    path = save_text_embeddings(tmp_path / "p.safetensors", ["a", "b"], embeddings, mask)
    with pytest.raises(
        UserInputError, match=r"lack 1 instruction\(s\) \('c'\); add them to the file or load the text encoder"
    ):
        PrecomputedTextEmbeddings(path, _config(max_length=8)).encode(["a", "c"])


def _write_raw(path: Path, embeddings, mask, metadata) -> Path:
    save_file({"embeddings": embeddings.contiguous(), "mask": mask.contiguous()}, str(path), metadata=metadata)
    return path


def test_precomputed_file_errors(tmp_path):
    embeddings, mask = _pair()
    good = {
        EMBEDDINGS_METADATA_KEY: json.dumps({"texts": ["a", "b"], "template": INSTRUCTION_TEMPLATE, "max_length": 8})
    }
    cfg = _config(max_length=8)
    nan_inside = embeddings.clone()
    nan_inside[0, 0, 0] = float("nan")
    cases = [
        (embeddings, mask, {}, cfg, r"have no metadata 'copper_probe\.text_embeddings' or 'texts'"),
        (embeddings, mask, {"texts": "[oops"}, cfg, r"metadata 'texts' is not valid JSON"),
        (embeddings, mask, {"texts": json.dumps([1, 2])}, cfg, r"'texts' must be a JSON list of strings"),
        (embeddings, mask, {"texts": json.dumps(["a"])}, cfg, r"lists 1 texts for 2 rows"),
        (embeddings, mask, {"texts": json.dumps(["a", " a "])}, cfg, r"text ' a ' appears twice"),
        (embeddings, mask, good, _config(max_length=16), r"have L=8 tokens, the config expects max_length=16"),
        (embeddings, mask, good, _config(max_length=8, embed_dim=32), r"are 16 wide, the config expects embed_dim=32"),
        (embeddings, mask, good, _config(max_length=8, template="do: {task}"), r"were made with template"),
        (embeddings + 1, mask, good, cfg, r"embeddings past the real length must be zero"),
        (embeddings, mask.flip(1), good, cfg, r"mask must be True on the first tokens"),
        (embeddings, mask.float(), good, cfg, r"mask must be bool, got torch.float32"),
        (embeddings[:, :, 0], mask, good, cfg, r"expected embeddings \[n, L, D\] and mask \[n, L\]"),
        (nan_inside, mask, good, cfg, r"embeddings hold NaN or inf"),
    ]
    for i, (emb, msk, meta, config, pattern) in enumerate(cases):
        path = _write_raw(tmp_path / f"bad{i}.safetensors", emb, msk, meta)
        with pytest.raises(UserInputError, match=pattern):
            PrecomputedTextEmbeddings(path, config)
    bad_length = {EMBEDDINGS_METADATA_KEY: json.dumps({"texts": ["a", "b"], "max_length": 9})}
    with pytest.raises(UserInputError, match=r"metadata max_length=9 but tensors have L=8"):
        PrecomputedTextEmbeddings(_write_raw(tmp_path / "len.safetensors", embeddings, mask, bad_length), cfg)


def test_precomputed_file_must_exist_and_be_safetensors(tmp_path):
    with pytest.raises(UserInputError, match=r"not found: expected a \.safetensors file"):
        PrecomputedTextEmbeddings(tmp_path / "none.safetensors", _config())
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 20)
    with pytest.raises(UserInputError, match=r"are not a readable safetensors file"):
        PrecomputedTextEmbeddings(junk, _config())
    only = tmp_path / "only.safetensors"
    save_file({"embeddings": torch.zeros(1, 2, 3)}, str(only))
    with pytest.raises(UserInputError, match=r"need tensors 'embeddings' and 'mask', found \['embeddings'\]"):
        PrecomputedTextEmbeddings(only, _config())


def test_save_refuses_bad_input(tmp_path):
    embeddings, mask = _pair()
    with pytest.raises(UserInputError, match=r"1 texts for 2 rows"):
        save_text_embeddings(tmp_path / "x.safetensors", ["a"], embeddings, mask)
    with pytest.raises(UserInputError, match=r"texts repeat once cleaned"):
        save_text_embeddings(tmp_path / "x.safetensors", ["a", "a "], embeddings, mask)
    with pytest.raises(UserInputError, match=r"past the real length must be zero"):
        save_text_embeddings(tmp_path / "x.safetensors", ["a", "b"], embeddings + 1, mask)
    assert not (tmp_path / "x.safetensors").exists()
