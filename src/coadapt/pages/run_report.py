"""The run report (``report.html`` of a run folder): its sections and its discussion.

:func:`reproduction_sections` lays out the paper's reproduction report in reading order, from
a run's :class:`~.analysis.Analysis` and its figures; :func:`discussion` is its prose.
"""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd
from matplotlib.figure import Figure

from coadapt.pages.html import (
    Block,
    Code,
    Image,
    KeyValues,
    Paragraph,
    Section,
    Table,
    Verdicts,
    build_report,
)
from coadapt.report.analysis import Analysis, Verdict
from coadapt.report.detections import detection_summary
from coadapt.report.format import format_duration, format_number
from coadapt.report.names import algorithm_name, algorithm_pairs
from coadapt.report.tables import format_table_one, paper_table_one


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
    departures: Sequence[tuple[str, str, str, str]] = (),
) -> list[Section]:
    """The sections of the paper's reproduction report, in reading order.

    ``figures`` maps a caption to a figure; ``extra_tables`` maps a caption to a DataFrame (e.g.
    :func:`~.summaries.recovery_summary`, :func:`~.summaries.robust_summary`). Empty parts are left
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
    sections.append(departures_section(departures))
    facts: dict[str, Any] = {}
    if run_time_s is not None:
        facts["run time"] = format_duration(run_time_s)
    facts.update(machine if machine is not None else machine_info())
    run_blocks: list[Block] = [KeyValues(facts)]
    if config_toml is not None:
        run_blocks.append(Code(config_toml, caption="Configuration (TOML)"))
    sections.append(Section("Run", run_blocks))
    return sections


def departures_section(departures: Sequence[tuple[str, str, str, str]]) -> Section:
    """Where the run's config departs from the paper's text, and why (docs/stability.md)."""
    title = "Where this run departs from the paper's text"
    if not departures:
        return Section(title, [Paragraph("Nowhere: every setting is the paper's or customary.")])
    frame = pd.DataFrame(list(departures), columns=["key", "this run", "the paper", "why"])
    return Section(title, [Table(frame)])


def _team(table: pd.DataFrame, algorithm: str, phase: str) -> tuple[float, int]:
    rows = table[
        (table["algorithm"] == algorithm) & (table["agent"] == "team") & (table["phase"] == phase)
    ]
    if rows.empty:
        return math.nan, 0
    return float(rows["mean"].iloc[0]), int(rows["n"].iloc[0])


def _num(value: float) -> str:
    return format_number(value, 1)


def discussion(
    table: pd.DataFrame,
    optimum: Mapping[str, Mapping[str, float]] | None,
    algorithms: Sequence[str],
    seeds: int,
    episodes: int,
    paper: pd.DataFrame,
    window: int,
) -> list[str]:
    """The report's discussion: the published table's tension, what was measured, caveats."""
    paragraphs = []
    before = [
        float(v) for v in paper[(paper["algorithm"] == "ca-vdn") & (paper["phase"] == "before")
        & (paper["agent"] != "team")]["mean"]
    ]  # fmt: skip
    after = [
        float(v) for v in paper[(paper["algorithm"] == "ca-vdn") & (paper["phase"] == "after")
        & (paper["agent"] != "team")]["mean"]
    ]  # fmt: skip
    if optimum is not None and "after" in optimum:
        best = (
            f"in this run's world the exact optimum of the team reward is "
            f"{_num(sum(optimum['before'].values()))} without the malfunction and "
            f"{_num(sum(optimum['after'].values()))} with it"
        )
    elif optimum is not None:
        best = f"the exact optimum here is {_num(sum(optimum['before'].values()))} (no malfunction)"
    else:
        best = "the exact optimum is not available for this config (stochastic or too large)"
    paragraphs.append(
        "A tension in the published Table I: CA-VDN's team reward after the malfunction ("
        + "+".join(f"{v:g}" for v in after)
        + f" ≈ {sum(after):.1f}) exceeds its value before it ("
        + "+".join(f"{v:g}" for v in before)
        + f" ≈ {sum(before):.1f}), yet a malfunction can only restrict the team: an immobile "
        "robot's moves all act as idle, which a healthy robot could have chosen, so the best "
        f"achievable team reward cannot rise. Here {best}. The after-malfunction numbers of "
        "the paper cannot be matched literally under the rewards it states, so this report "
        "judges recovery against the exact optimum instead of the published values."
    )
    measured = []
    for pair in algorithm_pairs(algorithms):
        for algorithm in pair:
            b, nb = _team(table, algorithm, "before")
            a, na = _team(table, algorithm, "after")
            measured.append(
                f"{algorithm_name(algorithm)} {_num(b)} before and {_num(a)} after "
                f"({max(nb, na)} runs)"
            )
    if measured:
        paragraphs.append(
            f"Measured team reward (each run's last W = {window} greedy test points of a "
            "phase, averaged over runs): " + "; ".join(measured) + "."
        )
    if seeds < 10 or episodes < 25_000:
        paragraphs.append(
            f"This run uses {seeds} seeds and {episodes:,} episodes (the paper: 10 "
            "runs of 25,000): the intervals are wider and the agents have less time to recover "
            "than in the paper, so a verdict here is weaker evidence than the full protocol."
        )
    return paragraphs


def write_run_report(
    path: str | os.PathLike[str],
    analysis: Analysis,
    *,
    name: str,
    algorithms: Sequence[str],
    seeds: int,
    episodes: int,
    malfunction: str,
    figures: Mapping[str, Figure | bytes | str | os.PathLike[str]],
    detection_plot: Figure | bytes | None,
    config_toml: str,
    run_time_s: float | None,
    facts: Mapping[str, str],
    departures: Sequence[tuple[str, str, str, str]] = (),
) -> Path:
    """The run folder's ``report.html``, from its analysis and figures."""
    paper = paper_table_one()
    split = analysis.malfunction_episode
    extra: dict[str, pd.DataFrame] = {}
    if split is not None and not analysis.recovery_summary.empty:
        summary = analysis.recovery_summary
        extra["Recovery of the team reward after the malfunction (mean over runs, 95% CI)"] = (
            summary[summary["agent"] == "team"].reset_index(drop=True)
        )
        if not analysis.robust.empty:
            extra["Robust summary after the malfunction (IQM, probability of improvement)"] = (
                analysis.robust
            )
    sections = reproduction_sections(
        table=analysis.table,
        figures=figures,
        verdicts=analysis.verdicts,
        detections=analysis.detections,
        detection_plot=detection_plot,
        extra_tables=extra,
        config_toml=config_toml,
        run_time_s=run_time_s,
        machine=machine_info(facts),
        discussion=discussion(
            analysis.table, analysis.optimum, algorithms, seeds, episodes, paper, analysis.window
        ),
        paper=paper,
        departures=departures,
    )
    subtitle = (
        f"{', '.join(algorithm_name(a) for a in algorithms)}; {seeds} seeds × "
        f"{episodes:,} episodes; malfunction: {malfunction}"
        + (f" from episode {split:,}" if split is not None else "")
    )
    return build_report(
        Path(path), title=f"Collaborative Adaptation: {name}", sections=sections, subtitle=subtitle
    )
