"""The malfunction trigger's firings as a frame, and their summary per algorithm.

A detections frame has the columns :data:`DETECTION_COLUMNS`, one row per firing. It is built
(schedule-aware, by ``coadapt.adapt.events.detection_events``) in
:mod:`coadapt.evaluation.run_analysis`; ``delay`` counts the episodes from the scheduled
malfunction that a detection is attributed to, not from the run's first malfunction.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from coadapt.errors import UserError
from coadapt.report.names import algorithm_sort_key
from coadapt.report.stats import mean_ci

#: The columns of a detections frame: the firing's episode, the labels it named, its kind
#: (``detection`` or ``false_alarm``), and for a detection the scheduled malfunction it is
#: attributed to, the delay since it, whether the named agents equal that malfunction's, and
#: whether an earlier firing already detected it; ``acted`` lists the labels the firing acted
#: on (empty: it changed neither exploration nor the relational network).
DETECTION_COLUMNS = (
    "algorithm",
    "seed",
    "episode",
    "agents",
    "kind",
    "delay",
    "scheduled_episode",
    "agents_match",
    "repeat",
    "acted",
)


def first_detection_delays(detections: pd.DataFrame) -> dict[tuple[str, int], float]:
    """The delay of each run's first true detection: ``{(algorithm, seed): delay}``."""
    check_detections(detections)
    hits = detections[detections["kind"] == "detection"].sort_values("episode", kind="stable")
    first = hits.groupby(["algorithm", "seed"]).head(1)
    return {
        (str(a), int(s)): float(d)
        for a, s, d in zip(first["algorithm"], first["seed"], first["delay"], strict=True)
    }


def check_detections(detections: pd.DataFrame) -> None:
    required = ("algorithm", "seed", "episode", "agents", "kind")
    if not isinstance(detections, pd.DataFrame) or any(
        c not in detections.columns for c in required
    ):
        raise UserError(
            f"detections must be a DataFrame with the columns {', '.join(required)} (and "
            "delay); take it from the trainer's trigger log"
        )
    kinds = set(detections["kind"].unique()) - {"detection", "false_alarm"}
    if kinds:
        raise UserError(
            f"detections has unknown kind(s) {sorted(map(str, kinds))}; use 'detection' or "
            "'false_alarm'"
        )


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
