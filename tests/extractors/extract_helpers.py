"""Small datasets, checkpoints and text files for the extraction tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

TASKS = ("stack the red block", "push the blue cube left")
CAMERAS = (("cam_high", 64, 64), ("cam_left_wrist", 32, 32), ("cam_right_wrist", 32, 32))


def _frames(rng: np.random.Generator, length: int, h: int, w: int) -> np.ndarray:
    """A bright square drifting over a textured background: frames change smoothly in time."""
    yy, xx = np.mgrid[0:h, 0:w]
    base = rng.integers(40, 200, size=(1, h, w, 3)).astype(np.float32)
    out = np.repeat(base, length, axis=0)
    x0, y0 = rng.uniform(0, w / 2), rng.uniform(0, h / 2)
    vx, vy = rng.uniform(0.2, 0.6, size=2)
    for t in range(length):
        cx, cy = x0 + vx * t, y0 + vy * t
        inside = (np.abs(xx - cx) < w / 6) & (np.abs(yy - cy) < h / 6)
        out[t][inside] = (250, 30 + 4 * t % 200, 40)
    return out.astype(np.uint8)


def write_tiny_dataset(root: Path, episodes_per_task: int = 3, length: int = 40, seed: int = 0,
                       cameras=CAMERAS, tasks=TASKS) -> Path:  # fmt: skip
    """A LeRobot v3.0 dataset with PNG frames (no video encoding: fast)."""
    from copper_probe.data.lerobot_write import write_dataset

    rng = np.random.default_rng(seed)
    episodes = []
    for task in tasks:
        for _ in range(episodes_per_task):
            ep = {"task": task}
            for name, h, w in cameras:
                ep[f"observation.images.{name}"] = _frames(rng, length, h, w)
            t = np.arange(length, dtype=np.float32)[:, None]
            ep["observation.state"] = (np.sin(t / 7.0 + rng.uniform(0, 3, size=(1, 14)))).astype(np.float32)
            ep["action"] = (np.cos(t / 5.0 + rng.uniform(0, 3, size=(1, 14)))).astype(np.float32)
            episodes.append(ep)
    return write_dataset(root, episodes, fps=10, video=False)


def write_text_file(path: Path, width: int = 24, length: int = 8, tasks=TASKS, seed: int = 0) -> Path:
    """Precomputed text embeddings for ``tasks`` in the documented file format."""
    from copper_probe.models.text_encoder import save_text_embeddings

    gen = torch.Generator().manual_seed(seed)
    emb = torch.randn(len(tasks), length, width, generator=gen)
    lengths = torch.tensor([length - 2 - i % 3 for i in range(len(tasks))])
    mask = torch.arange(length)[None] < lengths[:, None]
    return save_text_embeddings(path, list(tasks), emb * mask[..., None], mask, encoder="seeded test embeddings")


def tiny_setup(tmp: Path, **dataset_kw) -> tuple[Path, Path, Path]:
    """(checkpoint folder, dataset root, text embeddings file) under ``tmp``."""
    from copper_probe.training.init import init_checkpoint

    ds = write_tiny_dataset(tmp / "ds", **dataset_kw)
    ckpt = init_checkpoint("tiny-robotwin", tmp / "ckpt", seed=3, dataset=ds)
    text = write_text_file(tmp / "text.safetensors")
    return ckpt, ds, text


def write_tiny_umt5(root: Path, width: int = 24) -> Path:
    """A real (tiny, random) umT5 encoder and a word-level tokenizer in the release's folder layout."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast, UMT5Config, UMT5EncoderModel

    from copper_probe.models.text_encoder import INSTRUCTION_TEMPLATE

    text = " ".join([INSTRUCTION_TEMPLATE.format(task=""), *TASKS])
    words = ["<pad>", "</s>", "<unk>", *sorted(set(text.split()))]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")
    fast.save_pretrained(root / "tokenizer")
    cfg = UMT5Config(vocab_size=len(words), d_model=width, d_kv=8, d_ff=32, num_layers=1, num_heads=2,
                     relative_attention_num_buckets=8, pad_token_id=0, eos_token_id=1, decoder_start_token_id=0)  # fmt: skip
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        UMT5EncoderModel(cfg).save_pretrained(root / "text_encoder", safe_serialization=True)
    return root
