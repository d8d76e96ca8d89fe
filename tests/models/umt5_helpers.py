"""A tiny umT5 text encoder (random weights) with a WordLevel tokenizer, for the model tests."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch


def write_umt5_tree(root: Path, words: Sequence[str], width: int, *, heads: int, d_ff: int, layers: int) -> Path:
    """Write the release's ``text_encoder/wan22_ti2v_5b/{tokenizer,text_encoder}`` layout under ``root``.

    The vocabulary is the special tokens then ``words`` (lower-cased by the tokenizer);
    the weights are drawn from seed 0 without touching the caller's random state.
    Returns the ``wan22_ti2v_5b`` folder.
    """
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast, UMT5Config, UMT5EncoderModel

    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2}
    for word in words:
        vocab.setdefault(word, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")
    base = root / "text_encoder" / "wan22_ti2v_5b"
    fast.save_pretrained(str(base / "tokenizer"))
    config = UMT5Config(vocab_size=len(vocab), d_model=width, d_kv=4, num_heads=heads, d_ff=d_ff, num_layers=layers,
                        relative_attention_num_buckets=8, relative_attention_max_distance=16)  # fmt: skip
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        UMT5EncoderModel(config).save_pretrained(str(base / "text_encoder"))
    return base
