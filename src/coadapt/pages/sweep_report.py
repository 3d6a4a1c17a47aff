"""The sweep report (``report.html`` of a sweep folder): every finished cell side by side.

Each cell's numbers come from its own ``analysis.json`` (computed once, when the cell's outputs
were written), so a cell's row here and its own report agree; the statistics across cells use
the same bootstrap replicates.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import pandas as pd
from matplotlib.figure import Figure

from coadapt.errors import CoadaptError, UserError
from coadapt.io import folder_holder
from coadapt.pages.html import Image, KeyValues, Paragraph, Section, Table, build_report
from coadapt.pages.run_report import detection_section, table_section
from coadapt.report.analysis import read_analysis
from coadapt.report.figures import algorithm_color
from coadapt.report.format import format_duration, format_interval
from coadapt.report.names import OPTIMAL, TEAM, agent_name, algorithm_name
from coadapt.report.summaries import RECOVERY_METRICS, robust_summary


@dataclass
class CellReport:
    """Everything the sweep report shows about one finished cell."""

    cell_id: str
    algorithms: list[str]
    #: The cell config's ``malfunctions`` entries (``agent``, ``type``, ``episode``).
    malfunctions: list[dict[str, Any]]
    table: Any
    robust: Any
    recovery: Any
    detections: Any
    optimum: dict[str, dict[str, float]] | None
    scores: Any
    bootstrap_reps: int


def analyse_cell(root: Path, cell_id: str) -> CellReport:
    """What the sweep report shows of one finished cell, read from its ``analysis.json``."""
    folder = root / cell_id
    path = folder / "config.toml"
    try:
        config = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise UserError(
            f"cell {cell_id!r}: {str(path)!r} is unreadable ({type(exc).__name__}); rerun the "
            "sweep with --resume"
        ) from None
    analysis = read_analysis(folder, fix="rerun the sweep with --resume")
    return CellReport(
        cell_id=cell_id,
        algorithms=list(config.get("algorithms", [])),
        malfunctions=list(config.get("malfunctions", [])),
        table=analysis.table,
        robust=analysis.robust,
        recovery=analysis.recovery_summary,
        detections=analysis.detections,
        optimum=analysis.optimum,
        scores=analysis.scores,
        bootstrap_reps=analysis.bootstrap_reps,
    )


def _table_cell(frame: Any) -> str:
    if frame.empty:
        return "–"
    row = frame.iloc[0]
    return format_interval(float(row["mean"]), float(row["ci95_low"]), float(row["ci95_high"]))


def _estimate_cell(rows: Any, empty: str) -> str:
    if rows.empty:
        return empty
    row = rows.iloc[0]
    return format_interval(float(row["estimate"]), float(row["ci_low"]), float(row["ci_high"]), 3)


def _recovery_cell(summary: Any, metric: str) -> str:
    """A recovery metric's mean [CI]; for the recovery time also how many runs recovered."""
    if metric not in summary.index:
        return "–"
    row = summary.loc[metric]
    text = format_interval(float(row["mean"]), float(row["ci95_low"]), float(row["ci95_high"]), 1)
    if metric == "episodes_to_recovery":
        text += f" ({int(row['n'])}/{int(row['runs'])} recovered)"
    return text


def _summary_rows(report: CellReport, scenario: str | None) -> list[dict[str, Any]]:

    table, robust, recovery = report.table, report.robust, report.recovery
    optimum_after = math.nan
    if report.optimum is not None:
        rows = table[
            (table["algorithm"] == OPTIMAL) & (table["agent"] == TEAM) & (table["phase"] == "after")
        ]
        if not rows.empty:
            optimum_after = float(rows["mean"].iat[0])
    out = []
    for algorithm in report.algorithms:
        team = table[(table["algorithm"] == algorithm) & (table["agent"] == TEAM)]
        after = team[team["phase"] == "after"]
        before = team[team["phase"] == "before"]

        iqm = robust[(robust["statistic"] == "iqm") & (robust["algorithm"] == algorithm)]
        poi = robust[
            (robust["statistic"] == "P(X>Y)")
            & (robust["algorithm"].str.startswith(f"{algorithm}>"))
        ]
        rec = recovery[
            (recovery["algorithm"] == algorithm) & (recovery["agent"] == TEAM)
        ].set_index("metric")
        after_mean = float(after["mean"].iat[0]) if not after.empty else math.nan
        out.append(
            {
                "cell": report.cell_id,
                "scenario": scenario or "",
                "algorithm": algorithm_name(algorithm),
                "team before": _table_cell(before),
                "team after": _table_cell(after),
                "IQM after": _estimate_cell(iqm, "–"),
                "P(CA > base)": _estimate_cell(poi, ""),
                "drop depth": _recovery_cell(rec, "drop_depth"),
                "episodes to 90%": _recovery_cell(rec, "episodes_to_recovery"),
                "post-malfunction AUC": _recovery_cell(rec, "post_auc"),
                "detection delay": _recovery_cell(rec, "detection_delay"),
                "gap to optimum": f"{after_mean - optimum_after:.2f}"
                if math.isfinite(optimum_after) and math.isfinite(after_mean) else "–",
            }
        )  # fmt: skip
    return out


def _overall_robust(reports: Sequence[CellReport]) -> Any:
    """IQM and P(CA > base) across all cells: runs x scenarios score matrices (rliable)."""
    parts = []
    for report in reports:
        team = report.scores[(report.scores["agent"] == TEAM)].copy()
        team["agent"] = report.cell_id  # each cell is one task
        parts.append(team)
    scores = pd.concat(parts, ignore_index=True)
    algorithms = set.intersection(*(set(r.algorithms) for r in reports))
    scores = scores[scores["algorithm"].isin(algorithms)]
    tasks = [r.cell_id for r in reports]
    # The cells' own intervals used these reps (one source: report.stats.DEFAULT_REPS).
    return robust_summary(scores, phase="after", tasks=tasks, reps=reports[0].bootstrap_reps)


def _robust_display(robust: Any) -> Any:

    frame = robust.copy()
    frame["algorithm"] = [
        " > ".join(algorithm_name(part) for part in str(a).split(">")) for a in frame["algorithm"]
    ]
    return frame


def _recovery_display(recovery: Any) -> Any:
    """recovery_summary as one row per algorithm and agent, one column per metric."""
    rows = []
    for (algorithm, agent), group in recovery.groupby(["algorithm", "agent"], sort=False):
        by_metric = group.set_index("metric")
        row = {"algorithm": algorithm_name(str(algorithm)), "agent": agent_name(str(agent))}
        for metric in RECOVERY_METRICS:
            row[metric.replace("_", " ")] = _recovery_cell(by_metric, metric)
        rows.append(row)
    return pd.DataFrame(rows)


def _summary_figure(reports: Sequence[CellReport]) -> Any:
    """Team test reward after the malfunction per cell and algorithm (mean, 95% CI)."""
    matplotlib.use("Agg", force=False)

    algorithms: list[str] = []
    for report in reports:
        algorithms += [a for a in report.algorithms if a not in algorithms]
    fig = Figure(figsize=(max(6.0, 0.55 * len(reports) * max(1, len(algorithms)) / 2 + 2), 4.2))
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(1, len(algorithms))
    for k, algorithm in enumerate(algorithms):
        means: list[float] = []
        xs: list[float] = []
        errors: list[list[float]] = [[], []]
        for i, report in enumerate(reports):
            rows = report.table[
                (report.table["algorithm"] == algorithm)
                & (report.table["agent"] == TEAM)
                & (report.table["phase"] == "after")
            ]
            if rows.empty:
                continue
            row = rows.iloc[0]
            mean = float(row["mean"])
            xs.append(i + (k - (len(algorithms) - 1) / 2) * width)
            means.append(mean)
            errors[0].append(
                max(0.0, mean - float(row["ci95_low"]))
                if math.isfinite(float(row["ci95_low"]))
                else 0.0
            )
            errors[1].append(
                max(0.0, float(row["ci95_high"]) - mean)
                if math.isfinite(float(row["ci95_high"]))
                else 0.0
            )
        ax.bar(xs, means, width, yerr=errors, capsize=2, label=algorithm_name(algorithm),
               color=algorithm_color(algorithm, k))  # fmt: skip
    ax.set_xticks(range(len(reports)))
    ax.set_xticklabels([r.cell_id for r in reports], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("team test reward after the malfunction")
    ax.axhline(0.0, color="#888", linewidth=0.6)
    ax.legend(fontsize=8, ncols=min(4, len(algorithms)))
    fig.tight_layout()
    return fig


def write_sweep_report(
    root: str | Path, index: Mapping[str, Any], out: str | Path | None = None
) -> Path:
    """``report.html`` of a sweep folder (its ``index`` read from ``index.json``): per-cell
    Table I, robust statistics, recovery, optimum, read from each cell's ``analysis.json``.

    Cells whose shards have not all landed are listed but not analysed; rerun after
    ``coadapt sweep ... --resume``.
    """
    base = Path(root)
    cells = index.get("cells", [])
    shards = index.get("shards", [])
    done = [c for c in cells if c.get("status") == "done"]
    if not done:
        holder = folder_holder(base)
        raise UserError(
            f"{str(base)!r}: no cell of the sweep has finished yet; "
            + (
                f"the sweep is still running (PID {holder}): wait for a cell to finish"
                if holder is not None
                else "run `coadapt sweep ... --resume` first"
            )
        )
    reports = [analyse_cell(base, c["cell"]) for c in done]
    scenario_of = {c["cell"]: c.get("scenario") for c in cells}
    shard_seconds = sum(float(s.get("seconds") or 0.0) for s in shards if s.get("status") == "done")
    facts = {
        "sweep": index.get("sweep"),
        "description": index.get("description") or "–",
        "cells finished": f"{len(done)} of {len(cells)}",
        "shards landed": f"{sum(s.get('status') == 'done' for s in shards)} of {len(shards)}",
        "seed-episodes": f"{int(index.get('seed_episodes', 0)):,}",
        "shards' wall time (sum)": format_duration(shard_seconds),
        "shards' CPU time (sum)": format_duration(
            sum(float(s.get("cpu_seconds") or 0.0) for s in shards if s.get("status") == "done")
        ),
        "engine (last run)": index.get("engine"),
    }
    cell_table = pd.DataFrame(
        [
            {
                "cell": c["cell"],
                "scenario": c.get("scenario") or "",
                "overrides": ", ".join(f"{k}={json.dumps(v)}" for k, v in c.get("overrides", {}).items()),
                "algorithms": ", ".join(algorithm_name(a) for a in c.get("algorithms", [])),
                "status": c.get("status"),
                "report": c.get("report") or "",
            }
            for c in cells
        ]
    )  # fmt: skip
    summary = pd.DataFrame(
        [row for r in reports for row in _summary_rows(r, scenario_of.get(r.cell_id))]
    )
    sections = [
        Section(
            "Sweep",
            [KeyValues(facts), Table(cell_table, caption="Cells (one output folder each)")],
        ),
        Section(
            "Summary across scenarios",
            [
                Paragraph(
                    "Team (sum over agents) greedy test reward per cell and algorithm, mean over "
                    "runs with its 95% Student-t interval, before and after the (first) "
                    "malfunction as in Table I. IQM: interquartile mean of the runs' after-"
                    "malfunction team scores with a 95% stratified-bootstrap interval; P(CA > "
                    "base): the probability that a CA- run beats a run of its base algorithm "
                    "(Agarwal et al. 2021). Recovery (team curve, mean and 95% CI over runs): "
                    "drop depth below the pre-malfunction level, episodes until the curve is "
                    "back to 90% of that level, the time-average of the post-malfunction curve "
                    "(AUC), the trigger's detection delay. Gap to optimum: team after minus the "
                    "exact optimum of the malfunctioned world (deterministic worlds only)."
                ),
                Table(summary, caption="One row per cell and algorithm"),
                Image(_summary_figure(reports), caption="Team test reward after the malfunction (mean, 95% CI)"),
            ],
        ),
    ]  # fmt: skip
    if len(reports) > 1:
        try:
            overall = _overall_robust(reports)
        except CoadaptError:
            overall = None
        if overall is not None and not overall.empty:
            sections.append(
                Section(
                    "All scenarios together",
                    [
                        Paragraph(
                            "The runs' after-malfunction team scores of every finished cell as one "
                            "runs x scenarios matrix per algorithm: IQM and P(X > Y) with 95% "
                            "stratified-bootstrap intervals (each scenario a stratum)."
                        ),
                        Table(_robust_display(overall), float_format="{:.3f}"),
                    ],
                )
            )
    for report in reports:
        blocks: list[Any] = [
            Paragraph(
                f"Overrides: {json.dumps(next(c for c in cells if c['cell'] == report.cell_id).get('overrides', {}))}. "
                f"Malfunctions: "
                + "; ".join(f"{m['agent']} {m['type']} from episode {m['episode']}" for m in report.malfunctions)
                + f". Full report: {report.cell_id}/report.html."
            ),
            table_section(report.table, title="Table I"),
            Section("Robust statistics (after the malfunction)",
                    [Table(_robust_display(report.robust), float_format="{:.3f}")]),
            Section("Recovery", [Table(_recovery_display(report.recovery),
                                       caption="Mean [95% CI] over runs")]),
        ]  # fmt: skip
        if not report.detections.empty:
            blocks.append(detection_section(report.detections))
        sections.append(Section(f"Cell {report.cell_id}", blocks))
    target = Path(out) if out is not None else base / "report.html"
    return build_report(
        target,
        title=f"Sweep {index.get('sweep')}",
        subtitle=index.get("description") or "",
        sections=sections,
    )
