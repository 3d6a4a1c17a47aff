"""One self-contained HTML report: CSS inline, figures as base64 data URIs, no external links.

A report is a title and a list of :class:`Section`; a section holds blocks (:class:`Paragraph`,
:class:`Image`, :class:`Table`, :class:`Code`, :class:`KeyValues`, :class:`Verdicts`, or a
nested :class:`Section`). :func:`build_report` renders and writes it atomically. The
reports themselves are assembled in :mod:`coadapt.pages.run_report` and
:mod:`coadapt.pages.sweep_report`; the paper's claims are checked in
:mod:`coadapt.report.claims` (each a :class:`coadapt.report.analysis.Verdict`).

The page is the jinja2 template ``templates/report.html.j2`` with ``templates/report.css``
inlined; this module turns the blocks into the plain values it renders. Every text is
HTML-escaped (as ``html.escape`` does); nothing in the output depends on the time unless a
caller passes it in.
"""

from __future__ import annotations

import base64
import html
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import jinja2
import numpy as np
import pandas as pd
from markupsafe import Markup
from matplotlib.figure import Figure

from coadapt.errors import UserError
from coadapt.io import atomic_write_text
from coadapt.report.analysis import Verdict
from coadapt.report.figures import figure_bytes

# --------------------------------------------------------------------------------------------
# Blocks
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Paragraph:
    """Plain text; blank lines separate paragraphs."""

    text: str


@dataclass(frozen=True)
class Image:
    """A figure (rendered to PNG), PNG bytes, or a ``.png``/``.svg``/``.gif`` file, embedded
    inline (an animated GIF plays in the page)."""

    image: Figure | bytes | str | os.PathLike[str]
    caption: str = ""
    alt: str = ""


@dataclass(frozen=True)
class Table:
    """A DataFrame as an HTML table; floats formatted with ``float_format``."""

    frame: pd.DataFrame
    caption: str = ""
    float_format: str = "{:.2f}"
    index: bool = False


@dataclass(frozen=True)
class Code:
    """Preformatted text (e.g. the TOML config), escaped."""

    text: str
    caption: str = ""


@dataclass(frozen=True)
class KeyValues:
    """A two-column list of facts (run time, machine, versions)."""

    items: Mapping[str, Any]
    caption: str = ""


@dataclass(frozen=True)
class Verdicts:
    """A list of :class:`Verdict` rendered as claim, verdict and evidence."""

    verdicts: Sequence[Verdict]


@dataclass(frozen=True)
class Section:
    title: str
    blocks: Sequence[Block] = ()


Block = Union[Paragraph, Image, Table, Code, KeyValues, Verdicts, Section]  # noqa: UP007

# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------

#: The page's template and its style sheet, inlined into every page (pages/templates/).
_PAGES = jinja2.Environment(
    loader=jinja2.PackageLoader("coadapt.pages", "templates"),
    autoescape=True,
    keep_trailing_newline=True,
    undefined=jinja2.StrictUndefined,
    # Every text escaped as html.escape does (quotes too); the blocks it renders pass through.
    finalize=lambda x: x if isinstance(x, Markup) else Markup(html.escape(str(x), quote=True)),
)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: The type of an image file by its suffix (any other is read as a PNG).
_FILE_TYPES = {".svg": "image/svg+xml", ".gif": "image/gif"}
#: What the data of a type starts with, and the type's name.
_SIGNATURES = {"image/png": (_PNG_SIGNATURE, "PNG"), "image/gif": (b"GIF8", "GIF")}


def _slug(title: str, used: set[str]) -> str:
    base = re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-") or "section"
    slug, k = base, 2
    while slug in used:
        slug, k = f"{base}-{k}", k + 1
    used.add(slug)
    return slug


def _format_value(value: Any, float_format: str) -> str:
    if isinstance(value, bool | np.bool_):
        return str(bool(value))
    if isinstance(value, float | np.floating):
        return "–" if not math.isfinite(float(value)) else float_format.format(float(value))
    if isinstance(value, list | tuple | np.ndarray):
        return ", ".join(str(v) for v in value)
    return str(value)


def image_data_uri(image: Figure | bytes | str | os.PathLike[str]) -> str:
    """A ``data:`` URI of the image: PNG for figures and PNG bytes, SVG or GIF for ``.svg`` or
    ``.gif`` files."""
    if isinstance(image, Figure):
        return "data:image/png;base64," + base64.b64encode(figure_bytes(image, "png")).decode()
    if isinstance(image, bytes):
        data, mime = image, "image/png"
    else:
        path = Path(image)
        if not path.is_file():
            raise UserError(f"image file {path} does not exist; save the figure first")
        data = path.read_bytes()
        mime = _FILE_TYPES.get(path.suffix.lower(), "image/png")
    signature, name = _SIGNATURES.get(mime, (b"", ""))
    if not data.startswith(signature):
        raise UserError(
            f"an image block holds bytes that are not a {name}; pass a Figure, PNG bytes or a "
            ".png, .svg or .gif file"
        )
    return f"data:{mime};base64," + base64.b64encode(data).decode()


def _table_view(block: Table) -> dict[str, Any]:
    frame = block.frame
    header = ([frame.index.name or ""] if block.index else []) + [str(c) for c in frame.columns]
    rows = []
    for index, row in zip(frame.index, frame.itertuples(index=False), strict=True):
        cells = [_format_value(index, block.float_format)] if block.index else []
        cells += [_format_value(value, block.float_format) for value in row]
        rows.append(cells)
    return {"kind": "table", "caption": block.caption, "header": header, "rows": rows}


def _block_view(block: Block, level: int, used: set[str]) -> dict[str, Any]:
    """What the template renders of ``block``: plain values, every text still unescaped."""
    if isinstance(block, Section):
        return _section_view(block, level, used)
    if isinstance(block, Paragraph):
        paragraphs = [p.strip() for p in re.split(r"\n\s*\n", block.text) if p.strip()]
        return {"kind": "paragraphs", "paragraphs": paragraphs}
    if isinstance(block, Image):
        alt = block.alt or block.caption or "figure"
        return {"kind": "image", "src": image_data_uri(block.image), "alt": alt,
                "caption": block.caption}  # fmt: skip
    if isinstance(block, Table):
        return _table_view(block)
    if isinstance(block, Code):
        return {"kind": "code", "caption": block.caption, "text": block.text}
    if isinstance(block, KeyValues):
        items = [(k, _format_value(v, "{:g}")) for k, v in block.items.items()]
        return {"kind": "facts", "caption": block.caption, "pairs": items}
    if isinstance(block, Verdicts):
        verdicts = [
            {"claim": v.claim, "verdict": v.verdict, "css": v.verdict.replace(" ", "-"),
             "evidence": v.evidence}
            for v in block.verdicts
        ]  # fmt: skip
        return {"kind": "verdicts", "verdicts": verdicts}
    raise UserError(
        f"unknown report block {type(block).__name__}; use the blocks of coadapt.pages.html"
    )


def _section_view(
    section: Section, level: int, used: set[str], slug: str | None = None
) -> dict[str, Any]:
    slug = slug if slug is not None else _slug(section.title, used)
    blocks = [_block_view(block, level + 1, used) for block in section.blocks]
    return {"kind": "section", "slug": slug, "heading": min(level, 6), "title": section.title,
            "blocks": blocks}  # fmt: skip


def render_report(title: str, sections: Sequence[Section], subtitle: str = "") -> str:
    """The report's HTML text (see :func:`build_report`), from ``templates/report.html.j2``."""
    used: set[str] = set()
    # The top-level sections take their anchors first: the contents list links them.
    slugs = [_slug(section.title, used) for section in sections]
    views = [
        _section_view(section, 2, used, slug) for section, slug in zip(sections, slugs, strict=True)
    ]
    page = _PAGES.get_template("report.html.j2")
    return page.render(title=title, subtitle=subtitle, sections=views)


def check_report_file(path: Path, fix: str) -> None:
    """Refuse a folder where a report file goes (it is never written into, nor replaced);
    ``fix`` is the fix that fits the caller's command."""
    if path.is_dir():
        raise UserError(f"{str(path)!r} is a folder, not a report file; {fix}")


def build_report(
    path: str | os.PathLike[str],
    *,
    title: str,
    sections: Sequence[Section],
    subtitle: str = "",
) -> Path:
    """Write the self-contained report to ``path`` atomically and return the file's path.

    A folder at ``path`` is refused (never written into, nor replaced).
    """
    target = Path(path)
    check_report_file(target, "remove or rename it, or write the report to another file")
    if not sections:
        raise UserError("a report needs at least one section; pass sections=[Section(...)]")
    return atomic_write_text(target, render_report(title, sections, subtitle))
