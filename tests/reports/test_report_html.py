import base64

import pytest

from copper_probe.reports.html import markdown_to_html

PNG = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mP8z8BQDwAEhQGAhKmMIQAAAABJRU5ErkJggg==")


def test_subset_renders_to_self_contained_html(tmp_path):
    (tmp_path / "plots").mkdir()
    (tmp_path / "plots" / "a.png").write_bytes(PNG)
    md = "\n".join([
        "# Title <x>", "", "Some **bold** and `co<de>` text", "continued.", "",
        "| a | b \\| c |", "|---|---|", "| 1 | `p|q` |", "| 2 & 3 | — |", "",
        "- item **one**", "- item two", "", "![plot a](plots/a.png)", "", "### Sub",
    ])
    page = markdown_to_html(md, "T", tmp_path)
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert "<h1>Title &lt;x&gt;</h1>" in page and "<h3>Sub</h3>" in page
    assert "<p>Some <strong>bold</strong> and <code>co&lt;de&gt;</code> text continued.</p>" in page
    assert "<th>a</th><th>b | c</th>" in page
    assert "<tr><td>2 &amp; 3</td><td>—</td></tr>" in page
    assert "<li>item <strong>one</strong></li>" in page
    assert f'src="data:image/png;base64,{base64.b64encode(PNG).decode()}"' in page
    assert "http://" not in page and "https://" not in page and "<link" not in page and "<script" not in page


@pytest.mark.parametrize("src", ["https://example.org/a.png", "/etc/a.png", "../a.png"])
def test_images_outside_the_report_folder_are_refused(tmp_path, src):
    with pytest.raises(ValueError, match="relative path inside the report folder"):
        markdown_to_html(f"![x]({src})", "T", tmp_path)
