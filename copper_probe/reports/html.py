"""Self-contained HTML from the report's Markdown, with the PNG plots embedded.

The report's Markdown uses a small subset — ATX headings, pipe tables, ``-`` lists,
paragraphs, ``**bold**``, ```code``` spans and images alone on a line — and this
module renders exactly that subset. Images are read from the report folder and
embedded as ``data:`` URIs and the style sheet is inline, so the page needs no
network and no other file.
"""

from __future__ import annotations

import base64
import html
import os
import re
from pathlib import Path

_IMAGE = re.compile(r"^!\[(?P<alt>[^\]]*)\]\((?P<src>[^)]+)\)$")
_HEADING = re.compile(r"^(#{1,6}) (.*)$")
_BOLD = re.compile(r"\*\*(.+?)\*\*")
_CELL_SPLIT = re.compile(r"(?<!\\)\|")

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.2em; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.5em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #f2f2f2; }
code { font-size: 0.9em; background: #f5f5f5; padding: 0 0.2em; word-break: break-all; }
img { max-width: 100%; }
h2 { border-bottom: 1px solid #ddd; padding-bottom: 0.2em; margin-top: 1.6em; }
"""


def _inline(text: str) -> str:
    """Escape ``text`` and render its code spans and bold runs."""
    parts = text.split("`")
    out = []
    for i, part in enumerate(parts):
        if i % 2 == 1 and i < len(parts) - 1:
            out.append(f"<code>{html.escape(part)}</code>")
        else:
            chunk = part if i % 2 == 0 else "`" + part
            out.append(_BOLD.sub(r"<strong>\1</strong>", html.escape(chunk)))
    return "".join(out)


def _cells(line: str) -> list[str]:
    body = line.strip()
    if body.startswith("|"):
        body = body[1:]
    if body.endswith("|") and not body.endswith("\\|"):
        body = body[:-1]
    return [c.strip().replace("\\|", "|") for c in _CELL_SPLIT.split(body)]


def _image(alt: str, src: str, base: Path) -> str:
    if "://" in src or src.startswith(("/", "data:")) or ".." in Path(src).parts:
        raise ValueError(f"report image '{src}' must be a relative path inside the report folder")
    path = base / src
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"></figure>'


def markdown_to_html(markdown: str, title: str, base: str | os.PathLike[str]) -> str:
    """A complete HTML page for ``markdown``; images are read relative to ``base``.

    Raises:
        ValueError: an image that is not a relative path inside ``base``.
    """
    base = Path(base)
    lines = markdown.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if not line.strip():
            i += 1
            continue
        m = _HEADING.match(line)
        if m:
            level = len(m.group(1))
            out.append(f"<h{level}>{_inline(m.group(2))}</h{level}>")
            i += 1
            continue
        m = _IMAGE.match(line.strip())
        if m:
            out.append(_image(m.group("alt"), m.group("src"), base))
            i += 1
            continue
        if line.startswith("|"):
            block = []
            while i < len(lines) and lines[i].startswith("|"):
                block.append(lines[i])
                i += 1
            head, rows = _cells(block[0]), [_cells(r) for r in block[2:]]
            out.append("<table><thead><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr></thead><tbody>")
            out += ["<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rows]
            out.append("</tbody></table>")
            continue
        if line.startswith("- "):
            out.append("<ul>")
            while i < len(lines) and lines[i].startswith("- "):
                out.append(f"<li>{_inline(lines[i][2:])}</li>")
                i += 1
            out.append("</ul>")
            continue
        para = []
        while i < len(lines) and lines[i].strip() and not (
            _HEADING.match(lines[i]) or lines[i].startswith(("|", "- ")) or _IMAGE.match(lines[i].strip())
        ):
            para.append(lines[i])
            i += 1
        out.append(f"<p>{_inline(' '.join(para))}</p>")
    return (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        f"<title>{html.escape(title)}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n"
        + "\n".join(out)
        + "\n</body>\n</html>\n"
    )
