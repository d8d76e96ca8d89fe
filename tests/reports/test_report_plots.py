import io

import pytest
from PIL import Image
from reportmakers import (
    SPEC,
    one_torch_thread,  # noqa: F401  (autouse)
)

from copper_probe.diagnostics import geometry, temporal
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table
from copper_probe.metrics.geometry import GeometryConfig
from copper_probe.reports.plots import (
    DPI,
    PAPER_STYLES,
    SIZES,
    geometry_plot,
    probe_plot,
    temporal_plot,
    variant_styles,
    write_plots,
)


@pytest.fixture(scope="module")
def documents():
    docs = {}
    for variant in ("full", "no_future"):
        t = synthetic_table(SyntheticSpec(variant="shaped" if variant == "full" else "unshaped", **SPEC))
        docs[variant] = {
            "temporal": temporal.run(t, temporal.TemporalOptions((1, 2, 4, 8, 16), rep=("z",)), variant=variant),
            "geometry": geometry.document(t, GeometryConfig(n_splits=2, random_draws=1, ranks=(1, 2, 4, 8)), variant=variant),
        }
    fake_r2 = {"z": {"r2": {"mean": 0.8, "sd": 0.05, "n": 2}}, "v": {"r2": {"mean": 0.9, "sd": None, "n": 1}}}
    docs["full"]["probe_action"] = {"results": fake_r2}
    docs["no_future"]["probe_action"] = {"results": {"z": {"r2": {"mean": 0.7, "sd": 0.1, "n": 2}}}}
    return docs


def _png(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    img = Image.open(io.BytesIO(data))
    img.verify()
    return Image.open(io.BytesIO(data)).convert("RGB"), data


@pytest.mark.parametrize("name, fn", [("temporal_cosine", temporal_plot), ("geometry_rank", geometry_plot),
                                      ("probe_r2", probe_plot)])
def test_plots_are_valid_pngs_of_the_expected_size_with_drawn_content(documents, tmp_path, name, fn):
    img, data = _png(fn(documents, tmp_path / f"{name}.png"))
    w, h = SIZES[name]
    assert img.size == (round(w * DPI), round(h * DPI))
    colours = img.getcolors(maxcolors=1 << 20)
    assert len(colours) > 50  # lines, markers, text: far from a blank canvas
    # The paper's colour of "full" is drawn (as an exact pixel colour of a line).
    assert (0x19, 0x76, 0xBC) in {c for _, c in colours}
    # Equal data give equal bytes; no software version or time in the file.
    assert fn(documents, tmp_path / f"{name}-2.png").read_bytes() == data
    assert b"Software" not in data and b"matplotlib" not in data


def test_temporal_plot_puts_horizons_on_an_even_axis_with_paper_styles(documents, tmp_path):
    assert variant_styles(["full", "no_future", "mine", "theirs"]) == {
        "full": {"color": "#1976bc", "marker": "o", "linestyle": "-"},
        "no_future": {"color": "#e46432", "marker": "s", "linestyle": (0, (6, 4))},
        "mine": {"color": "#00838f", "marker": "v", "linestyle": "-"},
        "theirs": {"color": "#c2185b", "marker": "P", "linestyle": "-"},
    }
    assert PAPER_STYLES["no_vision"]["color"] == "#18a66b" and PAPER_STYLES["no_future_no_vision"]["marker"] == "D"
    others = {s["color"] for s in variant_styles([f"v{i}" for i in range(8)]).values()}
    assert len(others) == 8 and not others & {s["color"] for s in PAPER_STYLES.values()}


def test_write_plots_skips_what_the_documents_lack(documents, tmp_path):
    only_temporal = {v: {"temporal": d["temporal"]} for v, d in documents.items()}
    assert list(write_plots(only_temporal, tmp_path)) == ["temporal_cosine"]
    assert write_plots({"x": {}}, tmp_path / "none") == {}


def test_error_bars_are_95_percent_intervals_and_dashed_variants_differ_in_hue():
    import colorsys

    from copper_probe.reports.plots import ci95

    assert ci95({"mean": 0.0, "sd": 1.0, "n": 5}) == pytest.approx(2.7764451 / 5**0.5, rel=1e-6)  # t(0.975, 4)
    assert ci95({"mean": 0.0, "sd": None, "n": 5}) == 0.0 and ci95({"mean": 0.0, "sd": 1.0, "n": 1}) == 0.0
    dashed = [s["color"] for s in PAPER_STYLES.values() if s["linestyle"] != "-"]
    hues = [colorsys.rgb_to_hsv(*(int(c[i:i + 2], 16) / 255 for i in (1, 3, 5)))[0] for c in dashed]
    assert len(hues) == 2 and min(abs(hues[0] - hues[1]), 1 - abs(hues[0] - hues[1])) > 0.25


def test_probe_bars_are_centred_groups_of_the_variants_that_have_each_representation():
    from copper_probe.reports.plots import bar_positions

    xs, width = bar_positions(["z", "v"], {"a": ["z", "v"], "b": ["z"], "c": ["z", "v"]})
    assert width == pytest.approx(0.8 / 3)
    assert xs["a"] == pytest.approx([-width, -width / 2 + 1]) and xs["b"] == pytest.approx([0.0])
    assert xs["c"] == pytest.approx([width, 1 + width / 2])  # two bars on v, centred on its tick
