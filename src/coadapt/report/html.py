"""One self-contained HTML report: CSS inline, figures as base64 PNG data URIs, no external links.

A report is a title and a list of :class:`Section`; a section holds blocks (:class:`Paragraph`,
:class:`Image`, :class:`Table`, :class:`Code`, :class:`KeyValues`, :class:`Verdicts`, or a
nested :class:`Section`). :func:`build_report` renders and writes it atomically. The
reproduction report of the paper is assembled by :func:`reproduction_sections`; sweeps reuse
the same blocks (:func:`sweep_sections`). :func:`verdicts_vs_paper` checks the paper's claims
(section "Results & Discussion", Table I) against a computed Table I.

Every text is HTML-escaped; nothing in the output depends on the time unless a caller passes
it in.
"""

from __future__ import annotations

import base64
import html
import math
import os
import platform
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Union

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from coadapt.errors import CoadaptError
from coadapt.report import atomic_write_text
from coadapt.report.tables import (
    OPTIMAL,
    TEAM,
    algorithm_name,
    check_table,
    detection_summary,
    format_table_one,
    paper_table_one,
)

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
class Verdict:
    """One claim of the paper, checked: ``holds`` is True/False, or None if it cannot be told."""

    claim: str
    holds: bool | None
    evidence: str
    numbers: Mapping[str, float] = field(default_factory=dict)

    @property
    def verdict(self) -> str:
        return {True: "yes", False: "no", None: "cannot tell"}[self.holds]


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
        from coadapt.report.figures import figure_bytes

        return "data:image/png;base64," + base64.b64encode(figure_bytes(image, "png")).decode()
    if isinstance(image, bytes):
        data, mime = image, "image/png"
    else:
        path = Path(image)
        if not path.is_file():
            raise CoadaptError(f"image file {path} does not exist; save the figure first")
        data = path.read_bytes()
        mime = "image/svg+xml" if path.suffix.lower() == ".svg" else "image/png"
    if mime == "image/png" and not data.startswith(_PNG_SIGNATURE):
        raise CoadaptError("an image block holds bytes that are not a PNG; pass a Figure or PNG")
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
    raise CoadaptError(
        f"unknown report block {type(block).__name__}; use the blocks of coadapt.report.html"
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


def build_report(
    path: str | os.PathLike[str],
    *,
    title: str,
    sections: Sequence[Section],
    subtitle: str = "",
) -> Path:
    """Write the self-contained report to ``path`` atomically and return the file's path.

    If ``path`` is an existing folder the file is ``<path>/report.html``.
    """
    target = Path(path)
    if target.is_dir():
        target = target / "report.html"
    if not sections:
        raise CoadaptError("a report needs at least one section; pass sections=[Section(...)]")
    return atomic_write_text(target, render_report(title, sections, subtitle))


# --------------------------------------------------------------------------------------------
# The paper's claims
# --------------------------------------------------------------------------------------------


def _cell(table: pd.DataFrame, algorithm: str, agent: str, phase: str) -> pd.Series | None:
    rows = table[
        (table["algorithm"] == algorithm) & (table["agent"] == agent) & (table["phase"] == phase)
    ]
    return None if rows.empty else rows.iloc[0]


def _labels(table: pd.DataFrame) -> list[str]:
    return [a for a in dict.fromkeys(map(str, table["agent"])) if a != TEAM]


def _optimum(
    table: pd.DataFrame, optimal: Mapping[str, Mapping[str, float]] | None, phase: str
) -> dict[str, float]:
    """``{agent: value}`` of the optimum in ``phase`` (team included when derivable)."""
    if optimal is not None:
        values = {str(k): float(v) for k, v in optimal.get(phase, {}).items()}
        labels = _labels(table)
        if TEAM not in values and labels and all(label in values for label in labels):
            values[TEAM] = sum(values[label] for label in labels)
        return values
    rows = table[(table["algorithm"] == OPTIMAL) & (table["phase"] == phase)]
    return {str(a): float(m) for a, m in zip(rows["agent"], rows["mean"], strict=True)}


def _fmt(value: float) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.2f}"


def _interval(row: pd.Series | None) -> tuple[float, float, float]:
    if row is None:
        return (math.nan, math.nan, math.nan)
    return (float(row["mean"]), float(row["ci95_low"]), float(row["ci95_high"]))


def _recovered(value: float, reference: float, fraction: float) -> bool:
    return value >= reference - (1.0 - fraction) * abs(reference)


def verdicts_vs_paper(
    table: pd.DataFrame,
    optimal: Mapping[str, Mapping[str, float]] | None = None,
    paper: pd.DataFrame | None = None,
    *,
    baseline: str = "vdn",
    method: str = "ca-vdn",
    margin: float = 1.5,
    recovery_fraction: float = 0.8,
) -> list[Verdict]:
    """Check the paper's claims ("Results & Discussion", Table I) against ``table``.

    1. Before the malfunction both algorithms are near the optimum: every agent's mean within
       ``margin`` reward of its before-optimum (``optimal``, else the table's optimal rows).
    2. Before the malfunction they perform comparably: their team 95% CIs overlap.
    3. After it, ``method`` recovers and ``baseline`` does not. Recovered means the team mean
       reaches ``ref - (1 - recovery_fraction) * |ref|`` (``recovery_fraction`` of ``ref`` for
       a positive ``ref``), where ``ref`` is the team's after-optimum, or, without one, that
       algorithm's own team level before the malfunction.
    4. After it, ``method`` beats ``baseline`` with non-overlapping team 95% CIs.

    Each verdict quotes the measured numbers and the paper's (``paper``, default
    :func:`~.tables.paper_table_one`).
    """
    check_table(table)
    if margin < 0 or not 0.0 < recovery_fraction <= 1.0:
        raise CoadaptError(
            f"margin must be >= 0 and recovery_fraction in (0, 1], got {margin} and "
            f"{recovery_fraction}"
        )
    paper = paper_table_one() if paper is None else paper
    base, meth = algorithm_name(baseline), algorithm_name(method)
    present = set(table["algorithm"])
    missing = [a for a in (baseline, method) if a not in present]
    if missing:
        note = f"the table has no rows of {', '.join(missing)}"
        claims = [
            f"Before the malfunction, {base} and {meth} are both close to the optimum",
            f"Before the malfunction, {base} and {meth} perform comparably",
            f"After the malfunction, {meth} recovers and {base} does not",
            f"After the malfunction, {meth} beats {base} with non-overlapping 95% CIs",
        ]
        return [Verdict(claim, None, note) for claim in claims]
    labels = _labels(table[table["algorithm"].isin([baseline, method])])
    return [
        _claim_near_optimum(table, optimal, paper, labels, baseline, method, margin),
        _claim_comparable(table, paper, baseline, method),
        _claim_recovers(table, optimal, paper, baseline, method, recovery_fraction),
        _claim_beats(table, paper, labels, baseline, method),
    ]


def _paper_team(paper: pd.DataFrame, algorithm: str, phase: str) -> float:
    return _interval(_cell(paper, algorithm, TEAM, phase))[0]


def _claim_near_optimum(
    table: pd.DataFrame,
    optimal: Mapping[str, Mapping[str, float]] | None,
    paper: pd.DataFrame,
    labels: Sequence[str],
    baseline: str,
    method: str,
    margin: float,
) -> Verdict:
    base, meth = algorithm_name(baseline), algorithm_name(method)
    claim = f"Before the malfunction, {base} and {meth} are both close to the optimum"
    optimum = _optimum(table, optimal, "before")
    paper_means = {
        a: [_interval(_cell(paper, a, label, "before"))[0] for label in labels]
        for a in (baseline, method)
    }
    paper_text = "; paper: " + ", ".join(
        f"{algorithm_name(a)} {_fmt(min(v))}–{_fmt(max(v))} per agent"
        for a, v in paper_means.items()
        if v and all(math.isfinite(x) for x in v)
    )
    if not all(label in optimum for label in labels):
        means = ", ".join(
            f"{algorithm_name(a)} team {_fmt(_interval(_cell(table, a, TEAM, 'before'))[0])}"
            for a in (baseline, method)
        )
        return Verdict(claim, None, f"no before-malfunction optimum given ({means}){paper_text}")
    numbers: dict[str, float] = {}
    parts = []
    holds = True
    for algorithm in (baseline, method):
        deviations = []
        for label in labels:
            mean = _interval(_cell(table, algorithm, label, "before"))[0]
            numbers[f"{algorithm}.{label}"] = mean
            deviations.append(abs(mean - optimum[label]))
        worst = max(deviations) if deviations else math.nan
        numbers[f"{algorithm}.max_gap"] = worst
        holds = holds and math.isfinite(worst) and worst <= margin
        parts.append(f"{algorithm_name(algorithm)} at most {_fmt(worst)} from it")
    for label in labels:
        numbers[f"optimal.{label}"] = optimum[label]
    optimum_text = ", ".join(f"{label} {_fmt(optimum[label])}" for label in labels)
    evidence = (
        f"per-agent optimum {optimum_text}; {'; '.join(parts)} (margin {margin:g} per agent)"
        f"{paper_text}"
    )
    return Verdict(claim, holds, evidence, numbers)


def _claim_comparable(
    table: pd.DataFrame, paper: pd.DataFrame, baseline: str, method: str
) -> Verdict:
    base, meth = algorithm_name(baseline), algorithm_name(method)
    claim = f"Before the malfunction, {base} and {meth} perform comparably (team 95% CIs overlap)"
    b_mean, b_low, b_high = _interval(_cell(table, baseline, TEAM, "before"))
    m_mean, m_low, m_high = _interval(_cell(table, method, TEAM, "before"))
    numbers = {f"{baseline}.team": b_mean, f"{method}.team": m_mean}
    paper_text = (
        f"; paper: {base} {_fmt(_paper_team(paper, baseline, 'before'))}, "
        f"{meth} {_fmt(_paper_team(paper, method, 'before'))}"
    )
    if not all(math.isfinite(v) for v in (b_low, b_high, m_low, m_high)):
        return Verdict(
            claim, None, f"an interval is undefined (fewer than 2 runs){paper_text}", numbers
        )
    holds = b_low <= m_high and m_low <= b_high
    evidence = (
        f"team {base} {_fmt(b_mean)} [{_fmt(b_low)}, {_fmt(b_high)}], {meth} {_fmt(m_mean)} "
        f"[{_fmt(m_low)}, {_fmt(m_high)}]{paper_text}"
    )
    return Verdict(claim, holds, evidence, numbers)


def _claim_recovers(
    table: pd.DataFrame,
    optimal: Mapping[str, Mapping[str, float]] | None,
    paper: pd.DataFrame,
    baseline: str,
    method: str,
    fraction: float,
) -> Verdict:
    base, meth = algorithm_name(baseline), algorithm_name(method)
    claim = f"After the malfunction, {meth} recovers and {base} does not"
    after_optimum = _optimum(table, optimal, "after").get(TEAM)
    numbers: dict[str, float] = {}
    parts = []
    outcome = {}
    for algorithm in (baseline, method):
        after = _interval(_cell(table, algorithm, TEAM, "after"))[0]
        if after_optimum is not None:
            reference, what = after_optimum, "the after-malfunction optimum"
        else:
            reference = _interval(_cell(table, algorithm, TEAM, "before"))[0]
            what = "its own team level before the malfunction"
        numbers[f"{algorithm}.team_after"] = after
        numbers[f"{algorithm}.reference"] = reference
        if not (math.isfinite(after) and math.isfinite(reference)):
            return Verdict(claim, None, f"{algorithm_name(algorithm)} lacks team numbers", numbers)
        outcome[algorithm] = _recovered(after, reference, fraction)
        threshold = reference - (1.0 - fraction) * abs(reference)
        parts.append(
            f"{algorithm_name(algorithm)} team {_fmt(after)} vs threshold {_fmt(threshold)} "
            f"({fraction:.0%} of {what}, {_fmt(reference)}): "
            f"{'recovered' if outcome[algorithm] else 'not recovered'}"
        )
    holds = outcome[method] and not outcome[baseline]
    paper_text = (
        f"; paper: {base} {_fmt(_paper_team(paper, baseline, 'after'))}, "
        f"{meth} {_fmt(_paper_team(paper, method, 'after'))}"
    )
    return Verdict(claim, holds, "; ".join(parts) + paper_text, numbers)


def _claim_beats(
    table: pd.DataFrame, paper: pd.DataFrame, labels: Sequence[str], baseline: str, method: str
) -> Verdict:
    base, meth = algorithm_name(baseline), algorithm_name(method)
    claim = f"After the malfunction, {meth} beats {base} with non-overlapping 95% CIs"
    b_mean, _, b_high = _interval(_cell(table, baseline, TEAM, "after"))
    m_mean, m_low, _ = _interval(_cell(table, method, TEAM, "after"))
    numbers = {f"{baseline}.team": b_mean, f"{method}.team": m_mean}
    separated = 0
    for label in labels:
        _, _, high = _interval(_cell(table, baseline, label, "after"))
        _, low, _ = _interval(_cell(table, method, label, "after"))
        separated += int(math.isfinite(low) and math.isfinite(high) and low > high)
    numbers["agents_separated"] = float(separated)
    paper_agents = sum(
        int(
            _interval(_cell(paper, method, label, "after"))[1]
            > _interval(_cell(paper, baseline, label, "after"))[2]
        )
        for label in labels
    )
    paper_text = f"; paper: {paper_agents} of {len(labels)} agents separated"
    if not (math.isfinite(b_high) and math.isfinite(m_low)):
        return Verdict(
            claim, None, f"an interval is undefined (fewer than 2 runs){paper_text}", numbers
        )
    holds = m_low > b_high
    evidence = (
        f"team: {meth} lower bound {_fmt(m_low)} {'>' if holds else '<='} {base} upper bound "
        f"{_fmt(b_high)} (means {_fmt(m_mean)} vs {_fmt(b_mean)}); {separated} of {len(labels)} "
        f"agents separated{paper_text}"
    )
    return Verdict(claim, holds, evidence, numbers)


# --------------------------------------------------------------------------------------------
# Assembling reports
# --------------------------------------------------------------------------------------------


def machine_info(extra: Mapping[str, Any] | None = None) -> dict[str, str]:
    """Platform, Python, CPU count and the versions of the main libraries (not importing them)."""
    info = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "cpu count": str(os.cpu_count()),
    }
    for package in ("coadapt", "jax", "jaxlib", "flax", "optax", "numpy", "pandas"):
        try:
            info[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    info.update({str(k): str(v) for k, v in (extra or {}).items()})
    return info


def format_duration(seconds: float) -> str:
    """``3723.4`` -> ``"1 h 02 min 03 s"``."""
    if not math.isfinite(seconds) or seconds < 0:
        return "n/a"
    total = int(round(seconds))
    hours, rest = divmod(total, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours} h {minutes:02d} min {secs:02d} s"
    if minutes:
        return f"{minutes} min {secs:02d} s"
    return f"{seconds:.1f} s"


def table_section(
    table: pd.DataFrame, *, paper: pd.DataFrame | None = None, title: str = "Table I"
) -> Section:
    """Table I as the paper lays it out, the normal-approximation variant, and the paper's."""
    window = table.attrs.get("window")
    episode = table.attrs.get("malfunction_episode")
    blocks: list[Block] = [
        Paragraph(
            "Average greedy test reward per agent, mean over runs ± half-width of the 95% "
            f"Student-t interval. Before: each run's last {window or 'W'} test points before "
            f"the malfunction{f' (episode {episode})' if episode is not None else ''}; after: "
            f"its last {window or 'W'} test points of training. Team (sum): the agents' "
            "rewards summed per test point."
        ),
        Table(format_table_one(table, "t"), caption="Measured (Student-t 95% CI)", index=True),
        Table(
            format_table_one(table, "normal"),
            caption="Measured, with the paper's normal approximation 1.96·sd/√n",
            index=True,
        ),
    ]
    if paper is not None:
        blocks.append(
            Table(format_table_one(paper, "t"), caption="Published Table I (ten runs)", index=True)
        )
    return Section(title, blocks)


def detection_section(detections: pd.DataFrame, figure: Figure | bytes | None = None) -> Section:
    """The trigger's detection delays: summary table (and the raster figure if given)."""
    summary = detection_summary(detections)
    if not summary.empty:
        summary = summary.assign(algorithm=summary["algorithm"].map(algorithm_name))
    blocks: list[Block] = [
        Paragraph(
            "Firings of the malfunction trigger. Delay: episodes from the scheduled malfunction "
            "to each run's first true detection (mean with Student-t 95% CI, and median)."
        ),
        Table(summary, caption="Detections per algorithm", float_format="{:.1f}"),
    ]
    if figure is not None:
        blocks.append(Image(figure, caption="Trigger firings per seed (circles: detections, "
                            "crosses: false alarms; colour: the agent named)"))  # fmt: skip
    return Section("Detection delays", blocks)


def reproduction_sections(
    *,
    table: pd.DataFrame,
    figures: Mapping[str, Figure | bytes | str | os.PathLike[str]] = {},  # noqa: B006
    verdicts: Sequence[Verdict] = (),
    detections: pd.DataFrame | None = None,
    detection_plot: Figure | bytes | None = None,
    extra_tables: Mapping[str, pd.DataFrame] = {},  # noqa: B006
    config_toml: str | None = None,
    run_time_s: float | None = None,
    machine: Mapping[str, Any] | None = None,
    discussion: Sequence[str] = (),
    paper: pd.DataFrame | None = None,
) -> list[Section]:
    """The sections of the paper's reproduction report, in reading order.

    ``figures`` maps a caption to a figure; ``extra_tables`` maps a caption to a DataFrame (e.g.
    :func:`~.tables.recovery_summary`, :func:`~.tables.robust_summary`). Empty parts are left
    out.
    """
    paper = paper_table_one() if paper is None else paper
    sections = []
    if verdicts:
        sections.append(Section("Does it match the paper?", [Verdicts(verdicts)]))
    sections.append(table_section(table, paper=paper))
    if figures:
        sections.append(
            Section(
                "Figures", [Image(image, caption=caption) for caption, image in figures.items()]
            )
        )
    if detections is not None:
        sections.append(detection_section(detections, detection_plot))
    if extra_tables:
        sections.append(
            Section(
                "More statistics",
                [Table(frame, caption=caption) for caption, frame in extra_tables.items()],
            )
        )
    if discussion:
        sections.append(Section("Discussion", [Paragraph(text) for text in discussion]))
    facts: dict[str, Any] = {}
    if run_time_s is not None:
        facts["run time"] = format_duration(run_time_s)
    facts.update(machine if machine is not None else machine_info())
    run_blocks: list[Block] = [KeyValues(facts)]
    if config_toml is not None:
        run_blocks.append(Code(config_toml, caption="Configuration (TOML)"))
    sections.append(Section("Run", run_blocks))
    return sections


def sweep_sections(
    tables: Mapping[str, pd.DataFrame],
    *,
    figures: Mapping[str, Figure | bytes | str | os.PathLike[str]] = {},  # noqa: B006
    verdicts: Mapping[str, Sequence[Verdict]] = {},  # noqa: B006
) -> list[Section]:
    """One section per sweep condition (its Table I, verdicts), then the figures."""
    sections = []
    for condition, table in tables.items():
        blocks: list[Block] = [Table(format_table_one(table, "t"), caption="Table I", index=True)]
        if condition in verdicts:
            blocks.append(Verdicts(verdicts[condition]))
        sections.append(Section(str(condition), blocks))
    if figures:
        sections.append(
            Section(
                "Figures", [Image(image, caption=caption) for caption, image in figures.items()]
            )
        )
    return sections
