"""One self-contained HTML report: CSS inline, figures as base64 PNG data URIs, no external links.

A report is a title and a list of :class:`Section`; a section holds blocks (:class:`Paragraph`,
:class:`Image`, :class:`Table`, :class:`Code`, :class:`KeyValues`, :class:`Verdicts`, or a
nested :class:`Section`). :func:`build_report` renders and writes it atomically. The
reports themselves are assembled in :mod:`coadapt.pages.run_report` and
:mod:`coadapt.pages.sweep_report`; the paper's claims are checked in
:mod:`coadapt.report.claims` (each a :class:`coadapt.report.analysis.Verdict`).

Every text is HTML-escaped; nothing in the output depends on the time unless a caller passes
it in.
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

import numpy as np
import pandas as pd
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
    """A figure (rendered to PNG), PNG bytes, or a ``.png``/``.svg`` file, embedded inline."""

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

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; color: #262626;
       max-width: 1100px; margin: 2em auto; padding: 0 1.2em; line-height: 1.45; }
h1 { font-size: 1.7em; margin-bottom: 0.2em; }
h2 { font-size: 1.3em; border-bottom: 1px solid #ddd; padding-bottom: 0.2em; margin-top: 2em; }
h3 { font-size: 1.1em; margin-top: 1.4em; }
.subtitle { color: #666; margin-top: 0; }
nav ul { columns: 2; padding-left: 1.2em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #d0d0d8; padding: 0.3em 0.6em; text-align: right; }
th { background: #EAEAF2; }
td:first-child, th:first-child { text-align: left; }
caption { caption-side: top; text-align: left; color: #555; padding-bottom: 0.3em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.92em; }
pre { background: #f6f6f9; border: 1px solid #e2e2ea; padding: 0.8em; overflow-x: auto;
      font-size: 0.85em; }
.verdict { display: inline-block; min-width: 6em; text-align: center; font-weight: bold;
           border-radius: 3px; padding: 0.1em 0.4em; }
.yes { background: #d9f2dc; color: #1d6b2a; }
.no { background: #f8d7da; color: #8a1c25; }
.cannot-tell { background: #ececec; color: #555; }
dl.facts { display: grid; grid-template-columns: max-content auto; gap: 0.2em 1.2em; }
dl.facts dt { font-weight: bold; }
dl.facts dd { margin: 0; }
"""

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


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
    """A ``data:`` URI of the image: PNG for figures and PNG bytes, SVG for ``.svg`` files."""
    if isinstance(image, Figure):
        return "data:image/png;base64," + base64.b64encode(figure_bytes(image, "png")).decode()
    if isinstance(image, bytes):
        data, mime = image, "image/png"
    else:
        path = Path(image)
        if not path.is_file():
            raise UserError(f"image file {path} does not exist; save the figure first")
        data = path.read_bytes()
        mime = "image/svg+xml" if path.suffix.lower() == ".svg" else "image/png"
    if mime == "image/png" and not data.startswith(_PNG_SIGNATURE):
        raise UserError("an image block holds bytes that are not a PNG; pass a Figure or PNG")
    return f"data:{mime};base64," + base64.b64encode(data).decode()


def _render_table(block: Table) -> str:
    frame = block.frame
    parts = ["<table>"]
    if block.caption:
        parts.append(f"<caption>{_e(block.caption)}</caption>")
    header = ([_e(frame.index.name or "")] if block.index else []) + [_e(c) for c in frame.columns]
    parts.append("<thead><tr>" + "".join(f"<th>{h}</th>" for h in header) + "</tr></thead><tbody>")
    for index, row in zip(frame.index, frame.itertuples(index=False), strict=True):
        cells = [_format_value(index, block.float_format)] if block.index else []
        cells += [_format_value(value, block.float_format) for value in row]
        parts.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>")
    parts.append("</tbody></table>")
    return "".join(parts)


def _render_block(block: Block, level: int, used: set[str]) -> str:
    if isinstance(block, Section):
        return _render_section(block, level, used)
    if isinstance(block, Paragraph):
        paragraphs = [p.strip() for p in re.split(r"\n\s*\n", block.text) if p.strip()]
        return "".join(f"<p>{_e(p)}</p>" for p in paragraphs)
    if isinstance(block, Image):
        alt = block.alt or block.caption or "figure"
        caption = f"<figcaption>{_e(block.caption)}</figcaption>" if block.caption else ""
        return (
            f'<figure><img src="{image_data_uri(block.image)}" alt="{_e(alt)}">{caption}</figure>'
        )
    if isinstance(block, Table):
        return _render_table(block)
    if isinstance(block, Code):
        caption = f"<p class='caption'>{_e(block.caption)}</p>" if block.caption else ""
        return f"{caption}<pre><code>{_e(block.text)}</code></pre>"
    if isinstance(block, KeyValues):
        caption = f"<p class='caption'>{_e(block.caption)}</p>" if block.caption else ""
        rows = "".join(
            f"<dt>{_e(k)}</dt><dd>{_e(_format_value(v, '{:g}'))}</dd>"
            for k, v in block.items.items()
        )
        return f"{caption}<dl class='facts'>{rows}</dl>"
    if isinstance(block, Verdicts):
        rows = "".join(
            f"<tr><td>{_e(v.claim)}</td><td><span class='verdict {v.verdict.replace(' ', '-')}'>"
            f"{_e(v.verdict)}</span></td><td>{_e(v.evidence)}</td></tr>"
            for v in block.verdicts
        )
        return (
            "<table class='verdicts'><thead><tr><th>Claim</th><th>Verdict</th><th>Evidence"
            f"</th></tr></thead><tbody>{rows}</tbody></table>"
        )
    raise UserError(
        f"unknown report block {type(block).__name__}; use the blocks of coadapt.pages.html"
    )


def _render_section(section: Section, level: int, used: set[str], slug: str | None = None) -> str:
    slug = slug if slug is not None else _slug(section.title, used)
    heading = min(level, 6)
    body = "".join(_render_block(block, level + 1, used) for block in section.blocks)
    return f'<section id="{slug}"><h{heading}>{_e(section.title)}</h{heading}>{body}</section>'


def render_report(title: str, sections: Sequence[Section], subtitle: str = "") -> str:
    """The report's HTML text (see :func:`build_report`)."""
    used: set[str] = set()
    # The top-level sections take their anchors first: the contents list links them.
    slugs = [_slug(section.title, used) for section in sections]
    body = "".join(
        _render_section(section, 2, used, slug)
        for section, slug in zip(sections, slugs, strict=True)
    )
    toc = "".join(
        f'<li><a href="#{slug}">{_e(section.title)}</a></li>'
        for section, slug in zip(sections, slugs, strict=True)
    )
    subtitle_html = f"<p class='subtitle'>{_e(subtitle)}</p>" if subtitle else ""
    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>{_e(title)}</title><style>{CSS}</style></head><body>"
        f"<header><h1>{_e(title)}</h1>{subtitle_html}</header>"
        f"<nav><ul>{toc}</ul></nav><main>{body}</main></body></html>\n"
    )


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
