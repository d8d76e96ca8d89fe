"""The scripts in tools/: their arithmetic in closed form, and a short run on a shipped variant."""

import importlib.util
import os
import sys
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from copper_probe.training.evaluate import PolicyRunner

os.environ.setdefault("MUJOCO_GL", "egl")

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def localisation():
    return _load("localisation_check")


def test_r2_affine_is_one_for_an_affine_map_and_known_for_an_orthogonal_residual(localisation):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 2))
    y = x @ np.array([[2.0, -1.0], [0.5, 3.0]]) + np.array([4.0, -2.0])
    np.testing.assert_allclose(localisation.r2_affine(y, x), [1.0, 1.0], atol=1e-12)
    # y = signal + e, with e orthogonal to [x, 1]: the fit recovers the signal exactly, so
    # R² = ||signal − mean||² / (||signal − mean||² + ||e||²).
    design = np.c_[x, np.ones(len(x))]
    e = rng.normal(size=50)
    e -= design @ np.linalg.lstsq(design, e, rcond=None)[0]
    signal = 3.0 * x[:, 0]
    yy = (signal + e)[:, None]
    ss_signal = ((signal - signal.mean()) ** 2).sum()
    expected = ss_signal / (ss_signal + (e**2).sum())
    np.testing.assert_allclose(localisation.r2_affine(yy, x), [expected], rtol=1e-12)


@pytest.mark.slow
def test_the_expert_localises_exactly_and_a_shipped_policy_is_measured(localisation):
    runner = PolicyRunner(Path(str(files("copper_probe") / "assets" / "variants" / "no_world")))
    row = localisation.check(runner, "touch_green", 1000, 6)
    # The expert's chunk-end command is the target pad's position plus a fixed offset: R² 1 on x and y.
    assert min(row["r2_expert_xy"]) > 0.99
    assert len(row["r2_policy_xy"]) == 2 and row["median_cm_to_expert"] >= 0
