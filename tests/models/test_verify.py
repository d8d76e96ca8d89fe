"""``copper-probe verify --dataset``: both implementations on the frames of a real dataset.

The "released" package here is a stand-in: the toolkit's own compactor and sampler
behind the released constructor keywords and call signatures (as in
test_cli_models.py), which also saves the inputs it receives. It checks verify's
dataset path, not parity: with equal code the differences must be exactly 0, the
inputs must be the dataset's frames, the precomputed text rows and the checkpoint's
DINO patches, and a stand-in that is off by a known amount must be reported by that
amount.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from copper_ckpt_helpers import forget_reference, write_reference
from umt5_helpers import write_umt5_tree

from copper_probe.cli import main
from copper_probe.data.lerobot_write import write_dataset
from copper_probe.errors import UserInputError
from copper_probe.extractors.verify import verify_against_reference
from copper_probe.models.checkpoint import load_policy, read_checkpoint, write_toolkit
from copper_probe.models.text_encoder import save_text_embeddings
from copper_probe.models.world_encoder import WorldEncoderConfig, build_world_encoder

GOLDEN_VJEPA = Path(__file__).resolve().parents[1] / "fixtures" / "vjepa_golden" / "vjepa2_1_tiny.pt"
TASKS = ("stack the blocks", "open the drawer")
CAMERAS = {"cam_high": (32, 48), "cam_left_wrist": (32, 32), "cam_right_wrist": (32, 32)}
LENGTH = 6  # frames per episode

@pytest.fixture(autouse=True)
def _forget_reference():
    yield
    forget_reference()


def _frames(seed: int, height: int, width: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(LENGTH, height, width, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A two-episode RoboTwin-like dataset (PNG frames), a checkpoint made for it, text embeddings."""
    base = tmp_path_factory.mktemp("verify")
    episodes = []
    for e, task in enumerate(TASKS):
        episode = {"task": task, "observation.state": np.zeros((LENGTH, 14), np.float32),
                   "action": np.zeros((LENGTH, 14), np.float32)}  # fmt: skip
        for c, (name, (h, w)) in enumerate(CAMERAS.items()):
            episode[f"observation.images.{name}"] = _frames(10 * e + c, h, w)
        episodes.append(episode)
    ds = write_dataset(base / "ds", episodes, fps=10, video=False)
    assert main(["init", str(base / "ck"), "--preset", "tiny-robotwin", "--dataset", str(ds), "--seed", "3"]) == 0
    cfg = load_policy(base / "ck").config
    gen = torch.Generator().manual_seed(0)
    mask = torch.arange(cfg.text_max_tokens)[None] < torch.tensor([[3], [5]])  # (2, L): padded rows
    emb = torch.randn(2, cfg.text_max_tokens, cfg.text_dim, generator=gen) * mask[..., None]
    save_text_embeddings(base / "text.safetensors", list(TASKS), emb, mask, encoder="test rows")
    return {"base": base, "ds": ds, "ck": base / "ck", "text": base / "text.safetensors", "episodes": episodes,
            "emb": emb, "mask": mask}  # fmt: skip


def _verify(world, ref, *extra):
    return main(["verify", str(world["ck"]), "--reference", str(ref), "--dataset", str(world["ds"]),
                 "--world-encoder", "pixels", "--text-embeddings", str(world["text"]), *extra])  # fmt: skip


def test_dataset_inputs_reach_both_sides(world, tmp_path, capsys):
    ref = write_reference(tmp_path / "ref")
    assert _verify(world, ref, "--episode", "1", "--seed", "7", "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["inputs"] == "dataset" and result["dtype"] == "float32" and result["batch"] == 4
    for key in ("z_max_abs_diff", "attn_max_abs_diff", "v_max_abs_diff", "coords_max_abs_diff"):
        assert result[key] == 0.0, key
    # 4 frames spread over 6: round(i * 5 / 3) for i = 0..3.
    assert result["dataset"]["frames"] == [0, 2, 3, 5] and result["dataset"]["episode"] == 1
    assert result["dataset"]["task"] == TASKS[1]
    assert result["dataset"]["cameras"] == [f"observation.images.{c}" for c in CAMERAS]
    assert result["world_encoder"] == {"kind": "pixels", "projection": "orthogonal", "out_dim": 32, "seed": 7,
                                       "patch_size": 16}  # fmt: skip
    assert result["text"]["source"] == "precomputed" and result["text"]["encoder"] == "test rows"

    # What the released side received, against the dataset's frames as written (no resize at these sizes).
    got = torch.load(ref / "dump" / "compactor.pt", weights_only=True)
    frames = [0, 2, 3, 5]
    views = [torch.from_numpy(world["episodes"][1][f"observation.images.{c}"][frames]).permute(0, 3, 1, 2).float()
             * (2 / 255) - 1 for c in CAMERAS]  # fmt: skip
    pixels = build_world_encoder(WorldEncoderConfig(kind="pixels", pixel_projection="orthogonal", out_dim=32, seed=7))
    expected = pixels([v.unsqueeze(2) for v in views])  # (4, N, 32)
    assert got["tokens"].shape == (4, 6 + 4 + 4, 32)
    torch.testing.assert_close(got["tokens"], expected, rtol=0, atol=1e-6)
    assert torch.equal(got["context"], world["emb"][[1, 1, 1, 1]])
    assert torch.equal(got["mask"], world["mask"][[1, 1, 1, 1]])
    patches = torch.load(ref / "dump" / "sampler.pt", weights_only=True)["patches"]
    dino = load_policy(world["ck"]).policy.current_spatial_dino_encoder
    with torch.no_grad():
        torch.testing.assert_close(patches, dino(views), rtol=0, atol=1e-6)


def test_a_reference_that_differs_is_reported_by_how_much(world, tmp_path, capsys):
    assert _verify(world, write_reference(tmp_path / "ref", offset=0.5), "--frames", "2", "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["z_max_abs_diff"] == pytest.approx(0.5, abs=1e-6)
    assert result["attn_max_abs_diff"] == 0.0 and result["v_max_abs_diff"] == 0.0
    assert result["dataset"]["frames"] == [0, 5] and result["dataset"]["episode"] == 0


def test_text_output_names_the_inputs(world, tmp_path, capsys):
    assert _verify(world, write_reference(tmp_path / "ref"), "--frames", "1", "--dtype", "bfloat16") == 0
    out = capsys.readouterr().out
    assert "inputs: dataset   dtype: bfloat16   batch: 1" in out
    assert '"kind": "pixels"' in out and "z_max_abs_diff: 0.000e+00" in out and "dino: the checkpoint's" in out


def test_random_mode_says_so(world, tmp_path, capsys):
    assert main(["verify", str(world["ck"]), "--reference", str(write_reference(tmp_path / "ref")), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["inputs"] == "seeded-random" and result["seed"] == 0 and "dataset" not in result
    assert result["v_max_abs_diff"] == 0.0


def test_shape_disagreement_is_an_error(world, tmp_path):
    with pytest.raises(UserInputError, match=r"returns v_t of shape \[4, 7, 32\], this toolkit \[4, 8, 32\]"):
        verify_against_reference(world["ck"], write_reference(tmp_path / "ref", drop_last=True), dataset=world["ds"],
                                 world_encoder="pixels", text_embeddings=world["text"])  # fmt: skip


def _library(world, ref, **changes):
    kwargs = {"dataset": world["ds"], "world_encoder": "pixels", "text_embeddings": world["text"], **changes}
    return verify_against_reference(world["ck"], ref, **kwargs)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"frames": 0}, r"--frames must be a whole number >= 1, got 0"),
        ({"frames": 7}, r"episode 0 has 6 frames, fewer than --frames 7; lower --frames"),
        ({"episode": 9}, r"episode 9 does not exist in .* \(episodes: 0\.\.1, 2 in all\)"),
        ({"cameras": ["cam_high"]}, r"--cameras names 1 cameras; the checkpoint has 3 views"),
        ({"cameras": ["cam_high", "cam_high", "nope"]}, r"camera 'nope' is not in the dataset"),
        ({"text_tokenizer": "tok"}, r"--text-tokenizer tok is only read with the umT5 encoder.*drop --text-tokenizer"),
    ],
)
def test_bad_dataset_options(world, tmp_path, changes, message):
    with pytest.raises(UserInputError, match=message):
        _library(world, write_reference(tmp_path / "ref"), **changes)


def test_cli_errors_are_one_line(world, tmp_path, capsys):
    assert _verify(world, write_reference(tmp_path / "ref"), "--frames", "7") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fewer than --frames 7" in err


def test_encoder_errors(world, tmp_path):
    ref = write_reference(tmp_path / "ref")
    # Without --world-encoder, verify plans the world source as extraction does: this 32-wide model reads
    # the pixel patches (V-JEPA 2.1 ViT-L gives 1024-wide tokens).
    assert _library(world, ref, world_encoder=None)["world_encoder"]["kind"] == "pixels"
    with pytest.raises(UserInputError, match=r"searched: .*absent\.pt.*pass --world-encoder PATH"):
        _library(world, ref, world_encoder=tmp_path / "absent.pt")
    with pytest.raises(UserInputError, match=r"reads 32-wide world tokens but V-JEPA 2\.1 ViT-L gives 1024"):
        _library(world, ref, world_encoder=GOLDEN_VJEPA)
    with pytest.raises(UserInputError, match=r"precomputed text embeddings not found: expected a \.safetensors file"):
        _library(world, ref, text_embeddings=tmp_path / "none.safetensors")
    with pytest.raises(UserInputError, match=r"umT5 text encoder not found \(searched: "):
        _library(world, ref, text_embeddings=None)
    with pytest.raises(UserInputError, match=r"pass --text-encoder or --text-embeddings, not both"):
        _library(world, ref, text_encoder=tmp_path)
    with pytest.raises(UserInputError, match=r"verify runs in float32 or bfloat16, got torch\.float16"):
        _library(world, ref, dtype=torch.float16)


def test_dataset_options_need_a_dataset(world, tmp_path, capsys):
    ref = write_reference(tmp_path / "ref")
    args = ["verify", str(world["ck"]), "--reference", str(ref), "--frames", "2", "--world-encoder", "pixels"]
    assert main(args) == 2
    assert "--world-encoder, --frames only shape dataset inputs, but no --dataset was given" in capsys.readouterr().err
    with pytest.raises(UserInputError, match=r"--resize only shape dataset inputs"):
        verify_against_reference(world["ck"], ref, resize="center_crop")


def test_views_the_dataset_lacks(world, tmp_path):
    assert main(["init", str(tmp_path / "lib"), "--preset", "tiny-libero"]) == 0
    with pytest.raises(UserInputError, match=r"checkpoint's views are observation\.images\.image, .*pass --cameras"):
        verify_against_reference(tmp_path / "lib", write_reference(tmp_path / "ref"), dataset=world["ds"],
                                 world_encoder="pixels", text_embeddings=world["text"])  # fmt: skip


def test_a_user_module_world_encoder_cannot_be_rebuilt(world, tmp_path):
    raw = read_checkpoint(world["ck"])
    write_toolkit(tmp_path / "mod", raw.config.replace(world_encoder="module"), raw.tensors)
    with pytest.raises(UserInputError, match=r"world encoder is 'module', which the toolkit cannot build; pass --world-encoder pixels"):
        verify_against_reference(tmp_path / "mod", write_reference(tmp_path / "ref"), dataset=world["ds"],
                                 text_embeddings=world["text"])  # fmt: skip


def test_a_stale_reference_import_is_refused(world, tmp_path):
    first = write_reference(tmp_path / "a")
    verify_against_reference(world["ck"], first)
    with pytest.raises(UserInputError, match=r"already imported from .*/a/wan_va.*run verify in a fresh Python"):
        verify_against_reference(world["ck"], write_reference(tmp_path / "b"))


LIBERO_TASK = "put the bowl on the plate"
LIBERO_CAMERAS = {"image": 20, "wrist_image": 21}  # camera -> seed of its frames


@pytest.fixture(scope="module")
def libero(tmp_path_factory):
    """A LIBERO-like dataset and a checkpoint for it inside a release tree with a tiny umT5."""
    from copper_probe.models.text_encoder import build_prompt

    base = tmp_path_factory.mktemp("libero")
    episode = {"task": LIBERO_TASK, "observation.state": np.zeros((LENGTH, 8), np.float32),
               "action": np.zeros((LENGTH, 7), np.float32)}  # fmt: skip
    episode.update({f"observation.images.{c}": _frames(s, 32, 32) for c, s in LIBERO_CAMERAS.items()})
    ds = write_dataset(base / "ds", [episode], fps=10, video=False)
    root = base / "pretrained_weights"
    ck = root / "copper_policy" / "libero"
    assert main(["init", str(ck), "--preset", "tiny-libero", "--dataset", str(ds)]) == 0
    text_dir = write_umt5_tree(root, build_prompt(LIBERO_TASK).lower().split(), 24, heads=2, d_ff=16, layers=1)
    return {"ds": ds, "ck": ck, "text_dir": text_dir, "episode": episode}


def test_libero_clips_and_the_umt5_found_beside_the_checkpoint(libero, tmp_path, capsys):
    from transformers import AutoTokenizer, UMT5EncoderModel

    from copper_probe.models.text_encoder import build_prompt

    text_dir, ref = libero["text_dir"], write_reference(tmp_path / "ref")
    assert main(["verify", str(libero["ck"]), "--reference", str(ref), "--dataset", str(libero["ds"]),
                 "--world-encoder", "pixels", "--json"]) == 0  # fmt: skip
    result = json.loads(capsys.readouterr().out)
    assert result["dataset"]["frames"] == [0, 2, 3, 5] and result["dataset"]["previous_frames"] == [0, 1, 2, 4]
    assert result["text"]["source"] == "umt5" and result["text"]["path"] == str(text_dir / "text_encoder")
    assert result["text"]["overflow"] == "truncate"
    for key in ("z_max_abs_diff", "attn_max_abs_diff", "v_max_abs_diff", "coords_max_abs_diff"):
        assert result[key] == 0.0, key
    # The released side got umT5's embeddings of the templated prompt, truncated to 8 tokens, zero past the mask.
    tokenizer = AutoTokenizer.from_pretrained(str(text_dir / "tokenizer"))
    model = UMT5EncoderModel.from_pretrained(str(text_dir / "text_encoder"), dtype=torch.bfloat16)
    batch = tokenizer([build_prompt(LIBERO_TASK)], padding="max_length", max_length=8, truncation=True,
                      return_tensors="pt")  # fmt: skip
    with torch.no_grad():
        hidden = model(**batch).last_hidden_state * batch["attention_mask"][..., None]  # (1, 8, 24)
    got = torch.load(ref / "dump" / "compactor.pt", weights_only=True)
    assert torch.equal(got["mask"], batch["attention_mask"].bool().expand(4, -1))
    torch.testing.assert_close(got["context"], hidden.float().expand(4, -1, -1), rtol=0, atol=0)


def test_libero_vjepa_reads_previous_and_current_frames(libero, tmp_path, monkeypatch):
    from copper_probe.models import world_encoder
    from copper_probe.models.world_encoder import VJEPA21Architecture

    # The golden tiny V-JEPA 2.1 (width 32 = the tiny policy's world width) stands in for ViT-L.
    tiny = VJEPA21Architecture(embed_dim=32, depth=12, num_heads=2, mlp_ratio=1.0)
    from copper_probe.extractors import verify as verify_module

    monkeypatch.setattr(world_encoder, "VIT_LARGE", tiny)
    monkeypatch.setattr(verify_module, "VIT_LARGE", tiny)
    ref = write_reference(tmp_path / "ref")
    result = verify_against_reference(libero["ck"], ref, dataset=libero["ds"], world_encoder=GOLDEN_VJEPA,
                                      frames=3)  # fmt: skip
    assert result["world_encoder"] == {"kind": "vjepa2_1", "path": str(GOLDEN_VJEPA), "precision": "float32"}
    assert result["dataset"]["frames"] == [0, 2, 5] and result["dataset"]["previous_frames"] == [0, 1, 4]
    assert result["z_max_abs_diff"] == 0.0 and result["attn_max_abs_diff"] == 0.0
    encoder = build_world_encoder(WorldEncoderConfig(weights=str(GOLDEN_VJEPA), vjepa=tiny))

    def views(ids):
        return [torch.from_numpy(libero["episode"][f"observation.images.{c}"][ids]).permute(0, 3, 1, 2).float()
                * (2 / 255) - 1 for c in LIBERO_CAMERAS]  # fmt: skip

    clips = [torch.stack([p, c], dim=2) for p, c in zip(views([0, 1, 4]), views([0, 2, 5]), strict=True)]
    got = torch.load(ref / "dump" / "compactor.pt", weights_only=True)["tokens"]
    torch.testing.assert_close(got, encoder(clips), rtol=0, atol=1e-5)
    # Frame 0 repeats itself; the later clips differ from a still frame.
    still = encoder([torch.stack([c, c], dim=2) for c in views([0, 2, 5])])
    torch.testing.assert_close(got[0], still[0], rtol=0, atol=1e-5)
    assert (got[1:] - still[1:]).abs().max() > 1e-2
