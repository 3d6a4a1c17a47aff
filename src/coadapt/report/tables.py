"""The paper's Table I and the other per-run summaries, computed from the trainer's metrics.

Table I (paper, "Results & Discussion") gives each agent's average greedy test reward with a
95% confidence interval over ten runs, before and after the malfunction, for VDN and CA-VDN.
:func:`table_one` computes the same numbers (plus a ``team`` row, the sum over agents) for any
set of algorithms; :func:`paper_table_one` holds the published values for comparison.

The metrics DataFrame is long: one row per ``(algorithm, seed, episode, agent)``, with the
columns listed in :data:`coadapt.store.metrics.COLUMNS`; ``test_reward`` is NaN outside test episodes.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from coadapt.errors import UserError
from coadapt.io import atomic_write_text
from coadapt.report.format import format_interval
from coadapt.report.names import (
    OPTIMAL,
    PHASE_NAMES,
    PHASES,
    TEAM,
    agent_name,
    algorithm_name,
    algorithm_sort_key,
)
from coadapt.report.stats import (
    mean_ci,
    t_to_normal_half_width,
)

#: The columns of :func:`table_one`'s result, in order.
TABLE_COLUMNS = ("algorithm", "agent", "phase", "mean", "ci95_low", "ci95_high", "n")


def _agent_index(agent: str) -> tuple[int, str]:
    match = re.fullmatch(r"agent_(\d+)", str(agent))
    return (int(match.group(1)), "") if match else (1 << 30, str(agent))


def validate_metrics(metrics: pd.DataFrame, required: Iterable[str]) -> None:
    """Raise :class:`CoadaptError` unless ``metrics`` is a DataFrame with ``required`` columns."""
    if not isinstance(metrics, pd.DataFrame):
        raise UserError(
            f"metrics must be a pandas DataFrame, got {type(metrics).__name__}; load the "
            "trainer's metrics file with pandas first"
        )
    missing = [column for column in required if column not in metrics.columns]
    if missing:
        raise UserError(
            f"metrics lacks the column(s) {', '.join(missing)}; pass the trainer's long-format "
            "metrics (one row per algorithm, seed, episode and agent)"
        )
    if metrics.empty:
        raise UserError("metrics is empty; train at least one run before reporting")


def agent_labels(metrics: pd.DataFrame) -> list[str]:
    """The agents' labels in agent order (``agent_0`` first): blue, red, orange, green, ..."""
    validate_metrics(metrics, ("agent", "label"))
    pairs = metrics[["agent", "label"]].drop_duplicates()
    if pairs["agent"].duplicated().any() or pairs["label"].duplicated().any():
        raise UserError(
            "metrics maps an agent to several labels (or a label to several agents); every "
            "agent_k must keep the label coadapt.env.core.agent_label(k)"
        )
    ordered = sorted(
        zip(pairs["agent"], pairs["label"], strict=True), key=lambda p: _agent_index(p[0])
    )
    return [str(label) for _, label in ordered]


def wide_test_rewards(metrics: pd.DataFrame) -> pd.DataFrame:
    """Greedy test rewards, one row per test ``(algorithm, seed, episode)``, one column per label.

    The last column, ``team``, is the sum over the agents (NaN where an agent's value is
    missing). Rows are sorted by algorithm, seed and episode.
    """
    validate_metrics(metrics, ("algorithm", "seed", "episode", "agent", "label", "test_reward"))
    labels = agent_labels(metrics)
    tests = metrics.loc[
        metrics["test_reward"].notna(), ["algorithm", "seed", "episode", "label", "test_reward"]
    ]
    if tests.empty:
        raise UserError(
            "metrics has no test episodes (test_reward is NaN everywhere); the trainer tests "
            "every 50 episodes, so train for at least one test interval"
        )
    try:
        wide = tests.pivot(
            index=["algorithm", "seed", "episode"], columns="label", values="test_reward"
        )
    except ValueError as error:
        raise UserError(
            "metrics has several rows for one (algorithm, seed, episode, agent); drop the "
            "duplicated rows (e.g. from a resumed run) first"
        ) from error
    wide = wide.reindex(columns=labels).astype(np.float64)
    wide[TEAM] = wide[labels].sum(axis=1, skipna=False)
    wide.columns.name = None
    return wide.sort_index()


def per_run_scores(
    metrics: pd.DataFrame, malfunction_episode: int, window: int = 10
) -> pd.DataFrame:
    """Each run's Table I scores: columns ``algorithm, seed, agent, phase, value``.

    ``before``: the mean of the run's last ``window`` test points at episodes
    ``< malfunction_episode``. ``after``: the mean of its last ``window`` test points of training
    (restricted to episodes ``>= malfunction_episode``, which only matters for runs shorter than
    ``window`` test intervals after the malfunction). A run with fewer points uses those it has;
    a run with none gets NaN. ``agent`` is a label or ``team`` (summed per test point, so per run
    before averaging).
    """
    if window < 1:
        raise UserError(f"window must be at least 1 test point, got {window}; Table I uses 10")
    wide = wide_test_rewards(metrics)
    episodes = wide.index.get_level_values("episode")
    parts = []
    for phase, mask in (
        ("before", episodes < malfunction_episode),
        ("after", episodes >= malfunction_episode),
    ):
        # Every run appears in each phase, NaN where it has no test point there.
        runs = wide.index.droplevel("episode").unique()
        selected = wide[mask].groupby(level=["algorithm", "seed"], sort=True).tail(window)
        means = selected.groupby(level=["algorithm", "seed"]).mean().reindex(runs)
        frame = means.reset_index().melt(
            id_vars=["algorithm", "seed"], var_name="agent", value_name="value"
        )
        frame["phase"] = phase
        parts.append(frame)
    result = pd.concat(parts, ignore_index=True)
    return result[["algorithm", "seed", "agent", "phase", "value"]]


def _optimal_rows(
    optimal: Mapping[str, Mapping[str, float]], labels: Sequence[str]
) -> pd.DataFrame:
    unknown = set(optimal) - set(PHASES)
    if unknown:
        raise UserError(
            f"optimal has the phase(s) {sorted(unknown)}; use the keys 'before' and 'after'"
        )
    rows = []
    for phase in PHASES:
        if phase not in optimal:
            continue
        values = {str(k): float(v) for k, v in optimal[phase].items()}
        extra = set(values) - set(labels) - {TEAM}
        if extra:
            raise UserError(
                f"optimal[{phase!r}] names unknown agent(s) {sorted(extra)}; use the labels "
                f"{list(labels)}"
            )
        for label in labels:
            if label in values:
                rows.append((OPTIMAL, label, phase, values[label], values[label], values[label], 1))
        team = values.get(TEAM)
        if team is None and all(label in values for label in labels):
            team = sum(values[label] for label in labels)
        if team is not None:
            rows.append((OPTIMAL, TEAM, phase, team, team, team, 1))
    return pd.DataFrame(rows, columns=list(TABLE_COLUMNS))


def _sorted_table(table: pd.DataFrame, labels: Sequence[str]) -> pd.DataFrame:
    agent_rank = {label: k for k, label in enumerate([*labels, TEAM])}
    order = sorted(
        range(len(table)),
        key=lambda i: (
            algorithm_sort_key(str(table["algorithm"].iat[i])),
            PHASES.index(str(table["phase"].iat[i])),
            agent_rank.get(str(table["agent"].iat[i]), len(agent_rank)),
        ),
    )
    return table.iloc[order].reset_index(drop=True)


def table_one(
    metrics: pd.DataFrame,
    malfunction_episode: int,
    window: int = 10,
    optimal: Mapping[str, Mapping[str, float]] | None = None,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """The paper's Table I: per algorithm, agent and phase, the mean over runs with its CI.

    Columns exactly ``algorithm, agent, phase, mean, ci95_low, ci95_high, n``: ``agent`` is a
    label (blue, red, orange, green, ...) or ``team``; ``phase`` is ``before`` or ``after`` (see
    :func:`per_run_scores`); the interval is Student-t across runs (:func:`~.stats.mean_ci`);
    ``n`` counts the runs with data. ``optimal`` (``{"before": {label: v}, "after": {...}}``)
    adds rows with ``algorithm="optimal"``, ``ci = mean`` and ``n = 1``, with a team row that is
    the sum over the agents (or the ``team`` value given). ``window`` and
    ``malfunction_episode`` are kept in ``result.attrs`` for :func:`write_table`.
    """
    labels = agent_labels(metrics)
    scores = per_run_scores(metrics, malfunction_episode, window)
    rows = []
    for (algorithm, agent, phase), group in scores.groupby(
        ["algorithm", "agent", "phase"], sort=False
    ):
        interval = mean_ci(group["value"].to_numpy(), confidence)
        rows.append(
            (algorithm, agent, phase, interval.mean, interval.low, interval.high, interval.n)
        )
    table = pd.DataFrame(rows, columns=list(TABLE_COLUMNS))
    if optimal is not None:
        table = pd.concat([table, _optimal_rows(optimal, labels)], ignore_index=True)
    table = _sorted_table(table, labels)
    table["n"] = table["n"].astype(np.int64)
    table.attrs.update(
        {
            "window": int(window),
            "malfunction_episode": int(malfunction_episode),
            "confidence": confidence,
        }
    )
    return table


def paper_table_one() -> pd.DataFrame:
    """The published Table I (ten runs) in :func:`table_one`'s columns.

    The intervals are the paper's ``mean ± half-width``. The ``team`` rows hold the sum of the
    published agent means with a NaN interval (the paper gives no team interval).
    """
    published = {
        ("vdn", "before"): [(5.80, 0.25), (5.50, 0.50), (5.20, 0.67), (5.70, 0.40)],
        ("ca-vdn", "before"): [(5.50, 0.64), (5.70, 0.40), (5.40, 0.79), (5.60, 0.74)],
        ("vdn", "after"): [(-74.20, 18.14), (-63.60, 20.26), (-66.50, 21.47), (-35.70, 28.60)],
        ("ca-vdn", "after"): [(6.90, 0.19), (9.90, 0.19), (9.70, 0.40), (10.50, 0.93)],
    }
    labels = ("blue", "red", "orange", "green")
    rows = []
    for (algorithm, phase), cells in published.items():
        for label, (mean, half) in zip(labels, cells, strict=True):
            rows.append((algorithm, label, phase, mean, mean - half, mean + half, 10))
        team = round(sum(mean for mean, _ in cells), 10)
        rows.append((algorithm, TEAM, phase, team, math.nan, math.nan, 10))
    table = _sorted_table(pd.DataFrame(rows, columns=list(TABLE_COLUMNS)), labels)
    table.attrs.update({"window": None, "source": "paper"})
    return table


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------


def format_table_one(
    table: pd.DataFrame, interval: str = "t", digits: int = 2, confidence: float = 0.95
) -> pd.DataFrame:
    """Table I laid out like the paper: rows are agents, columns ``"<Phase>: <Algorithm>"``.

    Cells read ``"mean ± half-width"``. ``interval="t"`` shows the table's Student-t interval,
    ``"normal"`` converts it to the paper's ``1.96 * sd / sqrt(n)``.
    """
    if interval not in ("t", "normal"):
        raise UserError(f"interval must be 't' or 'normal', got {interval!r}")
    check_table(table)
    agents = list(dict.fromkeys(table["agent"]))
    algorithms = sorted(dict.fromkeys(table["algorithm"]), key=algorithm_sort_key)
    columns: dict[str, list[str]] = {}
    for phase in PHASES:
        for algorithm in algorithms:
            part = table[(table["algorithm"] == algorithm) & (table["phase"] == phase)]
            if part.empty:
                continue
            by_agent = part.set_index("agent")
            cells = []
            for agent in agents:
                if agent not in by_agent.index:
                    cells.append("–")
                    continue
                row = by_agent.loc[agent]
                half = (float(row["ci95_high"]) - float(row["ci95_low"])) / 2.0
                if algorithm == OPTIMAL:
                    half = math.nan  # an exact value: no interval to show
                elif interval == "normal":
                    half = t_to_normal_half_width(half, int(row["n"]), confidence)
                mean = float(row["mean"])
                if algorithm == OPTIMAL and math.isnan(mean):
                    cells.append("unknown")  # the exact solver ran out of its budget
                    continue
                cells.append(format_interval(mean, mean - half, mean + half, digits, style="pm"))
            columns[f"{PHASE_NAMES[phase].split()[0]}: {algorithm_name(algorithm)}"] = cells
    return pd.DataFrame(columns, index=pd.Index([agent_name(a) for a in agents], name="Agent"))


def markdown_table(frame: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table of a DataFrame of strings (its index as first column)."""
    header = [str(frame.index.name or ""), *map(str, frame.columns)]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    for index, row in frame.iterrows():
        cells = [str(index), *(str(value).replace("|", "\\|") for value in row)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def check_table(table: pd.DataFrame) -> None:
    if not isinstance(table, pd.DataFrame) or any(c not in table.columns for c in TABLE_COLUMNS):
        raise UserError(
            f"expected a Table I DataFrame with the columns {', '.join(TABLE_COLUMNS)}; "
            "build it with coadapt.report.tables.table_one"
        )


def table_markdown(
    table: pd.DataFrame,
    *,
    window: int | None = None,
    malfunction_episode: int | None = None,
    paper: pd.DataFrame | None = None,
) -> str:
    """The Markdown text of ``table.md`` (see :func:`write_table`)."""
    check_table(table)
    window = window if window is not None else table.attrs.get("window")
    malfunction_episode = (
        malfunction_episode
        if malfunction_episode is not None
        else table.attrs.get("malfunction_episode")
    )
    confidence = float(table.attrs.get("confidence", 0.95))
    runs = sorted({int(n) for n in table.loc[table["algorithm"] != OPTIMAL, "n"]})
    when = (
        f"episode {malfunction_episode}" if malfunction_episode is not None else "the malfunction"
    )
    w_text = f"W = {window}" if window is not None else "W"
    lines = [
        "# Table I: average greedy test reward per agent",
        "",
        f"Mean over runs ± half-width of the {confidence:.0%} Student-t confidence interval "
        f"(runs per cell: {', '.join(map(str, runs)) or '–'}). Before: each run's last "
        f"{w_text} test points before {when}. After: each run's last {w_text} test points of "
        "training. Team (sum): the agents' rewards summed per test point, then averaged over "
        "runs.",
        "",
        markdown_table(format_table_one(table, "t", confidence=confidence)),
        "",
        "## The paper's normal approximation",
        "",
        "The paper's intervals are 1.96·sd/√n; the same cells with that half-width (narrower "
        "than the Student-t interval above for small n: for n = 10 by a factor 1.96/2.262):",
        "",
        markdown_table(format_table_one(table, "normal", confidence=confidence)),
        "",
    ]
    if paper is not None:
        lines += [
            "## Published Table I (ten runs)",
            "",
            "As printed in the paper; the team row is the sum of the published agent means.",
            "",
            markdown_table(format_table_one(paper, "t")),
            "",
        ]
    return "\n".join(lines)


def write_table(
    df: pd.DataFrame,
    out_dir: str | os.PathLike[str],
    *,
    window: int | None = None,
    malfunction_episode: int | None = None,
    paper: pd.DataFrame | None = None,
) -> dict[str, Path]:
    """Write ``table.csv`` (exactly :data:`TABLE_COLUMNS`) and ``table.md`` into ``out_dir``.

    Both are written atomically. ``window`` and ``malfunction_episode`` default to the values
    :func:`table_one` left in ``df.attrs``; ``paper`` (e.g. :func:`paper_table_one`) adds the
    published table to the Markdown. Returns ``{"csv": path, "md": path}``.
    """
    check_table(df)
    out = Path(out_dir)
    csv_path = atomic_write_text(out / "table.csv", df[list(TABLE_COLUMNS)].to_csv(index=False))
    text = table_markdown(df, window=window, malfunction_episode=malfunction_episode, paper=paper)
    md_path = atomic_write_text(out / "table.md", text)
    return {"csv": csv_path, "md": md_path}
