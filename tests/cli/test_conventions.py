"""The CLI's shared conventions: ``--json [FILE]`` in every command, flags named in setting errors, exit 1 for bugs."""

import json
from pathlib import Path

import pytest

from copper_probe.cli import build_parser, main
from copper_probe.diagnostics import DIAGNOSTICS, TABLE_DIAGNOSTICS
from copper_probe.diagnostics.base import flag_fields
from copper_probe.io import save_feature_file
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"
SPEC = SyntheticSpec(tasks=2, episodes_per_task=4, frames=24, frames_per_episode=4, dim=24, temporal_rank=4, horizon=2)


@pytest.fixture(scope="module")
def features(tmp_path_factory):
    return save_feature_file(synthetic_table(SPEC), tmp_path_factory.mktemp("feat") / "shaped.npz")


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_every_command_takes_json_with_an_optional_file():
    sub = build_parser()._subparsers._group_actions[0]
    without = {"demo", "simulate", "init", "convert", "explore", "report", "train"}  # they write folders, not documents
    for name, p in sub.choices.items():
        actions = {a.dest: a for a in p._actions}
        if name in without:
            continue
        assert "json" in actions, name
        assert actions["json"].nargs == "?" and actions["json"].const == "-", name


def test_dataset_json_alone_prints_and_with_a_file_writes(capsys, tmp_path):
    ds = FIXTURES / "v30_av1"
    rc, out, err = _run(capsys, "dataset", ds, "--json")
    assert rc == 0 and err == ""
    printed = json.loads(out)
    target = tmp_path / "ds.json"
    rc, out, err = _run(capsys, "dataset", ds, "--json", target)
    assert rc == 0 and "episode" in out  # the text summary still prints
    assert json.loads(target.read_text()) == printed


def test_json_never_replaces_a_file_that_is_not_json(capsys, tmp_path, features):
    ckpt = tmp_path / "policy.pt"
    ckpt.write_bytes(b"weights")
    rc, out, err = _run(capsys, "temporal", features, "--json", ckpt)
    assert rc == 2 and err.count("\n") == 1
    assert "--json" in err and "exists and is not a .json file; refusing to replace it" in err
    assert ckpt.read_bytes() == b"weights"


def test_diagnostic_flags_come_from_the_options_fields():
    sub = build_parser()._subparsers._group_actions[0]
    for diag in TABLE_DIAGNOSTICS:
        actions = {a.dest: a for a in sub.choices[diag.name]._actions}
        for field, flag in flag_fields(diag.options):
            assert field.name in actions, (diag.name, field.name)
            action = actions[field.name]
            assert flag.names[0] in action.option_strings
            if not flag.switch and flag.action != "store_false":
                assert action.default == field.default, (diag.name, field.name)
    assert set(DIAGNOSTICS) == {"temporal", "geometry", "paired", "probe", "similarity", "focus", "mask-patches"}


def test_a_setting_outside_its_limits_names_the_flag_on_the_command_line(capsys, features):
    rc, out, err = _run(capsys, "geometry", features, "--rank", "0")
    assert rc == 2 and err == "copper-probe: error: --rank: expected an integer >= 1, got 0\n"
    rc, out, err = _run(capsys, "probe", features, "--splits", "0")
    assert rc == 2 and err == "copper-probe: error: --splits: expected an integer >= 1, got 0\n"
    rc, out, err = _run(capsys, "temporal", features, "--stride", "0")
    assert rc == 2 and err == "copper-probe: error: --stride: expected an integer >= 1, got 0\n"


def test_an_internal_failure_exits_1_with_one_line(capsys, features, monkeypatch):
    import copper_probe.diagnostics.paired as paired_mod

    def broken(*args, **kwargs):
        raise RuntimeError("an invariant broke")

    monkeypatch.setattr(paired_mod, "paired", broken)
    rc, out, err = _run(capsys, "paired", features)
    assert rc == 1 and err.count("\n") == 1
    assert "internal error in 'paired': RuntimeError: an invariant broke" in err and "rerun with -v" in err
    rc, out, err = _run(capsys, "-v", "paired", features)
    assert rc == 1 and "Traceback" in err and "the traceback is above" in err
