"""Per-run summaries after the malfunction: recovery of the test curves, robust statistics.

Recovery (:func:`recovery_table`, :func:`recovery_summary`) measures each run's drop and its
way back; the robust summary (:func:`robust_summary`) is rliable's IQM and probability of
improvement with stratified-bootstrap intervals over :func:`~.tables.per_run_scores`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from coadapt.errors import UserError
from coadapt.report.detections import first_detection_delays
from coadapt.report.names import PHASES, TEAM, algorithm_sort_key
from coadapt.report.stats import (
    DEFAULT_REPS,
    iqm_ci,
    mean_ci,
    probability_of_improvement_ci,
    recovery_metrics,
)
from coadapt.report.tables import wide_test_rewards


def recovery_table(
    metrics: pd.DataFrame,
    malfunction_episode: int,
    *,
    window: int = 10,
    early_points: int = 3,
    tolerance: float = 0.1,
    sustain: int = 3,
    detections: pd.DataFrame | None = None,
    targets: dict[str, float] | None = None,
) -> pd.DataFrame:
    """:func:`~.stats.recovery_metrics` of every run's test curve, per label and ``team``.

    Columns: ``algorithm, seed, agent`` and the fields of :class:`~.stats.RecoveryMetrics`.
    ``detections`` supplies each run's first true detection for ``detection_delay``: its delay
    since the scheduled malfunction it detected (schedule-aware, see
    :mod:`coadapt.report.detections`). ``targets`` (label or ``team`` -> value; the exact
    optimum after the malfunction) sets each curve's recovery target; a curve without one
    recovers at ``1 - tolerance`` of its pre level.
    """
    wide = wide_test_rewards(metrics)
    delays = first_detection_delays(detections) if detections is not None else {}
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
                detection_episode=_detection_episode(
                    delays.get((str(algorithm), int(seed))), malfunction_episode
                ),
                target=(targets or {}).get(str(agent)),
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
    "episodes_to_target",
    "post_auc",
    "detection_delay",
)


def recovery_summary(recovery: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Mean and Student-t CI over runs of each recovery metric, per algorithm and agent.

    Columns: ``algorithm, agent, metric, mean, ci95_low, ci95_high, n, runs``: ``n`` counts the
    runs where the metric is defined (for ``episodes_to_recovery`` and ``episodes_to_target``:
    the runs that reached the target), ``runs`` all runs.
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


def _score_matrix(
    scores: pd.DataFrame, algorithm: str, phase: str, tasks: Sequence[str]
) -> np.ndarray:
    part = scores[(scores["algorithm"] == algorithm) & (scores["phase"] == phase)]
    wide = part.pivot(index="seed", columns="agent", values="value")
    missing = [task for task in tasks if task not in wide.columns]
    if missing:
        raise UserError(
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
        raise UserError(f"phase must be 'before' or 'after', got {phase!r}")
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
            raise UserError(f"cannot compare {x} with {y}: the scores hold {algorithms}")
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


def _detection_episode(delay: float | None, malfunction_episode: int) -> float | None:
    """The episode that makes :func:`~.stats.recovery_metrics` report ``delay``."""
    return None if delay is None else malfunction_episode + delay
