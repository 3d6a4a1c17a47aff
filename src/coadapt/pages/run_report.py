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
from typing import Any

import pandas as pd
from matplotlib.figure import Figure

from coadapt.pages.definitions import (
    detection_definitions,
    recovery_definitions,
    robust_definitions,
    table_definitions,
)
from coadapt.pages.html import (
    Block,
    Code,
    Image,
    KeyValues,
    Paragraph,
    Section,
    Table,
    Verdicts,
)
from coadapt.report.analysis import Analysis, Verdict
from coadapt.report.detections import detection_summary
from coadapt.report.format import format_duration, format_number
from coadapt.report.names import OPTIMAL, algorithm_name, algorithm_pairs
from coadapt.report.tables import format_table_one, paper_table_one

#: What an image block shows: a figure, PNG bytes, or an image file.
Source = Figure | bytes | str | os.PathLike[str]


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


def definitions_block(items: Mapping[str, str]) -> KeyValues:
    """What each number beside it is."""
    return KeyValues(items, caption="Definitions")


def table_section(
    table: pd.DataFrame, *, paper: pd.DataFrame | None = None, title: str = "Table I"
) -> Section:
    """Table I as the paper lays it out, the normal-approximation variant, and the paper's."""
    window = table.attrs.get("window")
    episode = table.attrs.get("malfunction_episode")
    optimal = table.loc[table["algorithm"] == OPTIMAL, "mean"]
    known = not optimal.empty and bool(optimal.notna().all())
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
    blocks.append(definitions_block(table_definitions(window or 10, episode, known)))
    return Section(title, blocks)


def detection_section(detections: pd.DataFrame, figure: Source | None = None) -> Section:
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
        definitions_block(detection_definitions()),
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
    detection_plot: Source | None = None,
    extra_tables: Mapping[str, pd.DataFrame] = {},  # noqa: B006
    definitions: Mapping[str, Mapping[str, str]] = {},  # noqa: B006
    more: Sequence[Section] = (),
    command: str | None = None,
    config_toml: str | None = None,
    run_time_s: float | None = None,
    machine: Mapping[str, Any] | None = None,
    discussion: Sequence[str] = (),
    paper: pd.DataFrame | None = None,
    departures: Sequence[tuple[str, str, str, str]] = (),
) -> list[Section]:
    """The sections of the paper's reproduction report, in reading order.

    ``figures`` maps a caption to a figure; ``extra_tables`` maps a caption to a DataFrame (e.g.
    :func:`~.summaries.recovery_summary`, :func:`~.summaries.robust_summary`), each followed by
    its ``definitions`` where given; ``more`` sections follow the detections; ``command`` heads
    the "Run" section. Empty parts are left out.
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
    sections.extend(more)
    if extra_tables:
        tables: list[Block] = []
        for caption, frame in extra_tables.items():
            tables.append(Table(frame, caption=caption))
            if caption in definitions:
                tables.append(definitions_block(definitions[caption]))
        sections.append(Section("More statistics", tables))
    if discussion:
        sections.append(Section("Discussion", [Paragraph(text) for text in discussion]))
    sections.append(departures_section(departures))
    facts: dict[str, Any] = {}
    if run_time_s is not None:
        facts["run time"] = format_duration(run_time_s)
    facts.update(machine if machine is not None else machine_info())
    run_blocks: list[Block] = [KeyValues(facts)]
    if command is not None:
        run_blocks.insert(0, Code(command, caption="The command that made the run"))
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


def _more_statistics(
    analysis: Analysis,
) -> tuple[dict[str, pd.DataFrame], dict[str, dict[str, str]]]:
    """The recovery and robust tables after the malfunction, and their definitions."""
    extra: dict[str, pd.DataFrame] = {}
    definitions: dict[str, dict[str, str]] = {}
    if analysis.malfunction_episode is None or analysis.recovery_summary.empty:
        return extra, definitions
    summary = analysis.recovery_summary
    caption = "Recovery of the team reward after the malfunction (mean over runs, 95% CI)"
    extra[caption] = summary[summary["agent"] == "team"].reset_index(drop=True)
    targets = analysis.optimum is not None and "after" in analysis.optimum
    definitions[caption] = recovery_definitions(analysis.window, targets)
    if not analysis.robust.empty:
        caption = "Robust summary after the malfunction (IQM, probability of improvement)"
        extra[caption] = analysis.robust
        definitions[caption] = robust_definitions(analysis.window, analysis.bootstrap_reps)
    return extra, definitions


def gif_section(gifs: Mapping[str, tuple[str, Source]]) -> Section:
    """The animated greedy episodes (``figures/episode-*.gif``), or why there are none."""
    title = "A greedy episode before and after the malfunction"
    if not gifs:
        text = (
            "No episode GIF in this run folder's figures/ (a run without checkpoints, or one "
            "written before coadapt drew them); `coadapt render RUN_DIR --when before` (and "
            "`--when after`) draws one."
        )
        return Section(title, [Paragraph(text)])
    return Section(title, [Image(image, caption=caption) for caption, image in gifs.values()])
