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


# Flags that several commands share with a different default or kind, and why that is still one meaning.
SHARED_FLAG_EXCEPTIONS = {
    "--solver": "how a command fits: geometry's subspaces (fast | exact), the nuisance probe's logistic models (path | full)",
    "--threads": "train and evaluate pin 1 thread (their numbers depend on the thread count); the rest take torch's",
    "--batch-size": "train's batch is frames per optimizer step, the others' rows per model call: both the batch of one call",
    "--port": "each server has its own default port",
    "--out": "each command's output place, defaulted where it has one",
    "--masks": "the segmentation-mask folder: simulate --masks writes OUT/masks/, the folder the others read by default",
    "--dataset": "the LeRobot dataset (repeatable where several are read)",
    "--episodes-per-task": "episodes per task: drawn from a dataset, or simulated by demo / simulate",
    "--frames": "frames per episode (simulated), or of the episode (verify)",
    "--dtype": "the model's dtype: init's stored one, verify's compared one, the others' run one",
    "--world-encoder": "auto, pixels or a V-JEPA 2.1 file; inspect and verify leave it unset (meaning auto) to tell a given flag",
    "--variant": "the ablation variant: recorded (diagnostics, extract) or built (inspect, init, train)",
    "--device": "the torch device (doctor checks the one the run will use)",
    "--resize": "how frames reach the view sizes (verify's default, direct, is applied later)",
    "--space": "the vector space of each analysis (geometry: channel, similarity: flat, its paper's default)",
}


def _shared_flags() -> dict[str, list[tuple[str, object, str]]]:
    import argparse

    sub = build_parser()._subparsers._group_actions[0]
    uses: dict[str, list[tuple[str, object, str]]] = {}
    for name, p in sub.choices.items():
        for a in p._actions:
            if a.help == argparse.SUPPRESS:
                continue
            kind = "switch" if a.nargs == 0 else "value"
            for flag in a.option_strings:
                uses.setdefault(flag, []).append((name, repr(a.default), kind))
    return {f: u for f, u in uses.items() if len(u) > 1 and f not in ("-h", "--help")}


def test_a_flag_that_several_commands_take_has_one_default_and_kind_or_a_stated_reason():
    for flag, uses in _shared_flags().items():
        defaults = {d for _, d, _ in uses}
        kinds = {k for _, _, k in uses}
        if len(defaults) > 1 or len(kinds) > 1:
            assert flag in SHARED_FLAG_EXCEPTIONS, f"{flag} differs across {[u[0] for u in uses]}: {uses}"
        elif flag in SHARED_FLAG_EXCEPTIONS:
            raise AssertionError(f"{flag} no longer differs: drop it from SHARED_FLAG_EXCEPTIONS")


def test_steps_means_optimizer_steps_and_attention_draws_frames_shown():
    sub = build_parser()._subparsers._group_actions[0]
    assert [n for n, u, _ in _shared_flags().get("--steps", [])] == []  # only train shows --steps
    attention = {a.dest: a for a in sub.choices["attention"]._actions}
    assert "--frames-shown" in attention["steps"].option_strings
    args = sub.choices["attention"].parse_args(["EXPORT", "--out", "x.rrd", "--steps", "3"])
    assert args.steps_legacy == 3  # the former name still parses (mapped with a warning)
