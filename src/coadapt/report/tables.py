"""The paper's Table I and the other per-run summaries, computed from the trainer's metrics.

Table I (paper, "Results & Discussion") gives each agent's average greedy test reward with a
95% confidence interval over ten runs, before and after the malfunction, for VDN and CA-VDN.
:func:`table_one` computes the same numbers (plus a ``team`` row, the sum over agents) for any
set of algorithms; :func:`paper_table_one` holds the published values for comparison.

The metrics DataFrame is long: one row per ``(algorithm, seed, episode, agent)``, with the
columns listed in :data:`coadapt.experiment.metrics.COLUMNS`; ``test_reward`` is NaN outside test episodes.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from coadapt.errors import CoadaptError
from coadapt.report import atomic_write_text
from coadapt.report.stats import (
    DEFAULT_REPS,
    iqm_ci,
    mean_ci,
    probability_of_improvement_ci,
    recovery_metrics,
    t_to_normal_half_width,
)

#: The columns of :func:`table_one`'s result, in order.
TABLE_COLUMNS = ("algorithm", "agent", "phase", "mean", "ci95_low", "ci95_high", "n")
PHASES = ("before", "after")
TEAM = "team"
OPTIMAL = "optimal"
#: Display order of the algorithms this project trains.
ALGORITHM_ORDER = ("vdn", "ca-vdn", "qmix", "ca-qmix", "iql", "ca-iql")
_ALGORITHM_NAMES = {
    "vdn": "VDN",
    "ca-vdn": "CA-VDN",
    "qmix": "QMIX",
    "ca-qmix": "CA-QMIX",
    "iql": "IQL",
    "ca-iql": "CA-IQL",
    OPTIMAL: "Optimal",
}
PHASE_NAMES = {"before": "Before Malfunction", "after": "After Malfunction"}


def algorithm_name(algorithm: str) -> str:
    """``"ca-vdn"`` -> ``"CA-VDN"`` (the paper's spelling); unknown names are upper-cased."""
    return _ALGORITHM_NAMES.get(algorithm, algorithm.upper())


def agent_name(label: str) -> str:
    """``"blue"`` -> ``"Blue Agent"`` (Table I's row names); ``"team"`` -> ``"Team (sum)"``."""
    if label == TEAM:
        return "Team (sum)"
    return f"{label.capitalize()} Agent"


def algorithm_sort_key(algorithm: str) -> tuple[int, str]:
    """Known algorithms in :data:`ALGORITHM_ORDER`, then others by name, ``optimal`` last."""
    if algorithm == OPTIMAL:
        return (len(ALGORITHM_ORDER) + 1, "")
    if algorithm in ALGORITHM_ORDER:
        return (ALGORITHM_ORDER.index(algorithm), "")
    return (len(ALGORITHM_ORDER), algorithm)


def _agent_index(agent: str) -> tuple[int, str]:
    match = re.fullmatch(r"agent_(\d+)", str(agent))
    return (int(match.group(1)), "") if match else (1 << 30, str(agent))


def validate_metrics(metrics: pd.DataFrame, required: Iterable[str]) -> None:
    """Raise :class:`CoadaptError` unless ``metrics`` is a DataFrame with ``required`` columns."""
    if not isinstance(metrics, pd.DataFrame):
        raise CoadaptError(
            f"metrics must be a pandas DataFrame, got {type(metrics).__name__}; load the "
            "trainer's metrics file with pandas first"
        )
    missing = [column for column in required if column not in metrics.columns]
    if missing:
        raise CoadaptError(
            f"metrics lacks the column(s) {', '.join(missing)}; pass the trainer's long-format "
            "metrics (one row per algorithm, seed, episode and agent)"
        )
    if metrics.empty:
        raise CoadaptError("metrics is empty; train at least one run before reporting")


def agent_labels(metrics: pd.DataFrame) -> list[str]:
    """The agents' labels in agent order (``agent_0`` first): blue, red, orange, green, ..."""
    validate_metrics(metrics, ("agent", "label"))
    pairs = metrics[["agent", "label"]].drop_duplicates()
    if pairs["agent"].duplicated().any() or pairs["label"].duplicated().any():
        raise CoadaptError(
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
        raise CoadaptError(
            "metrics has no test episodes (test_reward is NaN everywhere); the trainer tests "
            "every 50 episodes, so train for at least one test interval"
        )
    try:
        wide = tests.pivot(
            index=["algorithm", "seed", "episode"], columns="label", values="test_reward"
        )
    except ValueError as error:
        raise CoadaptError(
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
        raise CoadaptError(f"window must be at least 1 test point, got {window}; Table I uses 10")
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
        raise CoadaptError(
            f"optimal has the phase(s) {sorted(unknown)}; use the keys 'before' and 'after'"
        )
    rows = []
    for phase in PHASES:
        if phase not in optimal:
            continue
        values = {str(k): float(v) for k, v in optimal[phase].items()}
        extra = set(values) - set(labels) - {TEAM}
        if extra:
            raise CoadaptError(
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


def _format_cell(mean: float, half: float, digits: int) -> str:
    if not math.isfinite(mean):
        return "–"
    if not math.isfinite(half):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


def format_table_one(
    table: pd.DataFrame, interval: str = "t", digits: int = 2, confidence: float = 0.95
) -> pd.DataFrame:
    """Table I laid out like the paper: rows are agents, columns ``"<Phase>: <Algorithm>"``.

    Cells read ``"mean ± half-width"``. ``interval="t"`` shows the table's Student-t interval,
    ``"normal"`` converts it to the paper's ``1.96 * sd / sqrt(n)``.
    """
    if interval not in ("t", "normal"):
        raise CoadaptError(f"interval must be 't' or 'normal', got {interval!r}")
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
                cells.append(_format_cell(float(row["mean"]), half, digits))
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
        raise CoadaptError(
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


# --------------------------------------------------------------------------------------------
# Recovery, detection and robust (rliable) summaries
# --------------------------------------------------------------------------------------------


#: The columns of a detections DataFrame (see :func:`detections_from_metrics`).
DETECTION_COLUMNS = ("algorithm", "seed", "episode", "agents", "kind", "delay")


def detections_from_metrics(metrics: pd.DataFrame) -> pd.DataFrame:
    """The malfunction trigger's firings, read from the metrics' trigger columns.

    One row per ``(algorithm, seed, episode)`` where ``trigger_fired``; ``agents`` lists the
    labels with ``trigger_named``. A firing is a ``detection`` if it names an agent whose
    malfunction is active at that episode (``malfunctioning``), else a ``false_alarm``.
    ``delay`` (detections only) counts episodes since the run's first malfunctioning episode.
    """
    validate_metrics(
        metrics,
        (
            "algorithm",
            "seed",
            "episode",
            "agent",
            "label",
            "malfunctioning",
            "trigger_fired",
            "trigger_named",
        ),
    )
    labels = agent_labels(metrics)
    rank = {label: k for k, label in enumerate(labels)}
    onset = (
        metrics[metrics["malfunctioning"].astype(bool)]
        .groupby(["algorithm", "seed"], observed=True)["episode"]
        .min()
    )
    fired = metrics[metrics["trigger_fired"].astype(bool)]
    rows = []
    for (algorithm, seed, episode), group in fired.groupby(
        ["algorithm", "seed", "episode"], observed=True, sort=True
    ):
        named = group[group["trigger_named"].astype(bool)]
        agents = sorted(map(str, named["label"]), key=lambda label: rank.get(label, len(rank)))
        true_hit = bool(named["malfunctioning"].astype(bool).any())
        start = onset.get((algorithm, seed))
        delay = float(episode - start) if true_hit and start is not None else math.nan
        rows.append(
            (
                str(algorithm),
                int(seed),
                int(episode),
                agents,
                "detection" if true_hit else "false_alarm",
                delay,
            )
        )
    return pd.DataFrame(rows, columns=list(DETECTION_COLUMNS))


def first_detections(detections: pd.DataFrame) -> dict[tuple[str, int], float]:
    """The episode of each run's first true detection: ``{(algorithm, seed): episode}``."""
    check_detections(detections)
    hits = detections[detections["kind"] == "detection"]
    first = hits.groupby(["algorithm", "seed"])["episode"].min()
    return {(str(a), int(s)): float(e) for (a, s), e in first.items()}


def check_detections(detections: pd.DataFrame) -> None:
    required = ("algorithm", "seed", "episode", "agents", "kind")
    if not isinstance(detections, pd.DataFrame) or any(
        c not in detections.columns for c in required
    ):
        raise CoadaptError(
            f"detections must be a DataFrame with the columns {', '.join(required)} (and "
            "delay); take it from the trainer's trigger log"
        )
    kinds = set(detections["kind"].unique()) - {"detection", "false_alarm"}
    if kinds:
        raise CoadaptError(
            f"detections has unknown kind(s) {sorted(map(str, kinds))}; use 'detection' or "
            "'false_alarm'"
        )


def recovery_table(
    metrics: pd.DataFrame,
    malfunction_episode: int,
    *,
    window: int = 10,
    early_points: int = 3,
    tolerance: float = 0.1,
    sustain: int = 3,
    detections: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """:func:`~.stats.recovery_metrics` of every run's test curve, per label and ``team``.

    Columns: ``algorithm, seed, agent`` and the fields of :class:`~.stats.RecoveryMetrics`.
    ``detections`` supplies each run's first true detection for ``detection_delay``.
    """
    wide = wide_test_rewards(metrics)
    detected = first_detections(detections) if detections is not None else {}
    rows = []
    for (algorithm, seed), run in wide.groupby(level=["algorithm", "seed"], sort=True):
        episodes = run.index.get_level_values("episode").to_numpy(np.float64)
        for agent in run.columns:
            result = recovery_metrics(
                episodes,
                run[agent].to_numpy(np.float64),
                malfunction_episode,
                window=window,
                early_points=early_points,
                tolerance=tolerance,
                sustain=sustain,
                detection_episode=detected.get((str(algorithm), int(seed))),
            )
            rows.append(
                {"algorithm": algorithm, "seed": int(seed), "agent": agent, **result.as_dict()}
            )
    return pd.DataFrame(rows)


#: The :func:`recovery_table` columns that :func:`recovery_summary` averages.
RECOVERY_METRICS = (
    "pre_level",
    "drop_depth",
    "early_drop",
    "episodes_to_recovery",
    "post_auc",
    "detection_delay",
)


def recovery_summary(recovery: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Mean and Student-t CI over runs of each recovery metric, per algorithm and agent.

    Columns: ``algorithm, agent, metric, mean, ci95_low, ci95_high, n, runs``: ``n`` counts the
    runs where the metric is defined (for ``episodes_to_recovery``: the runs that recovered),
    ``runs`` all runs.
    """
    rows = []
    for (algorithm, agent), group in recovery.groupby(["algorithm", "agent"], sort=False):
        for metric in RECOVERY_METRICS:
            interval = mean_ci(group[metric].to_numpy(np.float64), confidence)
            rows.append(
                (
                    algorithm,
                    agent,
                    metric,
                    interval.mean,
                    interval.low,
                    interval.high,
                    interval.n,
                    len(group),
                )
            )
    columns = ["algorithm", "agent", "metric", "mean", "ci95_low", "ci95_high", "n", "runs"]
    summary = pd.DataFrame(rows, columns=columns)
    return summary.sort_values(
        "algorithm", key=lambda s: s.map(algorithm_sort_key), kind="stable"
    ).reset_index(drop=True)


def detection_summary(detections: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Per algorithm: firings of the malfunction trigger and the detection delay.

    Columns: ``algorithm, runs, runs_detected, detections, false_alarms, delay_mean,
    delay_ci95_low, delay_ci95_high, delay_median``. ``runs`` counts the seeds present in
    ``detections``; the delay statistics use each run's first true detection.
    """
    check_detections(detections)
    rows = []
    for algorithm, group in detections.groupby("algorithm", sort=False):
        hits = group[group["kind"] == "detection"]
        first = hits.sort_values("episode").groupby("seed").head(1)
        if "delay" in first.columns:
            delays = first["delay"].to_numpy(np.float64)
        else:
            delays = np.full(len(first), np.nan)
        interval = mean_ci(delays, confidence)
        finite = delays[np.isfinite(delays)]
        rows.append(
            {
                "algorithm": algorithm,
                "runs": int(group["seed"].nunique()),
                "runs_detected": int(first["seed"].nunique()),
                "detections": int(len(hits)),
                "false_alarms": int((group["kind"] == "false_alarm").sum()),
                "delay_mean": interval.mean,
                "delay_ci95_low": interval.low,
                "delay_ci95_high": interval.high,
                "delay_median": float(np.median(finite)) if finite.size else math.nan,
            }
        )
    summary = pd.DataFrame(rows)
    if summary.empty:
        return summary
    return summary.sort_values(
        "algorithm", key=lambda s: s.map(algorithm_sort_key), kind="stable"
    ).reset_index(drop=True)


def _score_matrix(
    scores: pd.DataFrame, algorithm: str, phase: str, tasks: Sequence[str]
) -> np.ndarray:
    part = scores[(scores["algorithm"] == algorithm) & (scores["phase"] == phase)]
    wide = part.pivot(index="seed", columns="agent", values="value")
    missing = [task for task in tasks if task not in wide.columns]
    if missing:
        raise CoadaptError(
            f"{algorithm} has no scores for {missing}; choose tasks among {list(wide.columns)}"
        )
    return wide[list(tasks)].dropna().to_numpy(np.float64)


def robust_summary(
    scores: pd.DataFrame,
    *,
    phase: str = "after",
    tasks: Sequence[str] = (TEAM,),
    pairs: Sequence[tuple[str, str]] | None = None,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """rliable-style aggregates (Agarwal et al. 2021) of :func:`per_run_scores` in one phase.

    The score matrix of an algorithm is runs x ``tasks`` (labels and/or ``team``; runs with a
    missing task are dropped). Rows: ``statistic="iqm"`` per algorithm, and
    ``statistic="P(X>Y)"`` per pair ``(X, Y)`` (default: every ``ca-<name>`` against
    ``<name>``), each with a percentile stratified-bootstrap interval. Columns: ``statistic,
    algorithm, estimate, ci_low, ci_high, n_runs`` (``n_runs`` of X for a pair).
    """
    if phase not in PHASES:
        raise CoadaptError(f"phase must be 'before' or 'after', got {phase!r}")
    algorithms = sorted(set(scores["algorithm"]), key=algorithm_sort_key)
    if pairs is None:
        pairs = [(a, a[3:]) for a in algorithms if a.startswith("ca-") and a[3:] in algorithms]
    matrices = {a: _score_matrix(scores, a, phase, tasks) for a in algorithms}
    rows: list[dict[str, Any]] = []
    for algorithm in algorithms:
        matrix = matrices[algorithm]
        if matrix.shape[0] == 0:
            continue
        estimate = iqm_ci(matrix, reps=reps, confidence=confidence, seed=seed)
        rows.append(
            {"statistic": "iqm", "algorithm": algorithm, "estimate": estimate.point,
             "ci_low": estimate.low, "ci_high": estimate.high, "n_runs": matrix.shape[0]}
        )  # fmt: skip
    for x, y in pairs:
        if x not in matrices or y not in matrices:
            raise CoadaptError(f"cannot compare {x} with {y}: the scores hold {algorithms}")
        if matrices[x].shape[0] == 0 or matrices[y].shape[0] == 0:
            continue
        estimate = probability_of_improvement_ci(
            matrices[x], matrices[y], reps=reps, confidence=confidence, seed=seed
        )
        rows.append(
            {"statistic": "P(X>Y)", "algorithm": f"{x}>{y}", "estimate": estimate.point,
             "ci_low": estimate.low, "ci_high": estimate.high, "n_runs": matrices[x].shape[0]}
        )  # fmt: skip
    columns = ["statistic", "algorithm", "estimate", "ci_low", "ci_high", "n_runs"]
    return pd.DataFrame(rows, columns=columns)


def aggregate_tables(tables: Mapping[str, pd.DataFrame], key: str = "condition") -> pd.DataFrame:
    """Stack several tables (e.g. one Table I per sweep condition) with a leading ``key`` column."""
    if not tables:
        raise CoadaptError("no tables to aggregate; run at least one condition of the sweep")
    parts = []
    for name, table in tables.items():
        if key in table.columns:
            raise CoadaptError(f"the tables already have a {key!r} column; choose another key")
        part = table.copy()
        part.insert(0, key, name)
        parts.append(part)
    return pd.concat(parts, ignore_index=True)
