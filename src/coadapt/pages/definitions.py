"""What each number of the run report is, in one line, for the report to show beside it.

The texts name the computations of :mod:`coadapt.report.tables` (Table I),
:mod:`coadapt.report.summaries` and :mod:`coadapt.report.stats` (recovery, IQM, probability of
improvement), :mod:`coadapt.report.detections` and :mod:`coadapt.adapt.trigger` (the windowed
drop), with the parameters :func:`coadapt.evaluation.run_analysis.analyse` calls them with.
"""

from __future__ import annotations

import inspect
from typing import Any

from coadapt.report.summaries import recovery_table, robust_summary


def _default(function: Any, name: str) -> Any:
    """The default of ``function``'s parameter ``name`` (what the analysis calls it with)."""
    return inspect.signature(function).parameters[name].default


def table_definitions(window: int, split: int | None, optimum_known: bool) -> dict[str, str]:
    """Table I's columns and rows (:func:`~coadapt.report.tables.table_one`)."""
    at = f"episode {split:,}" if split is not None else "the end of training"
    return {
        "Before": f"per run, the mean of its last {window} greedy test returns at episodes "
        f"before {at}; then the mean over runs",
        "After": f"per run, the mean of its last {window} greedy test returns of training "
        f"(episodes from {at} on); then the mean over runs",
        "Team (sum)": "the agents' greedy test returns summed per test point, then averaged "
        "as above",
        "± (Student-t)": "half-width of the 95% Student-t interval over runs: "
        "t(0.975, n−1) · sd / √n, sd with ddof 1",
        "± (normal)": "the paper's normal approximation 1.96 · sd / √n",
        "Optimal": "the exact solver's best greedy return per agent in the world of the phase "
        "(no interval)"
        if optimum_known
        else "unknown: the exact solver cannot solve this config (stochastic or too large)",
    }


def recovery_definitions(window: int, targets: bool) -> dict[str, str]:
    """The recovery summary's metrics (:func:`~coadapt.report.stats.recovery_metrics`)."""
    early = _default(recovery_table, "early_points")
    sustain = _default(recovery_table, "sustain")
    tolerance = _default(recovery_table, "tolerance")
    target = (
        "the exact optimum after the malfunction (team: the agents' optima summed)"
        if targets
        else f"pre_level − {tolerance:g} · |pre_level|"
    )
    return {
        "each row": "per run, from its team greedy test curve; then the mean over runs with "
        "the 95% Student-t interval; n: runs where it is defined, runs: all runs",
        "pre_level": f"mean of the last {window} test points before the malfunction",
        "drop_depth": "pre_level − the lowest test point from the malfunction on",
        "early_drop": f"pre_level − the mean of the first {early} test points from the "
        "malfunction on",
        "episodes_to_recovery": f"episodes from the malfunction to the first test point that "
        f"starts {sustain} consecutive points at or above the target ({target}); 0 if it "
        "never fell below",
        "episodes_to_target": "the same to the first single test point at or above the target",
        "post_auc": "trapezoidal area under the test curve from the malfunction to the end, "
        "divided by the episodes it spans: the curve's time-average after the malfunction",
        "detection_delay": "episodes from the scheduled malfunction to the run's first true "
        "detection",
    }


def robust_definitions(window: int, reps: int) -> dict[str, str]:
    """IQM and the probability of improvement (:func:`~.summaries.robust_summary`)."""
    seed = _default(robust_summary, "seed")
    return {
        "scores": f"each run's Table I 'after' team score (the mean of its last {window} "
        "greedy test returns)",
        "iqm": "interquartile mean of the runs' scores: the mean of the middle 50% "
        "(scipy.stats.trim_mean, 25% cut at each end)",
        "P(X>Y)": "probability that a run of X scores above a run of Y: the Mann-Whitney "
        "U / (n_X · n_Y), ties counted 1/2",
        "ci_low, ci_high": f"95% percentile stratified-bootstrap interval, {reps:,} "
        f"resamples of the runs (numpy seed {seed}), as rliable computes it",
        "n_runs": "runs of the algorithm (of X for a pair)",
    }


def detection_definitions() -> dict[str, str]:
    """The detection summary's columns (:func:`~.detections.detection_summary`)."""
    return {
        "detection": "a firing that names an agent malfunctioning by then; it is attributed "
        "to the latest scheduled malfunction hitting a named agent",
        "false alarm": "any other firing (before every malfunction, or naming only healthy agents)",
        "runs, runs_detected": "seeds with a firing, and those with a true detection",
        "delay": "per run, episodes from the attributed scheduled malfunction to its first "
        "true detection; mean with the 95% Student-t interval over runs, and median",
    }


def drop_definition(window: int, reference_window: int, threshold: float, z: float) -> str:
    """The trigger's windowed drop (:meth:`~coadapt.adapt.trigger.MalfunctionTrigger.
    drop_statistics`) and its test."""
    return (
        f"Drop of an agent at an episode: the mean of its {reference_window} older training "
        f"returns in the trigger's ring minus the mean of its {window} newest, both from the "
        f"ring of the last {reference_window + window} armed episodes. The trigger fires when "
        f"an agent's drop exceeds the threshold {threshold:g} and {z:g} standard errors of a "
        f"{window}-episode mean (the older returns' sd / √{window})."
    )


def training_definitions(loss: str, updates: int, batch: int, smooth: int) -> dict[str, str]:
    """The training diagnostics: TD loss and epsilon (``coadapt.learn.trainer``)."""
    penalty = "twice the Huber loss of the TD error" if loss == "huber" else "squared TD error"
    return {
        "TD loss": f"per episode, the mean over its {updates} gradient steps of the {penalty} "
        f"(paper eq. 1, r_team from the relational network) over a batch of {batch}; each "
        f"run's trailing mean over {smooth} episodes, then the mean over seeds",
        "Epsilon": "the exploration rate of the episode's epsilon-greedy actions (a linear "
        "decay that a firing which acts restarts); the mean over seeds",
    }
