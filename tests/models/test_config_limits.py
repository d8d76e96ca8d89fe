"""An untrusted config cannot make the toolkit build something absurd: sizes are checked first."""

from __future__ import annotations

import json

import pytest

from copper_probe.cli import main
from copper_probe.models.config import PolicyConfig, tiny_preset


def _write(tmp_path, **changes):
    from copper_probe.training.init import init_checkpoint

    ckpt = init_checkpoint("tiny-robotwin", tmp_path / "ck", seed=0)
    doc = json.loads((ckpt / "config.json").read_text())
    for k, v in changes.items():
        if k == "views":
            doc["config"]["views"][0].update(v)
        elif k == "dino":
            doc["config"]["dino"].update(v)
        else:
            doc["config"][k] = v
    (ckpt / "config.json").write_text(json.dumps(doc))
    return ckpt


@pytest.mark.parametrize(("changes", "message"), [
    ({"views": {"height": 1_000_000, "width": 1_000_000}}, "sides must be integers from 1 to 8192"),
    ({"hidden_dim": 10**9}, "hidden_dim=1000000000 exceeds the limit 65536"),
    ({"num_layers": 10**6}, "num_layers=1000000 exceeds the limit 256"),
    ({"compact_dim": 12.5}, "model config field 'compact_dim': expected int, got float '12.5'"),
    ({"dino": {"hidden_size": 10**9}}, "DinoConfig.hidden_size=1000000000 must be an integer from 1 to 65536"),
])  # fmt: skip
def test_absurd_sizes_are_refused_at_once(tmp_path, capsys, changes, message):
    ckpt = _write(tmp_path, **changes)
    assert main(["inspect", str(ckpt)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err


def test_the_released_sizes_stay_within_the_limits():
    from copper_probe.models.config import get_preset

    for name in ("libero", "robotwin", "realrobot"):
        assert get_preset(name).num_queries > 0
    cfg = tiny_preset("robotwin")
    assert PolicyConfig.from_dict(cfg.to_dict()) == cfg
