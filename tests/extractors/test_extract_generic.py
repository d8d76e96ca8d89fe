"""The generic extractor on two small policies built here, and a perturbation-invariant toy."""

from __future__ import annotations

import json

import pytest
import torch
from extract_helpers import write_tiny_dataset
from torch import nn

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.extractors.generic import (
    GenericModel,
    extract_model,
    frames_as_float,
    state_tensor,
)
from copper_probe.extractors.sampling import SamplingConfig
from copper_probe.io import load_export, save_feature_file

CAM = "observation.images.cam_high"
SAMPLING = SamplingConfig(frames_per_episode=4, attention_frames=0)


class CNNPolicy(nn.Module):
    """Conv encoder -> pooled feature (z) -> action head."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Conv2d(3, 8, 5, stride=2), nn.ReLU(), nn.Conv2d(8, 12, 3, stride=2), nn.ReLU(),
                                     nn.AdaptiveAvgPool2d(2), nn.Flatten())  # fmt: skip
        self.head = nn.Linear(48, 14)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(image))


class TransformerPolicy(nn.Module):
    """Patch tokens + a state token through two encoder layers; z = the tokens, v = the patch embeddings."""

    def __init__(self) -> None:
        super().__init__()
        self.patch = nn.Conv2d(3, 16, 8, stride=8)  # 32x32 -> 4x4 patches
        self.state_in = nn.Linear(14, 16)
        layer = nn.TransformerEncoderLayer(16, 2, 32, dropout=0.0, batch_first=True)
        self.blocks = nn.TransformerEncoder(layer, 2, enable_nested_tensor=False)
        self.head = nn.Linear(16, 14)

    def embed(self, image: torch.Tensor) -> torch.Tensor:
        return self.patch(image).flatten(2).transpose(1, 2)  # (B, 16, C)

    def forward(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        tokens = torch.cat([self.state_in(state)[:, None], self.embed(image)], dim=1)  # (B, 17, C)
        return self.head(self.blocks(tokens)[:, 0])


class StateOnly(nn.Module):
    """Reads only the robot state: every image perturbation leaves its output unchanged."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(14, 24), nn.Tanh(), nn.Linear(24, 6))

    def forward(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.encoder(state)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield write_tiny_dataset(tmp_path_factory.mktemp("generic") / "ds", episodes_per_task=2)
    torch.set_num_threads(threads)


def _seeded(cls: type[nn.Module]) -> nn.Module:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return cls().eval()


def test_cnn_policy_hook_gives_the_encoder_output(dataset, tmp_path):
    policy = _seeded(CNNPolicy)

    def adapter(batch):
        return (frames_as_float(batch, CAM, (48, 48)),)

    model = GenericModel(policy, adapter, z_module="encoder", cameras=[CAM])
    summary = extract_model(model, [dataset], tmp_path / "e", horizon=8, sampling=SAMPLING, batch_size=7)
    assert summary["rows"] == 4 * 40 + 4 * 4 * 5
    table = load_export(tmp_path / "e")
    assert tuple(table.reps["z"].shape) == (160, 48)
    assert tuple(table.action.shape) == (160, 8, 14)
    # Recompute one clean row and one perturbed row by hand.
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.data.perturbations import apply_perturbation

    ds = open_dataset(dataset)
    row = 17
    ep, fr = int(table.episode[row]), int(table.frame[row])
    image = ds.frames(ep, [fr], [CAM])[CAM]  # (1, H, W, 3)

    def encode(img):
        x = torch.from_numpy(img).permute(0, 3, 1, 2).float() / 255.0
        x = torch.nn.functional.interpolate(x, size=(48, 48), mode="bilinear", antialias=True, align_corners=False)
        with torch.inference_mode():
            return policy.encoder(x * 2 - 1)[0]

    torch.testing.assert_close(table.reps["z"][row], encode(image), rtol=0, atol=1e-5)
    p = table.perturbed
    j = int(((p.row == int(p.row[0])) & (p.kind == 1)).nonzero()[0, 0])
    ep, fr = int(table.episode[p.row[j]]), int(table.frame[p.row[j]])
    dim = apply_perturbation("illumination", ds.frames(ep, [fr], [CAM])[CAM][0])
    torch.testing.assert_close(p.reps["z"][j], encode(dim[None]), rtol=0, atol=1e-5)


def test_transformer_policy_z_and_v(dataset, tmp_path, capsys):
    policy = _seeded(TransformerPolicy)

    def adapter(batch):
        return {"image": frames_as_float(batch, "observation.images.cam_left_wrist"), "state": state_tensor(batch)}

    model = GenericModel(policy, adapter, z_module="blocks.layers.1", v_module="patch",
                         cameras=["observation.images.cam_left_wrist"], needs_state=True)  # fmt: skip
    extract_model(model, [dataset], tmp_path / "e", horizon=8, sampling=SAMPLING, variant="tiny-transformer")
    table = load_export(tmp_path / "e")
    assert tuple(table.reps["z"].shape[1:]) == (17, 16)
    assert tuple(table.reps["v"].shape[1:]) == (16, 4, 4)
    assert table.variant == "tiny-transformer"
    assert main(["paired", str(tmp_path / "e"), "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["results"]["z"]["cosine"]["n"] == 4 * 4 * 5


def test_perturbation_invariant_model_has_cosine_one_and_energy_zero(dataset, tmp_path, capsys):
    model = GenericModel(_seeded(StateOnly), lambda b: (frames_as_float(b, CAM), state_tensor(b)),
                         z_module="encoder", cameras=[CAM], needs_state=True)  # fmt: skip
    extract_model(model, [dataset], tmp_path / "e", horizon=8, sampling=SAMPLING)
    table = load_export(tmp_path / "e")
    torch.testing.assert_close(table.perturbed.reps["z"], table.reps["z"][table.perturbed.row], rtol=0, atol=0)
    features = save_feature_file(table, tmp_path / "f.npz")
    assert main(["paired", str(features), "--json", "-"]) == 0
    out = capsys.readouterr().out
    paired = json.loads(out[: out.rindex("}") + 1])["results"]["z"]
    assert paired["cosine"]["mean"] == pytest.approx(1.0, abs=1e-6)
    assert paired["normalized_l2"]["mean"] == 0.0
    assert main(["geometry", str(features), "--splits", "2", "--ranks", "1,2", "--rank", "2", "--random-draws", "2",
                 "--json", "-"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    geometry = json.loads(out[: out.rindex("}") + 1])["results"]["z"]
    assert geometry["energy"]["mean"] == 0.0


def test_generic_bad_input(dataset, tmp_path):
    policy = _seeded(CNNPolicy)
    with pytest.raises(UserInputError, match="has no module 'encodr' .*top-level modules: encoder, head"):
        GenericModel(policy, lambda b: (), z_module="encodr", cameras=[CAM])
    with pytest.raises(UserInputError, match="name the module whose output is z"):
        GenericModel(policy, lambda b: (), cameras=[CAM])
    with pytest.raises(UserInputError, match="has no method 'act'"):
        GenericModel(policy, lambda b: (), z_module="encoder", cameras=[CAM], method="act")
    missing = GenericModel(policy, lambda b: (), z_module="encoder", cameras=["observation.images.top"])
    with pytest.raises(UserInputError, match="the model reads observation.images.top"):
        extract_model(missing, [dataset], tmp_path / "a", horizon=8, sampling=SAMPLING)
    wrong = GenericModel(policy, lambda b: frames_as_float(b, CAM), z_module="encoder", cameras=[CAM])
    with pytest.raises(UserInputError, match="return a dict of keyword arguments or a tuple"):
        extract_model(wrong, [dataset], tmp_path / "b", horizon=8, sampling=SAMPLING)
    unused = GenericModel(_seeded(TransformerPolicy), lambda b: (frames_as_float(b, "observation.images.cam_left_wrist"),),
                          z_module="head", cameras=["observation.images.cam_left_wrist"], method="embed")  # fmt: skip
    with pytest.raises(UserInputError, match="module 'head' did not run during the model call"):
        extract_model(unused, [dataset], tmp_path / "c", horizon=8, sampling=SAMPLING)
    state_free = GenericModel(policy, lambda b: (state_tensor(b),), z_module="encoder", cameras=[CAM])
    with pytest.raises(UserInputError, match="needs_state=True"):
        extract_model(state_free, [dataset], tmp_path / "d", horizon=8, sampling=SAMPLING)
    with pytest.raises(UserInputError, match="horizon must be >= 1"):
        extract_model(unused, [dataset], tmp_path / "e", horizon=0)
